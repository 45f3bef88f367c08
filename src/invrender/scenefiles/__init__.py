"""Scene files: `load_scene(path)` reads invrender's own format (TOML or JSON, invrender_format.py) or the
documented subset of Mitsuba 3's XML format (mitsuba_xml.py) into an ir.Scene whose `render_settings`
(integrator, spp, seed, max_depth, rr_depth) ir.render takes as keywords."""

from __future__ import annotations

from pathlib import Path

from ..scene.scene import Scene
from .invrender_format import load_invrender_scene
from .mitsuba_xml import load_mitsuba_xml

__all__ = ["load_invrender_scene", "load_mitsuba_xml", "load_scene"]


def load_scene(path: str | Path, allow_outside: bool = False, **params) -> Scene:
    """Read the scene file at `path` (.toml / .json: invrender's format; .xml: Mitsuba 3's subset) -> an ir.Scene
    with `render_settings`. params: for the own format, values replacing those of its [render] table (spp=4);
    for Mitsuba XML, the values of its `$name` parameters. allow_outside: let the file name files outside its
    folder."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".xml":
        return load_mitsuba_xml(p, allow_outside=allow_outside, **params)
    if suffix in (".toml", ".json"):
        return load_invrender_scene(p, allow_outside=allow_outside, **params)
    raise ValueError(f"path: expected a .toml, .json or .xml scene file, got {str(p)!r}")
