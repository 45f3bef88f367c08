"""Mitsuba 3 XML scene files -> ir.Scene: `load_mitsuba_xml(path, allow_outside=False, **params)`.

Reads the subset of Mitsuba 3's scene format listed here and refuses everything else with a ValueError that names
the file, the line and the element, e.g.
``scene.xml:12: <bsdf type="dielectric">: not in the supported subset (diffuse, roughconductor, roughplastic,
twosided)``. Both renderers use Mitsuba's radiometric units (DESIGN), so a loaded scene renders Mitsuba's image,
up to the approximations listed below. The returned scene carries `scene.render_settings` = {"integrator",
"spp", "seed", "max_depth", "rr_depth"}, the keywords of `ir.render(scene, **scene.render_settings)`.

Supported
- ``<scene version="2.x | 3.x">`` (0.x files use other names: refused); ``<default name value>`` and ``$name``
  inside any attribute value; `params` override the defaults; an undefined ``$name`` is an error, and so is a
  parameter the file never uses (as in Mitsuba: a misspelt name).
- Values: ``float``, ``integer``, ``boolean``, ``string``, ``rgb`` ("r, g, b" or one number), ``spectrum`` (one
  uniform value), ``point`` / ``vector`` (x, y, z or value), ``transform`` made of ``translate``, ``rotate`` (axis,
  angle in degrees), ``scale``, ``matrix`` (16 or 9 numbers, row-major) and ``lookat`` (origin, target, up); each
  op applies after the ones before it, M = op_n ... op_1, as in Mitsuba (which, like this reader, does not
  normalise a rotation axis).
- ``integrator``: path, prb, prb_projective -> "path"; direct, direct_projective -> "direct". max_depth (default
  -1, unlimited: UNLIMITED_DEPTH segments), rr_depth (default 5); hide_emitters only false. None: Mitsuba's
  default, path with unlimited depth.
- ``sensor type="perspective"``: fov with fov_axis (x (default), y, smaller, larger, diagonal) or focal_length
  (35 mm equivalent, default 50mm, on the diagonal, as Mitsuba), principal_point_offset_x / _y, near_clip (ir's
  `near`), far_clip and shutter times (ignored), to_world (rigid only). ``film type="hdrfilm"``: width, height
  (default 768 x 576), pixel_format rgb / rgba (alpha dropped), component_format, file_format (ignored);
  ``rfilter type="box"``. ``sampler`` independent, stratified, multijitter, orthogonal or ldsampler: sample_count
  -> spp (default 4), seed -> seed (default 0); jitter, strength ignored. Several sensors make a multi-view batch
  (one film size; spp and seed from the first).
  Mitsuba's sensor frame is x left, y up, z forward, ir's OpenCV's: E = (to_world diag(-1, -1, 1, 1))^-1;
  fx = fy from the fov on its axis, cx = W/2 - principal_point_offset_x W, cy = H/2 - principal_point_offset_y H.
- ``shape``: obj, ply (filename, face_normals -> flat shading, flip_tex_coords for obj), rectangle, cube, sphere
  (center, radius; its to_world a similarity), each with to_world (applied to the vertices, normals by its inverse
  transpose; the object's pose stays identity) and flip_normals (winding and normals reversed); a ``bsdf`` child
  or a ``ref`` to a top-level bsdf by id (none: Mitsuba's default, a one-sided diffuse 0.5); an
  ``emitter type="area"`` child (radiance) makes the shape an ir.AreaLight. A mesh file without normals gets
  Mitsuba's smooth normals (corner-angle-weighted face normals of the placed mesh), stored with the mesh (they do
  not follow later changes of the vertices).
- ``bsdf``: diffuse (reflectance: a colour or a ``texture type="bitmap"`` (filename, raw, filter_type bilinear,
  wrap_mode repeat)), twosided (one nested bsdf; Mitsuba's bsdfs are one-sided otherwise), roughconductor (alpha
  or alpha_u = alpha_v, distribution, specular_reflectance, material in CONDUCTOR_F0 or eta and k) -> Microfacet
  metallic 1 with base colour F0 specular_reflectance; roughplastic (diffuse_reflectance, alpha, distribution,
  int_ior, ext_ior: numbers or names in IOR) -> Microfacet metallic 0, specular = F0 / 0.08 with
  F0 = ((int_ior - ext_ior) / (int_ior + ext_ior))^2. roughness = sqrt(alpha).
- ``emitter``: point (position or to_world's translation; intensity), directional (direction or to_world's +z;
  irradiance), constant (radiance), envmap (filename, scale; to_world identity only), area (inside a shape only).
- Harmless attributes and parameters accepted everywhere they are listed: `id` on plugins, `name` on nested ones.
- Files named in the scene resolve inside the XML file's folder unless `allow_outside` (scenefiles/paths.py).

Approximations (where the image differs from Mitsuba's by more than noise)
- roughplastic: Mitsuba's diffuse term is the base reflectance seen through the Fresnel transmittance of the
  coating on the way in and out, with internal reflections ((1 - F_i)(1 - F_o) R / (eta^2 (1 - R F_dr)) pi);
  ir's Microfacet weights its Lambertian base by (1 - F) with Schlick's F: the coating's specular lobe matches,
  the diffuse part is brighter in ir (a sphere under a point light and a sky, against Mitsuba 3.9: mean +5 %
  for reflectance 0.5, alpha 0.1; +20 % for reflectance 0.8, alpha 0.3).
- roughconductor: Schlick's Fresnel from F0 at normal incidence instead of the exact conductor Fresnel (equal at
  normal incidence; exact for material="none", F = 1). The same sphere, ggx, alpha 0.2: Au and none agree with
  Mitsuba to 2 % rel RMSE, Monte Carlo noise.
- distribution="beckmann" (Mitsuba's default) is rendered as GGX with the same alpha, with a warning (the same
  sphere, Al, alpha 0.2: 14 % rel RMSE, the highlight's shape).
- Smooth-shaded coarse meshes: Mitsuba's one-sided bsdfs are black where the light or the view lies below the
  shading normal's horizon, ir's only on the back of the face (renderer conventions, not this reader's).
- alpha below MIN_ALPHA = 1e-4 (0: a mirror) is raised to it (ir's GGX floor).
- sphere: an inscribed icosphere of 5,120 faces with exact sphere normals, not an analytic sphere.
- A shape carrying an area emitter is black (ir.AreaLight); in Mitsuba it also reflects through its bsdf.
- No rfilter: Mitsuba's default is a Gaussian filter, ir always box-filters (pixels slightly sharper).
- The sample count is used as given (Mitsuba rounds some samplers' counts up, e.g. stratified to a square).

Everything else (other plugins, parameters, nested elements, ``include``, ``ref`` to non-bsdfs, textures other
than bitmaps, wavelength-dependent spectra, DOCTYPE declarations) raises ValueError("file:line: <element>: ...").
"""

from __future__ import annotations

import math
import re
import warnings
import xml.sax
import xml.sax.handler
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..imageio_utils import linear_to_srgb, read_image
from ..models.primitives import box, icosphere, rectangle
from ..scene.camera import Camera
from ..scene.light import AreaLight, DirectionalLight, EnvironmentLight, PointLight
from ..scene.material import F0_PER_SPECULAR, Diffuse, Microfacet
from ..scene.mesh import Mesh, load_mesh
from ..scene.scene import Object, Scene
from .paths import resolve_inside

