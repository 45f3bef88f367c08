"""Procedural asteroid: an icosphere displaced radially by multi-octave noise and a few craters.

The radius at unit direction u is r(u) = radius * s(u) * (1 + roughness * n(u) + c(u)), with s a random
triaxial stretch (asteroids are rarely round), n a sum of random plane waves sin(w . u + phase) over octaves
|w| = 2^k with amplitude 2^-k (a smooth spectrum falling like 1/f), normalised to unit peak, and c the
crater profiles. The topology is the icosphere's, so the mesh is watertight; shading is smooth.
"""

from __future__ import annotations

import numpy as np

from ..scene.mesh import Mesh
from .primitives import icosphere_part, to_mesh


def _noise(u: np.ndarray, rng: np.random.Generator, octaves: int, waves: int) -> np.ndarray:
    """Sum of random plane waves on unit directions u [V, 3] -> [V], peak |n| = 1."""
    n = np.zeros(len(u))
    for k in range(octaves):
        w = rng.normal(size=(waves, 3))
        w *= (2.0 ** k) * 1.5 / np.linalg.norm(w, axis=1, keepdims=True)
        phase = rng.uniform(0, 2 * np.pi, waves)
        n += np.sin(u @ w.T + phase).sum(1) * 2.0 ** -k / np.sqrt(waves)
    return n / np.abs(n).max()


def _craters(u: np.ndarray, rng: np.random.Generator, count: int, depth: float) -> np.ndarray:
    """Relative height [V] of `count` craters: a parabolic bowl inside angular radius rho, a raised rim
    decaying outside it. With d = angle / rho: h = rim + depth_j (d^2 - 1) for d < 1, rim exp(-((d-1)/0.35)^2)
    beyond (continuous at the rim)."""
    if count == 0:
        return np.zeros(len(u))
    c = rng.normal(size=(count, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    rho = rng.uniform(0.12, 0.45, count)  # angular radii, radians
    dep = depth * rho / 0.45 * rng.uniform(0.6, 1.0, count)
    rim = 0.25 * dep
    d = np.arccos(np.clip(u @ c.T, -1, 1)) / rho  # [V, count]
    h = np.where(d < 1, rim + dep * (d * d - 1), rim * np.exp(-(((d - 1) / 0.35) ** 2)))
    return h.sum(1)


def asteroid(seed: int = 0, subdivisions: int = 4, radius: float = 250.0, roughness: float = 0.12,
             craters: int = 12, crater_depth: float = 0.12, elongation: float = 0.3) -> Mesh:
    """A smooth-shaded, watertight asteroid of mean size about `radius` metres, deterministic in `seed`.

    subdivisions: icosphere level (20 * 4^s faces; 4 gives 5,120). roughness: amplitude of the noise relative
    to the radius. craters: their number; crater_depth: the deepest bowl relative to the radius.
    elongation: spread of the triaxial stretch (0 keeps a sphere-like body, 0.3 gives axes ~1 : 0.85 : 0.7).
    """
    for name, v in (("radius", radius), ("roughness", roughness), ("crater_depth", crater_depth),
                    ("elongation", elongation)):
        if not np.isfinite(v) or v < 0 or (name == "radius" and v == 0):
            raise ValueError(f"{name}: expected a finite {'positive' if name == 'radius' else 'non-negative'} "
                             f"number, got {v!r}")
    if roughness + crater_depth >= 0.8 or elongation >= 0.8:
        raise ValueError("roughness, crater_depth, elongation: too large, the surface would fold over itself")
    if not isinstance(craters, int) or craters < 0:
        raise ValueError(f"craters: expected a non-negative integer, got {craters!r}")
    rng = np.random.default_rng(seed)
    u, F = icosphere_part(subdivisions, 1.0)
    stretch = 1 - elongation * np.array([0.0, 0.5, 1.0]) * rng.uniform(0.8, 1.0, 3)
    r = 1 + roughness * _noise(u, rng, octaves=5, waves=8) + _craters(u, rng, craters, crater_depth)
    V = u * (radius * r)[:, None] * stretch
    mesh = to_mesh((V, F), "flat")
    mesh.normals = mesh.vertex_normals().detach()
    mesh.shading = "smooth"
    return mesh

