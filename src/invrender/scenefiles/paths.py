"""Files named by a scene file: resolved relative to the scene file's folder, and kept inside it unless the
user allows more (a scene from elsewhere must not read the rest of the machine)."""

from __future__ import annotations

from pathlib import Path


def resolve_inside(base: Path, name: str, field: str, allow_outside: bool = False) -> Path:
    """The file `name` (relative to the folder `base`, or absolute) that a scene file's `field` names. Raises
    ValueError naming the field when it resolves outside `base` (symbolic links followed) and `allow_outside`
    is False, or when no such file exists."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"{field}: expected a file name, got {name!r}")
    base = base.resolve()
    path = (base / name).resolve()
    if not allow_outside and not path.is_relative_to(base):
        raise ValueError(f"{field}: {name!r} resolves to {str(path)!r}, outside the scene's folder {str(base)!r}; "
                         "allow it with allow_outside=True (invrender render --allow-outside)")
    if not path.is_file():
        raise ValueError(f"{field}: no such file {name!r} (looked for {str(path)!r})")
    return path