UNLIMITED_DEPTH = 64  # path segments standing in for Mitsuba's max_depth = -1 (unlimited)
DIRECT_DEPTH = 2  # Mitsuba's direct integrator is a path of two segments (camera ray + light)
DEFAULT_SPP = 4  # Mitsuba's default sample_count
DEFAULT_FILM = (768, 576)  # Mitsuba's default film width, height
DEFAULT_FOCAL_MM = 50.0  # Mitsuba's default focal_length (35 mm film equivalent)
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)  # the 35 mm film's diagonal, on which focal_length sets the fov
MIN_ALPHA = 1e-4  # smallest GGX alpha handed to ir.Microfacet (roughness 0.01); smaller values are raised to it
SPHERE_SUBDIVISIONS = 4  # icosphere standing in for Mitsuba's analytic sphere: 20 * 4^4 = 5,120 faces
LDR_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")  # images read_image linearises

# F0 (linear RGB reflectance at normal incidence) of Mitsuba's named conductors: ((n-1)^2 + k^2) / ((n+1)^2 + k^2)
# from the RGB eta, k that Mitsuba 3.9's rgb variants use for them. "none" is Mitsuba's perfect mirror (F = 1).
CONDUCTOR_F0 = {"none": (1.0, 1.0, 1.0), "Ag": (0.975, 0.958, 0.906), "Al": (0.928, 0.918, 0.919),
                "Au": (0.967, 0.802, 0.324), "Cr": (0.688, 0.649, 0.687), "Cu": (0.952, 0.620, 0.511),
                "Hg": (0.814, 0.770, 0.763)}
# Named indices of refraction that Mitsuba accepts for int_ior / ext_ior (a subset of its table).
IOR = {"vacuum": 1.0, "air": 1.000277, "water": 1.333, "water ice": 1.31, "fused quartz": 1.458, "pyrex": 1.47,
       "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046, "sodium chloride": 1.544, "amber": 1.55,
       "pet": 1.575, "diamond": 2.419}

TOP_LEVEL = ("default", "integrator", "sensor", "shape", "bsdf", "emitter")
INTEGRATORS = {"path": "path", "prb": "path", "prb_projective": "path", "direct": "direct",
               "direct_projective": "direct"}
SAMPLERS = ("independent", "stratified", "multijitter", "orthogonal", "ldsampler")
SHAPES = ("obj", "ply", "rectangle", "cube", "sphere")
BSDFS = ("diffuse", "roughconductor", "roughplastic", "twosided")
EMITTERS = ("point", "directional", "constant", "envmap")

_PLACED = {"to_world": "transform", "flip_normals": "boolean"}
_PATH = {"max_depth": "integer", "rr_depth": "integer", "hide_emitters": "boolean"}
_PROJECTIVE = {"sppc": "integer", "sppp": "integer", "sppi": "integer", "guiding": "string",
               "guiding_proj": "boolean", "guiding_rounds": "integer", "hide_emitters": "boolean"}
_MICROFACET = {"alpha": "float", "alpha_u": "float", "alpha_v": "float", "distribution": "string",
               "sample_visible": "boolean"}
PARAMS = {  # (element, type) -> {parameter name: kind}; kinds in _KINDS
    ("integrator", "path"): _PATH, ("integrator", "prb"): _PATH,
    ("integrator", "prb_projective"): {**_PATH, **_PROJECTIVE},
    ("integrator", "direct"): {"emitter_samples": "integer", "bsdf_samples": "integer", "hide_emitters": "boolean"},
    ("integrator", "direct_projective"): _PROJECTIVE,
    ("sensor", "perspective"): {"fov": "float", "fov_axis": "string", "focal_length": "string", "near_clip": "float",
                                "far_clip": "float", "to_world": "transform", "principal_point_offset_x": "float",
                                "principal_point_offset_y": "float", "shutter_open": "float",
                                "shutter_close": "float"},
    ("film", "hdrfilm"): {"width": "integer", "height": "integer", "pixel_format": "string",
                          "component_format": "string", "file_format": "string"},
    ("rfilter", "box"): {},
    **{("sampler", s): {"sample_count": "integer", "seed": "integer", "jitter": "boolean", "strength": "integer"}
       for s in SAMPLERS},
    ("shape", "obj"): {"filename": "string", "face_normals": "boolean", "flip_tex_coords": "boolean", **_PLACED},
    ("shape", "ply"): {"filename": "string", "face_normals": "boolean", **_PLACED},
    ("shape", "rectangle"): _PLACED, ("shape", "cube"): _PLACED,
    ("shape", "sphere"): {"center": "point", "radius": "float", **_PLACED},
    ("bsdf", "diffuse"): {"reflectance": "texture"},
    ("bsdf", "twosided"): {},
    ("bsdf", "roughconductor"): {**_MICROFACET, "specular_reflectance": "color", "material": "string",
                                 "eta": "color", "k": "color"},
    ("bsdf", "roughplastic"): {**_MICROFACET, "diffuse_reflectance": "texture", "specular_reflectance": "color",
                               "int_ior": "ior", "ext_ior": "ior", "nonlinear": "boolean"},
    ("texture", "bitmap"): {"filename": "string", "raw": "boolean", "filter_type": "string", "wrap_mode": "string"},
    ("emitter", "point"): {"position": "point", "intensity": "color", "to_world": "transform"},
    ("emitter", "directional"): {"direction": "vector", "irradiance": "color", "to_world": "transform"},
    ("emitter", "constant"): {"radiance": "color"},
    ("emitter", "envmap"): {"filename": "string", "scale": "float", "to_world": "transform"},
    ("emitter", "area"): {"radiance": "color"},
}
_KINDS = {  # parameter kind -> the value elements that may give it
    "float": ("float", "integer"), "integer": ("integer",), "boolean": ("boolean",), "string": ("string",),
    "color": ("rgb", "spectrum", "float", "integer"), "texture": ("rgb", "spectrum", "float", "integer", "texture"),
    "point": ("point", "vector"), "vector": ("vector", "point"), "transform": ("transform",),
    "ior": ("float", "integer", "string"),
}
_PLUGIN_ATTRS = ("type", "id", "name")
_VAR = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")


# ---- the XML tree, with line numbers ----------------------------------------------------------------------------

@dataclass
class _Node:
    """One XML element: tag, attributes (after $name substitution), the line it starts on, its child elements."""

    tag: str
    attrs: dict[str, str]
    line: int
    children: list[_Node] = field(default_factory=list)

    def label(self) -> str:
        """The element as the file spells it, with its identifying attributes: <bsdf type="diffuse" id="m">."""
        shown = "".join(f' {k}="{self.attrs[k]}"' for k in ("type", "name", "id") if k in self.attrs)
        return f"<{self.tag}{shown}>"


class _Located(ValueError):
    """A ValueError whose message already starts with "file:line: "."""


