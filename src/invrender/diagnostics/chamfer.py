"""The Chamfer distance between two surfaces, the error measure of a reconstruction.

    d_C(A, B) = (mean_{a in P_A} min_{b in P_B} |a - b| + mean_{b in P_B} min_{a in P_A} |a - b|) / 2,

P_A, P_B points drawn uniformly by area on each surface (the mean of both directions, in the meshes' units; not
squared, so that it reads as a distance).
"""

from __future__ import annotations

import numpy as np
import torch


def sample_surface(vertices: torch.Tensor, faces: torch.Tensor, n: int, seed: int = 0) -> np.ndarray:
    """n points [n, 3] uniform by area on the triangles (vertices [V, 3], faces [F, 3]); float64."""
    V = vertices.detach().double().cpu().numpy()
    T = V[faces.long().cpu().numpy()]                                          # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("faces: the surface has no area to sample")
    rng = np.random.default_rng(seed)
    f = rng.choice(len(T), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], 1)                              # uniform barycentrics
    return np.einsum("nk,nkd->nd", w, T[f])


def chamfer_distance(vertices_a: torch.Tensor, faces_a: torch.Tensor, vertices_b: torch.Tensor,
                     faces_b: torch.Tensor, points: int = 50_000, seed: int = 0) -> dict:
    """{"chamfer": d_C, "a_to_b", "b_to_a": the two directed means} of the module docstring, from `points`
    samples per surface."""
    from scipy.spatial import cKDTree

    A = sample_surface(vertices_a, faces_a, points, seed)
    B = sample_surface(vertices_b, faces_b, points, seed + 1)
    # sliding-midpoint trees with exact node boxes: where the surfaces lie far apart against the points' spacing
    # (a failed reconstruction) the nearest-neighbour searches visit far fewer nodes than in scipy's default
    # median-split, compacted trees (a reconstruction 12 % of its diagonal off at 300k points a side: 16 s, not 106 s)
    tree = {"balanced_tree": False, "compact_nodes": False}
    a_to_b = float(cKDTree(B, **tree).query(A, workers=-1)[0].mean())
    b_to_a = float(cKDTree(A, **tree).query(B, workers=-1)[0].mean())
    return {"chamfer": 0.5 * (a_to_b + b_to_a), "a_to_b": a_to_b, "b_to_a": b_to_a}
