"""Remeshing between the coarse-to-fine stages of a reconstruction.

`subdivide`: every edge split at its midpoint. Each triangle (a, b, c) becomes four, (a, m_ab, m_ca), (b, m_bc,
m_ab), (c, m_ca, m_bc), (m_ab, m_bc, m_ca), with one new vertex per edge shared by the faces on both sides: a
closed manifold stays closed and manifold, the winding is kept, and the surface is unchanged (the new vertices lie
on the old faces), so the optimisation goes on from where the coarser stage stopped with four times the faces.
Faces keep their shape: where the surface grew a thin part (an ear, a horn) they stay stretched.

`isotropic_remesh`: Botsch and Kobbelt's isotropic remeshing (2004), through gpytoolbox's `remesh_botsch`: edges
longer than 4/3 h split, shorter than 4/5 h collapsed, flips toward valence 6, tangential relaxation and
projection onto the input surface, repeated; every edge ends near h, so a stage after it starts from
well-shaped triangles wherever the coarser stage stretched them. A result that is not a closed, consistently
wound manifold of the input's genus is refused (None), and the caller splits edges instead.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from ..scene.cleaning import closed_parts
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


REMESH_ROUNDS = 10  # split / collapse / flip / relax rounds of an isotropic remeshing


def _closed_euler(faces: torch.Tensor) -> tuple[bool, int]:
    """Whether the mesh is closed and consistently wound (scene/cleaning.closed_parts, as one part), and its
    Euler characteristic V - E + F."""
    _, consistent = closed_parts(faces, torch.zeros(faces.shape[0], dtype=torch.long))
    edges = unique_rows(torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).sort(1).values)[0]
    return bool(consistent[0]), int(torch.unique(faces).numel() - edges.shape[0] + faces.shape[0])


def isotropic_remesh(vertices: torch.Tensor, faces: torch.Tensor, edge_length: float
                     ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Isotropic remeshing (module docstring) of a closed manifold: vertices [V, 3], faces [F, 3] -> vertices
    [V', 3], faces [F', 3] with edges near `edge_length` (scene units; half the mean edge gives about four times
    the faces), or None when the result would not be closed, manifold and of the input's Euler characteristic."""
    with warnings.catch_warnings():  # gpytoolbox's own imports warn of deprecated numpy / scipy names
        warnings.simplefilter("ignore", DeprecationWarning)
        import gpytoolbox

    if not edge_length > 0:
        raise ValueError(f"edge_length: expected a length > 0, got {edge_length!r}")
    closed, chi = _closed_euler(faces.long())
    if not closed:
        return None
    V2, F2 = gpytoolbox.remesh_botsch(vertices.detach().double().cpu().numpy(),
                                      faces.detach().cpu().numpy().astype(np.int32), i=REMESH_ROUNDS,
                                      h=float(edge_length), project=True)
    F2 = torch.as_tensor(np.asarray(F2), dtype=torch.long)
    if F2.shape[0] == 0 or _closed_euler(F2) != (True, chi):
        return None
    return torch.as_tensor(np.asarray(V2), dtype=vertices.dtype), F2


def mean_edge_length(vertices: torch.Tensor, faces: torch.Tensor) -> float:
    """The mean length of the faces' edges (each interior edge counted from both sides)."""
    F = faces.long()
    return float((vertices[F[:, [1, 2, 0]]] - vertices[F]).norm(dim=-1).mean())
