"""Procedural models the project generates itself (deterministic in their seed) and the benchmark scenes."""

from . import scenes
from .asteroid import asteroid
from .primitives import backdrop, box, icosphere
from .spacecraft import satellite, space_station

__all__ = ["asteroid", "backdrop", "box", "icosphere", "satellite", "scenes", "space_station"]
