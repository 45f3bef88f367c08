"""Geometric primitives for the procedural models: icosphere, box, backdrop, and the numpy parts
(cylinders, cones, paraboloids) that spacecraft are assembled from.

Parts are `(vertices [V, 3] float64, faces [F, 3] int64)` numpy pairs in metres; closed parts are wound
counter-clockwise seen from outside (outward normals, positive signed volume).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..scene.mesh import Mesh

Part = tuple[np.ndarray, np.ndarray]


def _check_size(value, name: str, n: int) -> np.ndarray:
    a = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name}: expected positive finite sizes, got {value!r}")
    return a


def _check_vector(value, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite 3-vector, got {value!r}")
    return a


def to_mesh(part: Part, shading: str = "flat") -> Mesh:
    """A numpy part -> ir.Mesh (float32 vertices); "smooth" stores area-weighted vertex normals."""
    if shading not in ("flat", "smooth"):
        raise ValueError(f"shading: expected 'flat' or 'smooth', got {shading!r}")
    V, F = part
    mesh = Mesh(torch.from_numpy(V.astype(np.float32)), torch.from_numpy(F.astype(np.int64)), shading=shading)
    if shading == "smooth":
        mesh.normals = mesh.vertex_normals().detach()
    return mesh


def merge(parts: Sequence[Part]) -> Part:
    """Concatenate parts into one (faces re-indexed)."""
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return (np.concatenate([v for v, _ in parts]), np.concatenate([f + o for (_, f), o in zip(parts, offsets)]))


def transform(part: Part, R: np.ndarray | None = None, t: Sequence[float] = (0, 0, 0)) -> Part:
    """Apply X -> R X + t to a part (R a rotation, so the winding is kept)."""
    V, F = part
    R = np.eye(3) if R is None else R
    return V @ R.T + np.asarray(t, dtype=np.float64), F


def rotation(axis: str, angle: float) -> np.ndarray:
    """Rotation matrix [3, 3] by `angle` radians about the world axis "x", "y" or "z" (right-handed)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def box_part(size: Sequence[float] | float = 1.0, center: Sequence[float] = (0, 0, 0)) -> Part:
    """Axis-aligned box, 8 vertices and 12 outward-wound triangles."""
    s = _check_size(size, "size", 3) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    # vertex index = 4 * (x > 0) + 2 * (y > 0) + (z > 0); each quad listed counter-clockwise from outside
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return corners * s + _check_vector(center, "center"), faces


def _ring_grid(rings: np.ndarray, segments: int) -> np.ndarray:
    """Quads between consecutive rings of `segments` vertices (ring r starts at r * segments) -> triangles
    wound counter-clockwise when the rings advance along +axis and the angle increases counter-clockwise."""
    r = np.arange(len(rings) - 1)[:, None]
    k = np.arange(segments)[None, :]
    a = r * segments + k
    b = r * segments + (k + 1) % segments
    c, d = a + segments, b + segments
    return np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])


def lathe_part(profile_r: Sequence[float], profile_z: Sequence[float], segments: int = 24,
               cap_start: bool = False, cap_end: bool = False) -> Part:
    """Surface of revolution about +z of the profile (r_i, z_i), with optional flat caps.

    The side faces face away from the axis when z increases along the profile (a cylinder, a cone);
    caps close the first / last ring so a closed part is wound outward.
    """
    r = np.asarray(profile_r, dtype=np.float64)
    z = np.asarray(profile_z, dtype=np.float64)
    if r.shape != z.shape or r.ndim != 1 or len(r) < 2 or np.any(r < 0):
        raise ValueError("profile_r: expected >= 2 non-negative radii matching profile_z")
    if segments < 3:
        raise ValueError(f"segments: expected >= 3, got {segments}")
    phi = 2 * np.pi * np.arange(segments) / segments
    V = np.stack([r[:, None] * np.cos(phi), r[:, None] * np.sin(phi), np.broadcast_to(z[:, None], (len(r), segments))],
                 -1).reshape(-1, 3)
    F = [_ring_grid(r, segments)]
    k = np.arange(segments)
    extra = []
    for on, ring, sign in ((cap_start, 0, -1), (cap_end, len(r) - 1, 1)):
        if on:
            centre = len(V) + len(extra)
            extra.append([0.0, 0.0, z[ring]])
            a, b = ring * segments + k, ring * segments + (k + 1) % segments
            tri = np.stack([np.full(segments, centre), a, b], -1)
            F.append(tri if sign > 0 else tri[:, ::-1])
    if extra:
        V = np.concatenate([V, np.array(extra)])
    return V, np.concatenate(F).astype(np.int64)