class _TreeBuilder(xml.sax.handler.ContentHandler, xml.sax.handler.LexicalHandler):
    """SAX handler building the _Node tree; a DOCTYPE (the door to entity expansion) is refused."""

    def __init__(self, shown: str):
        super().__init__()
        self.shown, self.root, self.stack, self.locator = shown, None, [], None

    def setDocumentLocator(self, locator) -> None:  # noqa: N802 (SAX's name)
        self.locator = locator

    def startElement(self, name, attrs) -> None:  # noqa: N802
        node = _Node(name, dict(attrs.items()), self.locator.getLineNumber() if self.locator else 0)
        if self.stack:
            self.stack[-1].children.append(node)
        else:
            self.root = node
        self.stack.append(node)

    def endElement(self, name) -> None:  # noqa: N802
        self.stack.pop()

    def startDTD(self, name, public_id, system_id) -> None:  # noqa: N802
        line = self.locator.getLineNumber() if self.locator else 0
        raise _Located(f"{self.shown}:{line}: <!DOCTYPE {name}>: DOCTYPE declarations (and the entities they "
                       "define) are not in the supported subset")


def _parse(path: Path, shown: str) -> _Node:
    """Parse the XML file at `path` into a _Node tree (external entities off, DTDs refused)."""
    handler = _TreeBuilder(shown)
    parser = xml.sax.make_parser()
    parser.setFeature(xml.sax.handler.feature_namespaces, False)
    parser.setFeature(xml.sax.handler.feature_external_ges, False)
    parser.setFeature(xml.sax.handler.feature_external_pes, False)
    parser.setContentHandler(handler)
    parser.setProperty(xml.sax.handler.property_lexical_handler, handler)
    try:
        with open(path, "rb") as f:
            parser.parse(f)
    except xml.sax.SAXParseException as exc:
        raise _Located(f"{shown}:{exc.getLineNumber()}: not well-formed XML ({exc.getMessage()})") from None
    except OSError as exc:
        raise ValueError(f"path: cannot read {str(path)!r} ({exc})") from None
    if handler.root is None:
        raise _Located(f"{shown}:1: no XML element in the file")
    return handler.root


# ---- context: where we are, how errors read ---------------------------------------------------------------------

@dataclass
class _Context:
    """What every reader needs: the file's name for messages, its folder, the $ variables, the top-level bsdfs."""

    shown: str
    base: Path
    allow_outside: bool
    variables: dict[str, str] = field(default_factory=dict)
    used: set[str] = field(default_factory=set)  # the $names substituted so far
    bsdf_nodes: dict[str, _Node] = field(default_factory=dict)
    materials: dict[tuple[str, bool], Diffuse | Microfacet] = field(default_factory=dict)
    resolving: set[str] = field(default_factory=set)

    def error(self, node: _Node, message: str) -> _Located:
        return _Located(f"{self.shown}:{node.line}: {node.label()}: {message}")

    def where(self, node: _Node) -> str:
        return f"{self.shown}:{node.line}: {node.label()}"

    @contextmanager
    def at(self, node: _Node) -> Iterator[None]:
        """Re-raise a plain ValueError (from an ir constructor, a loader) located at `node`."""
        try:
            yield
        except _Located:
            raise
        except ValueError as exc:
            raise self.error(node, str(exc)) from None

    def file(self, props: _Props, name: str) -> Path:
        """The file a `filename` parameter names, resolved inside the scene's folder (see paths.resolve_inside)."""
        node = props.nodes[name]
        with self.at(node):
            return resolve_inside(self.base, props[name], name, self.allow_outside)


def _plugin_type(ctx: _Context, node: _Node, supported: tuple[str, ...] | dict) -> str:
    """The `type` of a plugin element, checked against `supported`, and its attributes against _PLUGIN_ATTRS."""
    _check_attrs(ctx, node, _PLUGIN_ATTRS)
    kind = node.attrs.get("type")
    if kind is None:
        raise ctx.error(node, "needs a type attribute")
    if kind not in supported:
        raise ctx.error(node, f"not in the supported subset ({', '.join(sorted(supported))})")
    return kind


def _check_attrs(ctx: _Context, node: _Node, allowed: tuple[str, ...]) -> None:
    unknown = [a for a in node.attrs if a not in allowed]
    if unknown:
        raise ctx.error(node, f"unknown attribute {unknown[0]!r} (this element takes {', '.join(allowed) or 'none'})")


def _no_children(ctx: _Context, node: _Node) -> None:
    if node.children:
        raise ctx.error(node.children[0], f"not allowed inside {node.label()}")


# ---- $name substitution -----------------------------------------------------------------------------------------

def _variables(ctx: _Context, root: _Node, params: dict) -> dict[str, str]:
    """The $ variables: each top-level <default name value> in file order, then `params` replacing them."""
    out: dict[str, str] = {}
    given = {k: _param_text(v) for k, v in params.items()}
    for node in root.children:
        if node.tag != "default":
            continue
        _check_attrs(ctx, node, ("name", "value"))
        _no_children(ctx, node)
        if "name" not in node.attrs or "value" not in node.attrs:
            raise ctx.error(node, "needs name and value attributes")
        name = node.attrs["name"]
        if name in out:
            raise ctx.error(node, f"a second default for {name!r}")
        out[name] = _substitute_text(ctx, node, node.attrs["value"], {**out, **given})
    out.update(given)
    return out


def _param_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _substitute_text(ctx: _Context, node: _Node, text: str, variables: dict[str, str]) -> str:
    def lookup(m: re.Match) -> str:
        if m.group(1) not in variables:
            raise ctx.error(node, f"${m.group(1)} is not defined (no <default name=\"{m.group(1)}\"> and no "
                                  f"parameter {m.group(1)}=... given)")
        ctx.used.add(m.group(1))
        return variables[m.group(1)]

    return _VAR.sub(lookup, text)


def _substitute(ctx: _Context, node: _Node) -> None:
    """Replace $name in every attribute value of `node` and its descendants (in place)."""
    node.attrs = {k: _substitute_text(ctx, node, v, ctx.variables) for k, v in node.attrs.items()}
    for child in node.children:
        _substitute(ctx, child)


# ---- values -----------------------------------------------------------------------------------------------------

def _numbers(ctx: _Context, node: _Node, text: str, counts: tuple[int, ...], what: str = "value") -> list[float]:
    """The finite numbers of a Mitsuba list ("1, 2, 3" or "1 2 3"); their count must be one of `counts`."""
    parts = [p for p in re.split(r"[,\s]+", text.strip()) if p]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ctx.error(node, f"{what}={text!r}: expected numbers") from None
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        n = " or ".join(map(str, counts))
        raise ctx.error(node, f"{what}={text!r}: expected {n} finite number{'s' if counts != (1,) else ''}")
    return values


def _value_attr(ctx: _Context, node: _Node) -> str:
    if "value" not in node.attrs:
        raise ctx.error(node, "needs a value attribute")
    return node.attrs["value"]


def _read_float(ctx: _Context, node: _Node) -> float:
    return _numbers(ctx, node, _value_attr(ctx, node), (1,))[0]


def _read_integer(ctx: _Context, node: _Node) -> int:
    text = _value_attr(ctx, node).strip()
    if not re.fullmatch(r"[+-]?\d+", text):
        raise ctx.error(node, f"value={text!r}: expected an integer")
    return int(text)


def _read_boolean(ctx: _Context, node: _Node) -> bool:
    text = _value_attr(ctx, node).strip().lower()
    if text not in ("true", "false"):
        raise ctx.error(node, f"value={text!r}: expected true or false")
    return text == "true"


