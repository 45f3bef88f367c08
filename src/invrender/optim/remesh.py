"""Remeshing between the coarse-to-fine stages of a reconstruction: every edge split at its midpoint.

Each triangle (a, b, c) becomes four, (a, m_ab, m_ca), (b, m_bc, m_ab), (c, m_ca, m_bc), (m_ab, m_bc, m_ca), with
one new vertex per edge shared by the faces on both sides: a closed manifold stays closed and manifold, the
winding is kept, and the surface is unchanged (the new vertices lie on the old faces), so the optimisation goes
on from where the coarser stage stopped with four times the faces.
"""

from __future__ import annotations

import torch

from ..scene.mesh import unique_rows


def subdivide(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Midpoint subdivision: vertices [V, 3], faces [F, 3] -> vertices [V + E, 3], faces [4F, 3] (E the edges;
    the first V vertices are the given ones, in order)."""
    if vertices.dim() != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices: expected [V, 3], got {list(vertices.shape)}")
    if faces.dim() != 2 or faces.shape[1] != 3 or faces.shape[0] == 0 or faces.is_floating_point():
        raise ValueError(f"faces: expected a non-empty integer tensor [F, 3], got {list(faces.shape)}")
    F = faces.long()
    e = torch.cat([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])                 # [3F, 2]: edges ab, bc, ca
    edges, inverse, _ = unique_rows(e.sort(dim=1).values)
    midpoints = 0.5 * (vertices[edges[:, 0]] + vertices[edges[:, 1]])
    m = inverse.reshape(3, -1).T + vertices.shape[0]                             # [F, 3]: m_ab, m_bc, m_ca
    a, b, c = F.T
    out = torch.cat([torch.stack([a, m[:, 0], m[:, 2]], 1), torch.stack([b, m[:, 1], m[:, 0]], 1),
                     torch.stack([c, m[:, 2], m[:, 1]], 1), m])
    return torch.cat([vertices, midpoints]), out
