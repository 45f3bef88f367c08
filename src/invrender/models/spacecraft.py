"""Procedural spacecraft: a small satellite and a truss-and-modules space station, deterministic in `seed`.

Object frame (metres): the satellite's bus is centred at the origin, its solar arrays extend along +-x,
the dish looks along +z and the thruster points along -z. Closed parts (boxes, cylinders, cones) are
wound outward; the dish is an open surface.
"""

from __future__ import annotations

import numpy as np

from ..scene.mesh import Mesh
from .primitives import Part, box_part, cylinder_part, lathe_part, merge, rotation, to_mesh, transform


def _paraboloid_part(radius: float, focal: float, rings: int, segments: int) -> Part:
    """Open faceted paraboloid of revolution z = r^2 / (4 focal), apex at the origin, opening along +z.
    The apex is a single vertex, fanned to the first ring; faces wound with normals towards -z (outside)."""
    r = radius * np.arange(1, rings + 1) / rings
    V, F = lathe_part(r, r * r / (4 * focal), segments)
    apex = len(V)
    k = np.arange(segments)
    fan = np.stack([np.full(segments, apex), (k + 1) % segments, k], -1)
    # lathe faces face away from the axis for increasing z, i.e. out of the paraboloid's convex side
    return np.concatenate([V, [[0.0, 0.0, 0.0]]]), np.concatenate([F, fan])


def satellite(seed: int = 0, shading: str = "flat") -> Mesh:
    """A satellite-like mesh about 3.5-4 m across: a box bus, two solar panels on booms, a parabolic dish on
    a mast and a thruster cone; a few hundred faces. `seed` varies the proportions and the array tilt.
    shading: "flat" (face normals, the default) or "smooth" (area-weighted vertex normals)."""
    rng = np.random.default_rng(seed)
    j = lambda: 1 + rng.uniform(-0.1, 0.1)  # a 10 % jitter on each dimension
    bus = np.array([1.0 * j(), 1.2 * j(), 1.0 * j()])
    boom_len, panel = 0.25 * j(), np.array([1.1 * j(), 0.7 * j(), 0.03])
    tilt = rng.uniform(-0.5, 0.5)  # solar array rotation about x, radians
    parts: list[Part] = [box_part(bus)]
    # attached parts sink `overlap` into what carries them, as CAD parts do: faces that merely touch would be
    # coplanar, and a contact seam of coplanar faces is no mesh edge the boundary sampler could find
    overlap = 0.02
    for side in (-1.0, 1.0):
        root = side * (bus[0] / 2 - overlap)
        parts.append(box_part((boom_len + overlap, 0.06, 0.06), (root + side * (boom_len + overlap) / 2, 0, 0)))
        wing = transform(box_part(panel), rotation("x", tilt))
        parts.append(transform(wing, None, (root + side * (boom_len + panel[0] / 2), 0, 0)))
    mast = 0.18 * j()
    top = bus[2] / 2
    parts.append(box_part((0.08, 0.08, mast + overlap), (0, 0, top + (mast - overlap) / 2)))
    dish_r = 0.45 * j()
    dish = _paraboloid_part(dish_r, focal=0.35 * dish_r / 0.45, rings=6, segments=24)
    # tip the dish off the z axis a little so that it reads as a dish from the front
    parts.append(transform(dish, rotation("x", 0.25 * rng.uniform(-1, 1)), (0, 0, top + mast)))
    nozzle = lathe_part([0.2, 0.08, 0.05], [-0.3, -0.08, 0.0], 16, cap_start=True, cap_end=True)
    parts.append(transform(nozzle, None, (0, 0, -bus[2] / 2 + overlap)))
    return to_mesh(merge(parts), shading)


def space_station(seed: int = 0, modules: int = 4, shading: str = "flat") -> Mesh:
    """A truss-and-modules station about 30 m across: a square lattice truss along x, `modules`
    pressurised cylinders along z docked in a row at its centre, and pairs of solar wings at the truss
    ends. Deterministic in `seed` (module lengths, wing tilts); a few thousand faces."""
    if not isinstance(modules, int) or not 1 <= modules <= 12:
        raise ValueError(f"modules: expected an integer in [1, 12], got {modules!r}")
    rng = np.random.default_rng(seed)
    span, side, bays = 24.0, 1.0, 12
    parts: list[Part] = []
    # truss: four longerons along x and a cross-bar ring at each bay boundary
    for y in (-side / 2, side / 2):
        for z in (-side / 2, side / 2):
            parts.append(box_part((span, 0.08, 0.08), (0, y, z)))
    for x in np.linspace(-span / 2, span / 2, bays + 1):
        for size, c in (((0.08, side, 0.08), (0, 0, -side / 2)), ((0.08, side, 0.08), (0, 0, side / 2)),
                        ((0.08, 0.08, side), (0, -side / 2, 0)), ((0.08, 0.08, side), (0, side / 2, 0))):
            parts.append(box_part(size, (x + c[0], c[1], c[2])))
    # modules: a row of cylinders along z under the truss centre, joined end to end, centred on z = 0
    lengths, radii = rng.uniform(3.5, 6.0, modules), rng.uniform(1.0, 1.4, modules)
    ends = np.cumsum(lengths) - lengths.sum() / 2
    for length, radius, end in zip(lengths, radii, ends):
        parts.append(transform(cylinder_part(radius, length, 24), None, (0, -side / 2 - 1.6, end - length / 2)))
    # solar wings: two per truss end, above and below, tilted about x
    for x_end in (-span / 2, span / 2):
        for up in (-1.0, 1.0):
            wing = transform(box_part((3.0, 8.0, 0.05)), rotation("y", rng.uniform(-0.4, 0.4)))
            parts.append(transform(wing, None, (x_end, up * (side / 2 + 4.2), 0)))
    return to_mesh(merge(parts), shading)