def _read_rgb(ctx: _Context, node: _Node) -> tuple[float, float, float]:
    v = _numbers(ctx, node, _value_attr(ctx, node), (1, 3))
    return (v[0],) * 3 if len(v) == 1 else tuple(v)


def _read_spectrum(ctx: _Context, node: _Node) -> tuple[float, float, float]:
    text = _value_attr(ctx, node)
    if ":" in text or len([p for p in re.split(r"[,\s]+", text.strip()) if p]) != 1:
        raise ctx.error(node, f"value={text!r}: only a uniform spectrum (one number) is supported, not "
                              "wavelength:value lists (use <rgb>)")
    return (_numbers(ctx, node, text, (1,))[0],) * 3


def _read_xyz(ctx: _Context, node: _Node, default: float = 0.0) -> np.ndarray:
    """A 3-vector [3] from value="x, y, z" (or one number for all three) or x / y / z attributes."""
    if "value" in node.attrs:
        if any(k in node.attrs for k in "xyz"):
            raise ctx.error(node, "give either value or x, y, z, not both")
        v = _numbers(ctx, node, node.attrs["value"], (1, 3))
        return np.array(v * 3 if len(v) == 1 else v, dtype=np.float64)
    return np.array([_numbers(ctx, node, node.attrs[k], (1,), k)[0] if k in node.attrs else default
                     for k in "xyz"], dtype=np.float64)


def _read_vector(ctx: _Context, node: _Node) -> tuple[float, float, float]:
    return tuple(_read_xyz(ctx, node))


# ---- transforms -------------------------------------------------------------------------------------------------

def _translate(ctx: _Context, node: _Node) -> np.ndarray:
    _check_attrs(ctx, node, ("x", "y", "z", "value"))
    M = np.eye(4)
    M[:3, 3] = _read_xyz(ctx, node)
    return M


def _rotate(ctx: _Context, node: _Node) -> np.ndarray:
    """Right-handed rotation by `angle` degrees about the axis a = (x, y, z):
    R = cos I + (1 - cos) a a^T + sin [a]x. Like Mitsuba, the axis is used as given, not normalised (a non-unit
    axis scales as well as rotates)."""
    _check_attrs(ctx, node, ("x", "y", "z", "value", "angle"))
    if "angle" not in node.attrs:
        raise ctx.error(node, "needs an angle attribute (degrees)")
    angle = math.radians(_numbers(ctx, node, node.attrs["angle"], (1,), "angle")[0])
    a = _read_xyz(ctx, node)
    if np.linalg.norm(a) < 1e-12:
        raise ctx.error(node, "the rotation axis is zero")
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    M = np.eye(4)
    M[:3, :3] = math.cos(angle) * np.eye(3) + (1 - math.cos(angle)) * np.outer(a, a) + math.sin(angle) * K
    return M


def _scale(ctx: _Context, node: _Node) -> np.ndarray:
    _check_attrs(ctx, node, ("x", "y", "z", "value"))
    return np.diag([*_read_xyz(ctx, node, default=1.0), 1.0])


def _matrix(ctx: _Context, node: _Node) -> np.ndarray:
    _check_attrs(ctx, node, ("value",))
    v = _numbers(ctx, node, _value_attr(ctx, node), (16, 9))
    if len(v) == 16:
        return np.array(v, dtype=np.float64).reshape(4, 4)
    M = np.eye(4)
    M[:3, :3] = np.array(v, dtype=np.float64).reshape(3, 3)
    return M


def _lookat(ctx: _Context, node: _Node) -> np.ndarray:
    """Mitsuba's look_at: columns (left, up', forward, origin), left = up x forward, up' = forward x left."""
    _check_attrs(ctx, node, ("origin", "target", "up"))
    missing = [k for k in ("origin", "target", "up") if k not in node.attrs]
    if missing:
        raise ctx.error(node, f"needs the attributes origin, target and up (missing {', '.join(missing)})")
    o, t, up = (np.array(_numbers(ctx, node, node.attrs[k], (3,), k)) for k in ("origin", "target", "up"))
    d = t - o
    if np.linalg.norm(d) < 1e-12:
        raise ctx.error(node, "target must differ from origin")
    d /= np.linalg.norm(d)
    left = np.cross(up, d)
    if np.linalg.norm(left) < 1e-9:
        raise ctx.error(node, "up must not be parallel to target - origin")
    left /= np.linalg.norm(left)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = left, np.cross(d, left), d, o
    return M


_OPS: dict[str, Callable[[_Context, _Node], np.ndarray]] = {
    "translate": _translate, "rotate": _rotate, "scale": _scale, "matrix": _matrix, "lookat": _lookat}


def _read_transform(ctx: _Context, node: _Node) -> np.ndarray:
    """A <transform> -> 4x4 float64; each op applies after the ones before it (M = op_n ... op_1)."""
    M = np.eye(4)
    for op in node.children:
        if op.tag not in _OPS:
            raise ctx.error(op, f"not in the supported subset of transform ops ({', '.join(_OPS)})")
        _no_children(ctx, op)
        M = _OPS[op.tag](ctx, op) @ M
    return M


# ---- properties of a plugin -------------------------------------------------------------------------------------

class _Props(dict):
    """A plugin's parameters by name, with the element that gave each (`nodes`) for messages."""

    def __init__(self):
        super().__init__()
        self.nodes: dict[str, _Node] = {}


_VALUE_ATTRS = {"float": ("name", "value"), "integer": ("name", "value"), "boolean": ("name", "value"),
                "string": ("name", "value"), "rgb": ("name", "value"), "spectrum": ("name", "value"),
                "point": ("name", "value", "x", "y", "z"), "vector": ("name", "value", "x", "y", "z"),
                "transform": ("name",), "texture": _PLUGIN_ATTRS}
_READERS: dict[str, Callable[[_Context, _Node], object]] = {
    "float": _read_float, "integer": _read_integer, "boolean": _read_boolean,
    "string": lambda ctx, node: _value_attr(ctx, node), "rgb": _read_rgb, "spectrum": _read_spectrum,
    "point": _read_vector, "vector": _read_vector, "transform": _read_transform,
    "texture": lambda ctx, node: _bitmap(ctx, node)}


def _properties(ctx: _Context, node: _Node, plugins: tuple[str, ...] = ()) -> tuple[_Props, list[_Node]]:
    """The parameters of the plugin `node` (its value children, checked against PARAMS[(tag, type)]) and its
    nested plugin elements whose tags are in `plugins`; any other child is refused."""
    spec = PARAMS[(node.tag, node.attrs["type"])]
    props, nested = _Props(), []
    for child in node.children:
        if child.tag in plugins:
            nested.append(child)
            continue
        if child.tag not in _READERS:
            raise ctx.error(child, f"not allowed inside {node.label()}")
        name = child.attrs.get("name")
        if name is None:
            raise ctx.error(child, "needs a name attribute")
        if name not in spec:
            takes = ", ".join(sorted(spec)) or "no parameters"
            raise ctx.error(child, f"unknown parameter of {node.label()} (it takes {takes})")
        if child.tag not in _KINDS[spec[name]]:
            raise ctx.error(child, f"{name} takes {' or '.join(f'<{t}>' for t in _KINDS[spec[name]])}")
        if name in props:
            raise ctx.error(child, f"{name} is given twice")
        _check_attrs(ctx, child, _VALUE_ATTRS[child.tag])
        if child.tag not in ("transform", "texture"):
            _no_children(ctx, child)
        props[name] = _as_kind(ctx, child, spec[name], _READERS[child.tag](ctx, child))
        props.nodes[name] = child
    return props, nested


