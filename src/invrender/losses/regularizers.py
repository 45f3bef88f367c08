"""Regularizers on a triangle mesh's vertex positions v [V, 3] (faces [F, 3] int64) and sparsity on parameters.

With N(i) the vertices sharing an edge with i and E the undirected edges:

    uniform Laplacian     mean_i |v_i - (1 / |N(i)|) sum_{j in N(i)} v_j|^2
    cotangent Laplacian   mean_i |sum_j w_ij (v_i - v_j) / sum_j w_ij|^2,  w_ij = (cot a_ij + cot b_ij) / 2 the
                          cotangent weights of the mesh as it is (held fixed: no gradient through them), a_ij, b_ij
                          the angles facing edge ij (one on a boundary edge)
    edge length           mean_{ij in E} (|v_i - v_j| - l0)^2
    normal consistency    mean over edges of exactly two faces of 1 - n_f . n_g (unit face normals)
    sparsity              sum |theta| (p = 1) or sum theta^2 (p = 2) over the given tensors

Each returns a scalar differentiable in v (or theta).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch


def _mesh(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(vertices, torch.Tensor) or vertices.dim() != 2 or vertices.shape[1] != 3:
        got = list(vertices.shape) if isinstance(vertices, torch.Tensor) else type(vertices).__name__
        raise ValueError(f"vertices: expected a tensor [V, 3], got {got}")
    if not vertices.is_floating_point():
        raise ValueError(f"vertices: expected floating-point positions, got dtype {vertices.dtype}")
    if (not isinstance(faces, torch.Tensor) or faces.dim() != 2 or faces.shape[1] != 3 or faces.shape[0] == 0
            or faces.is_floating_point()):
        got = f"{list(faces.shape)} {faces.dtype}" if isinstance(faces, torch.Tensor) else type(faces).__name__
        raise ValueError(f"faces: expected a non-empty integer tensor [F, 3], got {got}")
    if int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[0]:
        raise ValueError(f"faces: indices must lie in [0, {vertices.shape[0] - 1}] (the vertices), got "
                         f"[{int(faces.min())}, {int(faces.max())}]")
    return vertices, faces.long()


def mesh_edges(faces: torch.Tensor, V: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Undirected edges [E, 2] (i < j), each face corner's edge index [F, 3] (edge k of a face joins corners k and
    k + 1), and the number of faces on each edge [E]."""
    a = faces
    b = faces.roll(-1, dims=1)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    key, inverse, counts = torch.unique((lo * V + hi).reshape(-1), return_inverse=True, return_counts=True)
    return torch.stack([key // V, key % V], -1), inverse.reshape(-1, 3), counts


def _neighbour_mean(v: torch.Tensor, edges: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """sum_j w_ij (v_i - v_j) / sum_j w_ij [V, 3] over the edges ij (both directions); 0 for an isolated vertex."""
    i, j = torch.cat([edges[:, 0], edges[:, 1]]), torch.cat([edges[:, 1], edges[:, 0]])
    ww = torch.cat([w, w])
    num = torch.zeros_like(v).index_add(0, i, ww[:, None] * (v[i] - v[j]))
    den = torch.zeros(v.shape[0], dtype=v.dtype, device=v.device).index_add(0, i, ww)
    return num / torch.where(den.abs() > 1e-12, den, torch.ones_like(den))[:, None]


def uniform_laplacian(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """mean_i |v_i - mean of its neighbours|^2 (module docstring), in units of vertices^2."""
    v, f = _mesh(vertices, faces)
    edges = mesh_edges(f, v.shape[0])[0]
    return (_neighbour_mean(v, edges, torch.ones(edges.shape[0], dtype=v.dtype)) ** 2).sum(-1).mean()


def cotangent_weights(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Edges [E, 2] and their cotangent weights w_ij = (cot a_ij + cot b_ij) / 2 [E] (no gradient)."""
    v, f = _mesh(vertices, faces)
    edges, corner_edge, _ = mesh_edges(f, v.shape[0])
    with torch.no_grad():
        tri = v.detach()[f]  # [F, 3, 3]
        w = torch.zeros(edges.shape[0], dtype=v.dtype)
        for k in range(3):  # the angle at corner k + 2 faces edge k (corners k, k + 1)
            p, q, r = tri[:, k], tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]
            u, s = p - r, q - r
            cot = (u * s).sum(-1) / torch.linalg.cross(u, s).norm(dim=-1).clamp_min(1e-12)
            w.index_add_(0, corner_edge[:, k], 0.5 * cot)
    return edges, w


def cotangent_laplacian(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """mean_i |sum_j w_ij (v_i - v_j) / sum_j w_ij|^2 with the cotangent weights (module docstring)."""
    v, f = _mesh(vertices, faces)
    edges, w = cotangent_weights(v, f)
    return (_neighbour_mean(v, edges, w) ** 2).sum(-1).mean()


def edge_length(vertices: torch.Tensor, faces: torch.Tensor, target: float = 0.0) -> torch.Tensor:
    """mean over the undirected edges of (|v_i - v_j| - target)^2; target >= 0 in the vertices' units."""
    if not isinstance(target, (int, float)) or isinstance(target, bool) or not target >= 0:
        raise ValueError(f"target: expected an edge length >= 0, got {target!r}")
    v, f = _mesh(vertices, faces)
    edges = mesh_edges(f, v.shape[0])[0]
    return (((v[edges[:, 0]] - v[edges[:, 1]]).norm(dim=-1) - target) ** 2).mean()


def normal_consistency(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """mean over the edges shared by exactly two faces of 1 - n_f . n_g, unit face normals (0 on a plane, 2 on a
    folded-over sheet); 0 for a mesh without such an edge."""
    v, f = _mesh(vertices, faces)
    _, corner_edge, counts = mesh_edges(f, v.shape[0])
    tri = v[f]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    e = corner_edge.reshape(-1)
    face = torch.arange(f.shape[0]).repeat_interleave(3)
    order = torch.argsort(e, stable=True)
    e, face = e[order], face[order]
    pair = (counts[e] == 2)
    first = pair & torch.cat([e[1:] == e[:-1], torch.zeros(1, dtype=torch.bool)])  # the first of each pair
    idx = first.nonzero()[:, 0]
    if idx.numel() == 0:
        return v.sum() * 0
    return (1 - (n[face[idx]] * n[face[idx + 1]]).sum(-1)).mean()


def sparsity(parameters: torch.Tensor | Mapping[str, torch.Tensor] | Iterable[torch.Tensor], p: int = 1
             ) -> torch.Tensor:
    """sum |theta| (p = 1, the lasso) or sum theta^2 (p = 2) over a tensor, a dict of named tensors (e.g. a
    selection of Scene.parameters()) or an iterable of tensors."""
    if p not in (1, 2):
        raise ValueError(f"p: expected 1 (L1) or 2 (squared L2), got {p!r}")
    if isinstance(parameters, torch.Tensor):
        tensors = [parameters]
    elif isinstance(parameters, Mapping):
        tensors = list(parameters.values())
    else:
        tensors = list(parameters)
    if not tensors or not all(isinstance(t, torch.Tensor) and t.is_floating_point() for t in tensors):
        raise ValueError("parameters: expected floating-point tensors (a tensor, a dict of them or a list)")
    return sum((t.abs().sum() if p == 1 else (t * t).sum()) for t in tensors)