def cylinder_part(radius: float, length: float, segments: int = 24) -> Part:
    """Closed cylinder of `radius` along z from -length/2 to length/2."""
    _check_size([radius, length], "radius, length", 2)
    return lathe_part([radius, radius], [-length / 2, length / 2], segments, True, True)


def icosphere_part(subdivisions: int = 3, radius: float = 1.0) -> Part:
    """Icosahedron subdivided `subdivisions` times (20 * 4^s faces), vertices projected on the sphere."""
    if not isinstance(subdivisions, int) or not 0 <= subdivisions <= 8:
        raise ValueError(f"subdivisions: expected an integer in [0, 8], got {subdivisions!r}")
    _check_size(radius, "radius", 1)
    g = (1 + 5 ** 0.5) / 2
    V = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g], [0, -1, -g], [0, 1, -g],
                  [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=np.float64)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                  [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                  [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(subdivisions):
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        key = np.sort(e, axis=1)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        mid = V[uniq].mean(1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = (inv.reshape(3, -1) + len(V)).T  # midpoint of edges (01, 12, 20) of each face
        a, b, c = F.T
        F = np.concatenate([np.stack([a, m[:, 0], m[:, 2]], 1), np.stack([b, m[:, 1], m[:, 0]], 1),
                            np.stack([c, m[:, 2], m[:, 1]], 1), m])
        V = np.concatenate([V, mid])
    return V * radius, F


def icosphere(subdivisions: int = 3, radius: float = 1.0) -> Mesh:
    """Smooth-shaded icosphere centred at the origin: 20 * 4^subdivisions faces, radius in metres,
    vertex normals the exact sphere normals. subdivisions=5 gives the 20,480-face benchmark sphere."""
    V, F = icosphere_part(subdivisions, radius)
    mesh = to_mesh((V, F), "flat")
    mesh.normals = torch.from_numpy((V / radius).astype(np.float32))
    mesh.shading = "smooth"
    return mesh


def box(size: Sequence[float] | float = 1.0, center: Sequence[float] = (0, 0, 0)) -> Mesh:
    """Flat-shaded axis-aligned box: size (sx, sy, sz) or a cube edge, in metres, centred at `center`."""
    return to_mesh(box_part(size, center), "flat")


def backdrop(size: Sequence[float] | float = 10.0, z: float = 0.0) -> Mesh:
    """A flat quad (2 triangles) in the plane Z = z, facing +z, of size (sx, sy) (or a square side) centred
    on the z axis: a wall that catches shadows. Place it with an ir.Pose to face another way."""
    sx, sy = _check_size(size, "size", 2) / 2
    if not np.isfinite(z):
        raise ValueError(f"z: expected a finite depth, got {z!r}")
    V = np.array([[-sx, -sy, z], [sx, -sy, z], [sx, sy, z], [-sx, sy, z]], dtype=np.float64)
    return to_mesh((V, np.array([[0, 1, 2], [0, 2, 3]])), "flat")


def rectangle() -> Mesh:
    """Mitsuba's `rectangle`: the flat quad [-1, 1]^2 in the plane z = 0, facing +z (2 triangles wound
    counter-clockwise seen from +z). uv follow Mitsuba's layout, u = (x + 1)/2 and Mitsuba's v = (y + 1)/2 counted
    down the image, stored in ir's v-up convention: uv = ((x + 1)/2, (1 - y)/2), so a bitmap lands where Mitsuba
    puts it (its top row along y = -1)."""
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64)
    mesh = to_mesh((V, np.array([[0, 1, 2], [0, 2, 3]])), "flat")
    mesh.uv = torch.from_numpy(np.stack([(V[:, 0] + 1) / 2, (1 - V[:, 1]) / 2], -1).astype(np.float32))
    return mesh