def _as_kind(ctx: _Context, node: _Node, kind: str, value):
    """A value read from its element, converted to its parameter's kind (a number as a colour, a named ior)."""
    if kind in ("color", "texture") and isinstance(value, (int, float)):
        return (float(value),) * 3
    if kind == "ior" and isinstance(value, str):
        if value not in IOR:
            raise ctx.error(node, f"unknown index of refraction {value!r} (known: {', '.join(sorted(IOR))}, or "
                                  "a number)")
        return IOR[value]
    if kind in ("float", "ior"):
        return float(value)
    return value


def _one(ctx: _Context, owner: _Node, nodes: list[_Node], tag: str) -> _Node | None:
    """The single nested element with `tag` among `nodes` (None when absent; two are refused)."""
    found = [n for n in nodes if n.tag == tag]
    if len(found) > 1:
        raise ctx.error(found[1], f"{owner.label()} takes one <{tag}>")
    return found[0] if found else None


# ---- textures ---------------------------------------------------------------------------------------------------

def _bitmap(ctx: _Context, node: _Node) -> torch.Tensor:
    """<texture type="bitmap"> -> linear RGB [H, W, 3] float32 (8-bit files linearised unless raw="true")."""
    _plugin_type(ctx, node, ("bitmap",))
    props, _ = _properties(ctx, node)
    if "filename" not in props:
        raise ctx.error(node, "needs a <string name=\"filename\">")
    for name, only in (("filter_type", "bilinear"), ("wrap_mode", "repeat")):
        if props.get(name, only) != only:
            raise ctx.error(props.nodes[name], f"only {name}={only!r} is supported (ir's textures)")
    path = ctx.file(props, "filename")
    with ctx.at(props.nodes["filename"]):
        img = read_image(path)
    if props.get("raw", False) and path.suffix.lower() in LDR_SUFFIXES:
        img = linear_to_srgb(img)  # raw: the file's encoded values as they are, as Mitsuba reads them
    return img


def _tensor(value) -> torch.Tensor:
    """A colour tuple -> [3] float32; a texture tensor [H, W, 3] as it is."""
    return value if isinstance(value, torch.Tensor) else torch.tensor(value, dtype=torch.float32)


# ---- materials --------------------------------------------------------------------------------------------------

def _material(ctx: _Context, node: _Node, two_sided: bool = False) -> Diffuse | Microfacet:
    """A <bsdf> (or a <ref> to a top-level one) -> ir material; `twosided` sets two_sided, else one-sided."""
    if node.tag == "ref":
        return _referenced(ctx, node, two_sided)
    kind = _plugin_type(ctx, node, BSDFS)
    if kind == "twosided":
        _, nested = _properties(ctx, node, ("bsdf", "ref"))
        if len(nested) != 1:
            raise ctx.error(node, f"takes exactly one nested bsdf, got {len(nested)} (distinct front and back "
                                  "bsdfs are not supported)")
        return _material(ctx, nested[0], True)
    props, _ = _properties(ctx, node)
    build = {"diffuse": _diffuse, "roughconductor": _roughconductor, "roughplastic": _roughplastic}[kind]
    with ctx.at(node):
        return build(ctx, node, props, two_sided)


def _referenced(ctx: _Context, node: _Node, two_sided: bool) -> Diffuse | Microfacet:
    """The material of the top-level bsdf that <ref id="..."> names (one ir material per id and sidedness)."""
    _check_attrs(ctx, node, ("id", "name"))
    _no_children(ctx, node)
    ref = node.attrs.get("id")
    if ref not in ctx.bsdf_nodes:
        raise ctx.error(node, f"no top-level <bsdf id=\"{ref}\"> in the file (references to other elements are "
                              "not supported)")
    if ref in ctx.resolving:
        raise ctx.error(node, f"the bsdf {ref!r} refers to itself")
    key = (ref, two_sided)
    if key not in ctx.materials:
        ctx.resolving.add(ref)
        ctx.materials[key] = _material(ctx, ctx.bsdf_nodes[ref], two_sided)
        ctx.resolving.discard(ref)
    return ctx.materials[key]


def _diffuse(ctx: _Context, node: _Node, props: _Props, two_sided: bool) -> Diffuse:
    return Diffuse(_tensor(props.get("reflectance", (0.5, 0.5, 0.5))), two_sided=two_sided)


def _alpha(ctx: _Context, node: _Node, props: _Props) -> float:
    """The GGX alpha of a rough* bsdf (alpha, or alpha_u = alpha_v), in [MIN_ALPHA, 1]; beckmann warns."""
    dist = props.get("distribution", "beckmann")
    if dist not in ("beckmann", "ggx"):
        raise ctx.error(props.nodes["distribution"], f"distribution={dist!r}: expected beckmann or ggx")
    if dist == "beckmann":
        warnings.warn(f"{ctx.where(node)}: the beckmann distribution (Mitsuba's default) is approximated by GGX "
                      "with the same alpha", stacklevel=2)
    if "alpha_u" in props or "alpha_v" in props:
        if "alpha" in props or props.get("alpha_u") != props.get("alpha_v"):
            where = props.nodes.get("alpha_u", props.nodes.get("alpha_v"))
            raise ctx.error(where, "anisotropic roughness is not supported: give alpha, or alpha_u = alpha_v")
        alpha, where = props["alpha_u"], props.nodes["alpha_u"]
    else:
        alpha, where = props.get("alpha", 0.1), props.nodes.get("alpha", node)
    if not 0 <= alpha <= 1:
        raise ctx.error(where, f"alpha={alpha:g}: expected a GGX alpha in [0, 1] (ir.Microfacet's roughness "
                               "sqrt(alpha) lies in (0, 1])")
    return max(alpha, MIN_ALPHA)


def _conductor_f0(ctx: _Context, node: _Node, props: _Props) -> torch.Tensor:
    """F0 [3] of a roughconductor: a named material (CONDUCTOR_F0) or ((eta-1)^2 + k^2) / ((eta+1)^2 + k^2)."""
    if "eta" in props or "k" in props:
        if "material" in props or "eta" not in props or "k" not in props:
            raise ctx.error(node, "give either material or both eta and k")
        eta, k = np.array(props["eta"]), np.array(props["k"])
        return torch.tensor(((eta - 1) ** 2 + k * k) / ((eta + 1) ** 2 + k * k), dtype=torch.float32)
    name = props.get("material", "none")
    if name not in CONDUCTOR_F0:
        raise ctx.error(props.nodes["material"], f"material={name!r}: not in the supported subset "
                                                 f"({', '.join(CONDUCTOR_F0)}; or give eta and k)")
    return torch.tensor(CONDUCTOR_F0[name], dtype=torch.float32)


def _roughconductor(ctx: _Context, node: _Node, props: _Props, two_sided: bool) -> Microfacet:
    alpha = _alpha(ctx, node, props)
    F0 = _conductor_f0(ctx, node, props) * _tensor(props.get("specular_reflectance", (1.0, 1.0, 1.0)))
    return Microfacet(base_color=F0, roughness=math.sqrt(alpha), metallic=1.0, two_sided=two_sided)


def _roughplastic(ctx: _Context, node: _Node, props: _Props, two_sided: bool) -> Microfacet:
    """Microfacet metallic 0 with specular = F0 / 0.08, F0 = ((int_ior - ext_ior)/(int_ior + ext_ior))^2."""
    alpha = _alpha(ctx, node, props)
    if props.get("nonlinear", False):
        raise ctx.error(props.nodes["nonlinear"], "nonlinear=true is not supported")
    if tuple(props.get("specular_reflectance", (1.0, 1.0, 1.0))) != (1.0, 1.0, 1.0):
        raise ctx.error(props.nodes["specular_reflectance"], "only specular_reflectance 1 is supported "
                                                             "(ir.Microfacet's coating is untinted)")
    n_in, n_out = props.get("int_ior", IOR["polypropylene"]), props.get("ext_ior", IOR["air"])
    if n_in <= 0 or n_out <= 0:
        raise ctx.error(node, f"int_ior, ext_ior: expected positive indices, got {n_in:g}, {n_out:g}")
    F0 = ((n_in - n_out) / (n_in + n_out)) ** 2
    return Microfacet(base_color=_tensor(props.get("diffuse_reflectance", (0.5, 0.5, 0.5))),
                      roughness=math.sqrt(alpha), metallic=0.0, specular=F0 / F0_PER_SPECULAR, two_sided=two_sided)


# ---- shapes -----------------------------------------------------------------------------------------------------

def _shape(ctx: _Context, node: _Node) -> Object | AreaLight:
    """A <shape> -> ir.Object (or ir.AreaLight when it carries an area emitter), its vertices in world space."""
    kind = _plugin_type(ctx, node, SHAPES)
    props, nested = _properties(ctx, node, ("bsdf", "ref", "emitter"))
    build = {"obj": _mesh_file, "ply": _mesh_file, "rectangle": _rectangle, "cube": _cube, "sphere": _sphere}[kind]
    mesh, M = build(ctx, node, props)
    with ctx.at(props.nodes.get("to_world", node)):
        mesh = _placed(mesh, M, props.get("flip_normals", False), analytic=kind in ("rectangle", "sphere"))
    if mesh.shading == "smooth" and mesh.normals is None:  # a mesh file without normals, as Mitsuba shades it
        mesh.normals = _angle_weighted_normals(mesh.vertices, mesh.faces)
    bsdfs = [n for n in nested if n.tag in ("bsdf", "ref")]
    if len(bsdfs) > 1:
        raise ctx.error(bsdfs[1], f"{node.label()} takes one bsdf")
    material = _material(ctx, bsdfs[0]) if bsdfs else Diffuse(0.5, two_sided=False)
    emitter = _one(ctx, node, nested, "emitter")
    if emitter is not None:  # ir's area lights are black: the bsdf, checked above, is not used
        return _area_light(ctx, emitter, mesh)
    with ctx.at(node):
        return Object(mesh, material)


def _mesh_file(ctx: _Context, node: _Node, props: _Props) -> tuple[Mesh, np.ndarray]:
    """obj / ply: load_mesh with flat normals for face_normals, else the file's, else smooth ones (as Mitsuba);
    uv in ir's v-up convention (Mitsuba flips an obj's v unless flip_tex_coords=false, and never a ply's)."""
    if "filename" not in props:
        raise ctx.error(node, "needs a <string name=\"filename\">")
    path = ctx.file(props, "filename")
    face_normals = props.get("face_normals", False)
    with ctx.at(props.nodes["filename"]):
        mesh = load_mesh(path, normals="flat" if face_normals else "file")
    shading = "flat" if face_normals else "smooth"  # no normals in the file: _shape computes Mitsuba's
    uv = mesh.uv
    if uv is not None and (node.attrs["type"] == "ply" or not props.get("flip_tex_coords", True)):
        uv = torch.stack([uv[:, 0], 1 - uv[:, 1]], -1)
    return Mesh(mesh.vertices, mesh.faces, uv, mesh.normals, shading=shading), props.get("to_world", np.eye(4))


def _angle_weighted_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Vertex normals [V, 3] as Mitsuba computes them for a mesh file without normals: the sum over a vertex's
    faces of the unit face normal times the face's corner angle at the vertex, normalised (vertices [V, 3] in
    world space, faces [F, 3]; zero-area faces add nothing)."""
    V, F = vertices.detach().double().numpy(), faces.numpy()
    n = np.zeros_like(V)
    face_n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    length = np.linalg.norm(face_n, axis=1, keepdims=True)
    unit = np.divide(face_n, length, out=np.zeros_like(face_n), where=length > 0)
    for k in range(3):
        e1, e2 = V[F[:, (k + 1) % 3]] - V[F[:, k]], V[F[:, (k + 2) % 3]] - V[F[:, k]]
        denom = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        cos = np.divide((e1 * e2).sum(1), denom, out=np.ones_like(denom), where=denom > 0)
        np.add.at(n, F[:, k], unit * np.arccos(np.clip(cos, -1, 1))[:, None])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.tile([0.0, 0.0, 1.0], (len(n), 1)), where=length > 0)
    return torch.from_numpy(n.astype(np.float32))


def _rectangle(ctx: _Context, node: _Node, props: _Props) -> tuple[Mesh, np.ndarray]:
    return rectangle(), props.get("to_world", np.eye(4))


def _cube(ctx: _Context, node: _Node, props: _Props) -> tuple[Mesh, np.ndarray]:
    return box(2.0), props.get("to_world", np.eye(4))


def _sphere(ctx: _Context, node: _Node, props: _Props) -> tuple[Mesh, np.ndarray]:
    """Icosphere of `radius` (default 1) placed by to_world @ translate(center), as Mitsuba composes them;
    to_world must be a similarity (rotation, uniform scale, translation)."""
    radius = props.get("radius", 1.0)
    if not radius > 0:
        raise ctx.error(props.nodes["radius"], f"radius={radius:g}: expected > 0")
    M = props.get("to_world", np.eye(4))
    AtA = M[:3, :3].T @ M[:3, :3]
    if not np.allclose(AtA, AtA[0, 0] * np.eye(3), rtol=0, atol=1e-6 * max(AtA[0, 0], 1e-12)):
        raise ctx.error(props.nodes["to_world"], "a sphere's to_world must not scale non-uniformly or shear (Mitsuba "
                                                 "warns and renders a sphere instead)")
    T = np.eye(4)
    T[:3, 3] = props.get("center", (0.0, 0.0, 0.0))
    return icosphere(SPHERE_SUBDIVISIONS, radius), M @ T


def _placed(mesh: Mesh, M: np.ndarray, flip: bool, analytic: bool) -> Mesh:
    """`mesh` with vertices X -> A X + t (M = [[A, t], [0, 1]]), normals by A^-T; flip reverses winding and
    normals. An analytic Mitsuba shape's normal follows A^-T even under a mirror, so its winding is reversed
    there to keep ir's winding normal on the same side."""
    A, t = M[:3, :3], M[:3, 3]
    if not np.allclose(M[3], [0, 0, 0, 1]):
        raise ValueError("to_world: expected an affine transform (last row 0, 0, 0, 1)")
    det = float(np.linalg.det(A))
    if abs(det) < 1e-12:
        raise ValueError("to_world: the transform is singular (a zero scale)")
    V = mesh.vertices.detach().double().numpy() @ A.T + t
    F = mesh.faces.numpy()
    N = None if mesh.normals is None else mesh.normals.detach().double().numpy() @ np.linalg.inv(A)
    if N is not None:
        N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-20) * (-1.0 if flip else 1.0)
    if flip != (analytic and det < 0):
        F = F[:, [0, 2, 1]]
    return Mesh(torch.from_numpy(V.astype(np.float32)), torch.from_numpy(np.ascontiguousarray(F)), mesh.uv,
                None if N is None else torch.from_numpy(N.astype(np.float32)), shading=mesh.shading)


def _area_light(ctx: _Context, node: _Node, mesh: Mesh) -> AreaLight:
    """<emitter type="area"> inside a shape -> ir.AreaLight of the placed mesh (radiance, default 1)."""
    _plugin_type(ctx, node, ("area",))
    props, _ = _properties(ctx, node)
    with ctx.at(node):
        return AreaLight(mesh, _tensor(props.get("radiance", (1.0, 1.0, 1.0))))


# ---- emitters ---------------------------------------------------------------------------------------------------

def _emitter(ctx: _Context, node: _Node) -> PointLight | DirectionalLight | EnvironmentLight:
    """A top-level <emitter> -> ir light (an area emitter belongs inside a shape)."""
    if node.attrs.get("type") == "area":
        raise ctx.error(node, "an area emitter must be nested in a <shape>")
    kind = _plugin_type(ctx, node, EMITTERS)
    props, _ = _properties(ctx, node)
    build = {"point": _point, "directional": _directional, "constant": _constant, "envmap": _envmap}[kind]
    with ctx.at(node):
        return build(ctx, node, props)


def _point(ctx: _Context, node: _Node, props: _Props) -> PointLight:
    if "position" in props and "to_world" in props:
        raise ctx.error(node, "give either position or to_world, not both")
    position = props["to_world"][:3, 3] if "to_world" in props else np.array(props.get("position", (0, 0, 0)))
    return PointLight(torch.tensor(position, dtype=torch.float32),
                      _tensor(props.get("intensity", (1.0, 1.0, 1.0))))


def _directional(ctx: _Context, node: _Node, props: _Props) -> DirectionalLight:
    if "direction" in props and "to_world" in props:
        raise ctx.error(node, "give either direction or to_world, not both")
    d = props["to_world"][:3, 2] if "to_world" in props else np.array(props.get("direction", (0, 0, 1)))
    return DirectionalLight(torch.tensor(d, dtype=torch.float32), _tensor(props.get("irradiance", (1.0, 1.0, 1.0))))


def _constant(ctx: _Context, node: _Node, props: _Props) -> EnvironmentLight:
    return EnvironmentLight(_tensor(props.get("radiance", (1.0, 1.0, 1.0))))


def _envmap(ctx: _Context, node: _Node, props: _Props) -> EnvironmentLight:
    """envmap: the image (linear RGB [H, W, 3], 8-bit files linearised) times `scale`, in world axes."""
    if "to_world" in props and not np.allclose(props["to_world"], np.eye(4), atol=1e-9):
        raise ctx.error(props.nodes["to_world"], f"a rotated or moved envmap is not supported ({node.label()} "
                                                 "is laid out in world axes in ir; remove its to_world)")
    if "filename" not in props:
        raise ctx.error(node, "needs a <string name=\"filename\">")
    path = ctx.file(props, "filename")
    with ctx.at(props.nodes["filename"]):
        img = read_image(path)
    return EnvironmentLight(img * props.get("scale", 1.0))


# ---- sensor -----------------------------------------------------------------------------------------------------

def _sensor(ctx: _Context, node: _Node) -> tuple[Camera, int, int]:
    """A <sensor type="perspective"> -> (ir.Camera, spp, seed)."""
    _plugin_type(ctx, node, ("perspective",))
    props, nested = _properties(ctx, node, ("film", "sampler"))
    W, H = _film(ctx, _one(ctx, node, nested, "film"))
    spp, seed = _sampler(ctx, _one(ctx, node, nested, "sampler"))
    f = _focal_pixels(ctx, node, props, W, H)
    E = _extrinsics(ctx, props.nodes.get("to_world", node), props.get("to_world", np.eye(4)))
    cx = W / 2 - props.get("principal_point_offset_x", 0.0) * W  # Mitsuba's offsets: a fraction of the image,
    cy = H / 2 - props.get("principal_point_offset_y", 0.0) * H  # of the opposite sign (backends/mitsuba.py)
    near = props.get("near_clip", 0.01)
    with ctx.at(node):
        return Camera(f, f, cx, cy, W, H, extrinsics=E, near=near), spp, seed


def _film(ctx: _Context, node: _Node | None) -> tuple[int, int]:
    """<film type="hdrfilm"> -> (width, height) in pixels (Mitsuba's default 768 x 576); rfilter box only."""
    if node is None:
        return DEFAULT_FILM
    _plugin_type(ctx, node, ("hdrfilm",))
    props, nested = _properties(ctx, node, ("rfilter",))
    rfilter = _one(ctx, node, nested, "rfilter")
    if rfilter is not None:
        _plugin_type(ctx, rfilter, ("box",))
        _properties(ctx, rfilter)
    if props.get("pixel_format", "rgb") not in ("rgb", "rgba"):
        raise ctx.error(props.nodes["pixel_format"], "only pixel_format rgb or rgba is supported (ir renders RGB)")
    return props.get("width", DEFAULT_FILM[0]), props.get("height", DEFAULT_FILM[1])


def _sampler(ctx: _Context, node: _Node | None) -> tuple[int, int]:
    """<sampler> -> (spp, seed); default (4, 0) as Mitsuba."""
    if node is None:
        return DEFAULT_SPP, 0
    _plugin_type(ctx, node, SAMPLERS)
    props, _ = _properties(ctx, node)
    spp, seed = props.get("sample_count", DEFAULT_SPP), props.get("seed", 0)
    if spp < 1:
        raise ctx.error(props.nodes["sample_count"], f"sample_count={spp}: expected >= 1")
    if seed < 0:
        raise ctx.error(props.nodes["seed"], f"seed={seed}: expected >= 0")
    return spp, seed


def _focal_pixels(ctx: _Context, node: _Node, props: _Props, W: int, H: int) -> float:
    """f = fx = fy in pixels: (S / 2) / tan(fov / 2), S the image's extent along the fov axis (W for x, H for y,
    hypot(W, H) for the diagonal; smaller / larger pick by aspect, as Mitsuba). focal_length (35 mm equivalent,
    Mitsuba's default 50mm) sets the diagonal fov 2 atan(43.27 mm / (2 f))."""
    if "fov" in props and "focal_length" in props:
        raise ctx.error(node, "give either fov or focal_length, not both")
    if "fov" not in props:
        if "fov_axis" in props:
            raise ctx.error(props.nodes["fov_axis"], "fov_axis goes with fov (focal_length sets the diagonal fov)")
        text = props.get("focal_length", f"{DEFAULT_FOCAL_MM}mm")
        m = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*(?:mm)?\s*", text)
        mm = float(m.group(1)) if m else 0.0
        if not mm > 0:
            raise ctx.error(props.nodes.get("focal_length", node), f"focal_length={text!r}: expected e.g. '50mm'")
        return 0.5 * math.hypot(W, H) * 2 * mm / FILM_DIAGONAL_MM  # (D / 2) / tan(fov / 2), tan = 43.27 / (2 f)
    fov, axis = props["fov"], props.get("fov_axis", "x")
    if not 0 < fov < 180:
        raise ctx.error(props.nodes["fov"], f"fov={fov:g}: expected degrees in (0, 180)")
    if axis == "smaller":
        axis = "y" if W > H else "x"
    elif axis == "larger":
        axis = "x" if W > H else "y"
    extent = {"x": W, "y": H, "diagonal": math.hypot(W, H)}.get(axis)
    if extent is None:
        raise ctx.error(props.nodes["fov_axis"], f"fov_axis={axis!r}: expected x, y, smaller, larger or diagonal")
    return 0.5 * extent / math.tan(math.radians(fov) / 2)


def _extrinsics(ctx: _Context, node: _Node, M: np.ndarray) -> torch.Tensor:
    """World-to-camera E [4, 4] (OpenCV axes) of a Mitsuba sensor-to-world M (x left, y up, z forward):
    E = (M diag(-1, -1, 1, 1))^-1. M must be rigid: a camera matrix has no scale."""
    A = M[:3, :3]
    err = float(np.abs(A.T @ A - np.eye(3)).max())
    if err > 1e-4 or not np.allclose(M[3], [0, 0, 0, 1]) or np.linalg.det(A) < 0:
        sv = np.linalg.svd(A, compute_uv=False)
        raise ctx.error(node, "a sensor's to_world must be rigid (rotations and translations only, no scale, "
                              f"mirror or shear): its 3x3 part has singular values {np.round(sv, 6).tolist()} and "
                              f"determinant {np.linalg.det(A):.6g}")
    S = M @ np.diag([-1.0, -1.0, 1.0, 1.0])
    R = S[:3, :3].T
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, -R @ S[:3, 3]
    return torch.from_numpy(E.astype(np.float32))


# ---- integrator -------------------------------------------------------------------------------------------------

def _integrator(ctx: _Context, node: _Node | None) -> dict:
    """<integrator> -> {"integrator", "max_depth", "rr_depth"} (none: Mitsuba's default, path, unlimited)."""
    if node is None:
        return {"integrator": "path", "max_depth": UNLIMITED_DEPTH, "rr_depth": 5}
    kind = _plugin_type(ctx, node, INTEGRATORS)
    props, _ = _properties(ctx, node)
    if props.get("hide_emitters", False):
        raise ctx.error(props.nodes["hide_emitters"], "hide_emitters=true is not supported (ir shows emitters)")
    name = INTEGRATORS[kind]
    depth, rr = props.get("max_depth", -1), props.get("rr_depth", 5)
    if depth == 0 or depth < -1:
        raise ctx.error(props.nodes["max_depth"], f"max_depth={depth}: expected -1 (unlimited) or >= 1")
    if rr < 1:
        raise ctx.error(props.nodes["rr_depth"], f"rr_depth={rr}: expected >= 1")
    if name == "direct":
        depth = DIRECT_DEPTH
    return {"integrator": name, "max_depth": UNLIMITED_DEPTH if depth == -1 else depth, "rr_depth": rr}


# ---- the scene --------------------------------------------------------------------------------------------------

def _check_root(ctx: _Context, root: _Node) -> None:
    if root.tag != "scene":
        raise ctx.error(root, "the root element must be <scene>")
    _check_attrs(ctx, root, ("version",))
    version = root.attrs.get("version", "3.0.0")
    m = re.match(r"\s*(\d+)", version)
    if m is None or int(m.group(1)) < 2:
        raise ctx.error(root, f"version={version!r}: files in Mitsuba 0.x's format (other parameter names) are "
                              "not supported; write them in Mitsuba 3's format")


def load_mitsuba_xml(path: str | Path, allow_outside: bool = False, **params: str | float | int) -> Scene:
    """Read a Mitsuba 3 XML scene (the subset in this module's docstring) -> ir.Scene with `render_settings`
    {"integrator": "path" | "direct", "spp", "seed", "max_depth", "rr_depth"} for ir.render.

    path: the XML file; meshes and images it names resolve inside its folder unless `allow_outside`.
    params: values of the file's $name variables (they override its <default>s), as for mi.load_file.
    Lengths are the file's (scene units), angles in degrees, radiometry in Mitsuba's (= ir's) units. Anything
    outside the subset raises ValueError("<file>:<line>: <element>: ...")."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: no such Mitsuba XML file {str(p)!r}")
    ctx = _Context(p.name, p.parent, bool(allow_outside))
    root = _parse(p, p.name)
    _check_root(ctx, root)
    ctx.variables = _variables(ctx, root, params)
    body = [n for n in root.children if n.tag != "default"]
    for node in body:
        _substitute(ctx, node)
        if node.tag not in TOP_LEVEL:
            raise ctx.error(node, f"not in the supported subset of top-level elements ({', '.join(TOP_LEVEL)})")
    unused = sorted(set(params) - ctx.used)
    if unused:
        raise ValueError(f"{ctx.shown}: params: {', '.join('$' + n for n in unused)} not used by the file (it "
                         f"uses {', '.join('$' + n for n in sorted(ctx.used)) or 'no $names'})")
    _collect_bsdfs(ctx, body)
    return _build(ctx, root, body)


def _collect_bsdfs(ctx: _Context, body: list[_Node]) -> None:
    """Top-level bsdfs by id (refs may point forward), each checked once even when unreferenced."""
    for node in body:
        if node.tag == "bsdf" and "id" in node.attrs:
            if node.attrs["id"] in ctx.bsdf_nodes:
                raise ctx.error(node, f"a second bsdf with id {node.attrs['id']!r}")
            ctx.bsdf_nodes[node.attrs["id"]] = node
    for node in body:
        if node.tag == "bsdf":
            if "id" in node.attrs:
                _referenced(ctx, _Node("ref", {"id": node.attrs["id"]}, node.line), False)
            else:
                _material(ctx, node)


def _build(ctx: _Context, root: _Node, body: list[_Node]) -> Scene:
    objects, lights, cameras, settings = [], [], [], []
    integrators = [n for n in body if n.tag == "integrator"]
    if len(integrators) > 1:
        raise ctx.error(integrators[1], "a scene takes one <integrator>")
    render = _integrator(ctx, integrators[0] if integrators else None)
    for node in body:
        if node.tag == "sensor":
            camera, spp, seed = _sensor(ctx, node)
            cameras.append(camera)
            settings.append((spp, seed))
        elif node.tag == "shape":
            item = _shape(ctx, node)
            (lights if isinstance(item, AreaLight) else objects).append(item)
        elif node.tag == "emitter":
            lights.append(_emitter(ctx, node))
    if not cameras:
        raise ctx.error(root, "no <sensor>: the scene needs a camera")
    if not objects:
        raise ctx.error(root, "no <shape> without an emitter: ir needs at least one object")
    with ctx.at(root):
        scene = Scene(objects, lights, cameras[0] if len(cameras) == 1 else cameras)
    spp, seed = settings[0]
    scene.render_settings = {"integrator": render["integrator"], "spp": spp, "seed": seed,
                             "max_depth": render["max_depth"], "rr_depth": render["rr_depth"]}
    return scene
