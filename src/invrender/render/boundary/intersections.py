"""Where a mesh passes through itself: the curves along which two of its triangles intersect.

CAD models of spacecraft are assemblies of parts that sink into each other (a boom into the bus, a mast into
a dish). Where part A's faces pierce part B's, the image shows a discontinuity (A's shading against B's) that
lies on no mesh edge. These segments are found once per mesh, in its own frame. The ray queries name the
face pairs that cross: every edge (a, b) is traced from a to b, and a hit on a triangle h that shares no vertex
with the edge pairs h with both faces f of the edge. Each pair's segment then comes from the two triangles
alone: of the six points p = a + s (b - a), s = n_h . (v_h - a) / n_h . (b - a), where an edge of one crosses
the other's plane, the two extreme ones inside both (the ray hits themselves are not used: a crossing exactly
on a triangle's border is hit or missed as float rounding falls).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...accel import RayAccel
from ...accel.base import fingerprint
from ...scene.mesh import Mesh
from ...vecmath import dot, length, ray_plane, triangle_normal


@dataclass
class Intersections:
    """Segments [S] of triangle pairs faces [S, 2]; end point k of segment i is where the edge
    (ends[i, k, 0], ends[i, k, 1]) crosses the plane of face ends[i, k, 2]."""

    faces: torch.Tensor
    ends: torch.Tensor

    def endpoints(self, V: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End points [S, 3] x 2 from vertex positions V [V, 3] (differentiable in V)."""
        return tuple(_crossing(V, faces, self.ends[:, k, 0], self.ends[:, k, 1], self.ends[:, k, 2])
                     for k in range(2))


def _crossing(V: torch.Tensor, faces: torch.Tensor, a: torch.Tensor, b: torch.Tensor, h: torch.Tensor
              ) -> torch.Tensor:
    """Where the edges (a, b) [C] (vertex indices) cross the planes of faces h [C] -> points [C, 3]."""
    A, B, tri = V[a], V[b], V[faces[h]]
    return A + ray_plane(A, B - A, tri[:, 0], triangle_normal(tri))[:, None] * (B - A)


_CACHE: dict = {}


@torch.no_grad()
def self_intersections(mesh: Mesh, V: torch.Tensor, accel: RayAccel) -> Intersections:
    """The self-intersection segments of `mesh` with object-frame vertices V [V, 3] (cached per geometry)."""
    key = (id(mesh), fingerprint(V))
    if key in _CACHE:
        return _CACHE[key]
    V = V.detach()
    faces = mesh.faces
    E_all, adj_all = mesh.edges()
    e_idx, h = _edge_crossings(V[E_all[:, 0]], V[E_all[:, 1]], accel)
    h = mesh.first_copies()[h]  # a face's twin (same corners) is the same face: its crossings pair with the face's
    E, adj = E_all[e_idx], adj_all[e_idx]
    d = V[E[:, 1]] - V[E[:, 0]]
    welded = mesh.welded_faces()  # edges() names vertices by their welded index
    shares = (welded[h] == E[:, :1]).any(-1) | (welded[h] == E[:, 1:]).any(-1)
    # a crossing is well defined only through a proper triangle and not at a grazing angle: skip degenerate
    # faces (zero area or a sliver: the sine of the angle at their first vertex < 1e-6) and edges within
    # 1e-4 rad of the plane
    tri = V[faces[h]]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = torch.linalg.cross(e1, e2)
    n_len = length(n)
    proper = n_len > 1e-6 * length(e1) * length(e2)
    steep = dot(n, d).abs() > 1e-4 * n_len * length(d)
    e_idx = (~shares & proper & steep).nonzero()[:, 0]  # the crossings kept: edge E[e_idx] through face h[e_idx]
    none = Intersections(torch.zeros(0, 2, dtype=torch.int64), torch.zeros(0, 2, 3, dtype=torch.int64))
    if e_idx.numel() == 0:
        _CACHE[key] = none
        return none
    # each crossing (edge e, face h) names the face pairs (f, h), f a face of e, that cross; their segment is
    # found from the two triangles themselves (a crossing exactly on a triangle's border, common where CAD
    # panels of one size cross along their whole width, is hit or missed by the ray query as float rounding falls)
    f = adj[e_idx]  # [C, K]
    he = h[e_idx][:, None].expand_as(f)
    ok = f >= 0
    F = faces.shape[0]
    code = torch.unique(torch.minimum(f[ok], he[ok]) * F + torch.maximum(f[ok], he[ok]))
    lo, hi = code // F, code % F
    ends, found = _segments(V, faces, lo, hi)
    out = Intersections(torch.stack([lo, hi], -1)[found], ends[found])
    if len(_CACHE) > 32:
        _CACHE.clear()
    _CACHE[key] = out
    return out


def _segments(V: torch.Tensor, faces: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """The segment along which triangles lo and hi [P] cross: of the six points where an edge of one crosses
    the other's plane, those inside both triangles (to 1e-6 of their size), the two extreme ones along the
    planes' common line n_lo x n_hi. -> (end records [P, 2, 3] as in Intersections.ends, found [P]: the
    triangles pass through each other, each with corners on both sides of the other's plane, along a segment
    of non-zero length)."""
    P = lo.shape[0]
    f_lo, f_hi = faces[lo], faces[hi]
    nxt = torch.tensor([1, 2, 0])
    a = torch.cat([f_lo, f_hi], 1)                                    # [P, 6] edge starts
    b = torch.cat([f_lo[:, nxt], f_hi[:, nxt]], 1)                    # edge ends
    h = torch.cat([hi[:, None].expand(P, 3), lo[:, None].expand(P, 3)], 1)  # the plane each edge crosses
    A, B, tri = V[a], V[b], V[faces[h]]                               # [P, 6, 3], [P, 6, 3, 3]
    n = triangle_normal(tri)
    d = B - A
    den = dot(n, d)
    size = length(d).amax(-1, keepdim=True)                           # [P, 1]
    steep = den.abs() > 1e-4 * length(n) * length(d)
    s = ray_plane(A, d, tri[..., 0, :], n)
    p = A + s[..., None] * d
    tol = 1e-6
    inside = steep & (s >= -tol) & (s <= 1 + tol)
    for k in range(3):  # on the inner side of each edge of the triangle whose plane is crossed, to tol * size
        e0, e1 = tri[..., k, :], tri[..., (k + 1) % 3, :]
        side = dot(torch.linalg.cross(e1 - e0, p - e0), n)  # = (distance inside) |e1 - e0| |n|
        inside &= side >= -tol * size * length(e1 - e0) * length(n)
    n_hi, n_lo = n[:, 0], n[:, 3]  # the planes that lo's and hi's edges cross
    u = torch.linalg.cross(n_lo, n_hi)                                 # [P, 3]
    t = dot(p, u[:, None, :].expand_as(p))
    big = torch.finfo(t.dtype).max
    i0 = torch.where(inside, t, torch.full_like(t, big)).argmin(-1)
    i1 = torch.where(inside, t, torch.full_like(t, -big)).argmax(-1)
    rows = torch.arange(P)
    span = (p[rows, i1] - p[rows, i0]).norm(dim=-1)
    found = (inside.sum(-1) >= 2) & (span > tol * size[:, 0]) & (length(u) > 1e-6 * length(n_lo) * length(n_hi))
    # each passes through the other's plane (a part that only touches it, an edge resting on a face, crosses nothing)
    for T, m, o in ((V[f_lo], n_hi, V[f_hi][:, 0]), (V[f_hi], n_lo, V[f_lo][:, 0])):
        dist = dot(T - o[:, None, :], m[:, None, :].expand_as(T)) / length(m)[:, None]
        found &= (dist.amax(-1) > tol * size[:, 0]) & (dist.amin(-1) < -tol * size[:, 0])
    rec = torch.stack([a, b, h], -1)                                  # [P, 6, 3]
    return torch.stack([rec[rows, i0], rec[rows, i1]], 1), found


MAX_CROSSINGS = 16  # faces one edge may pass through (a box face's diagonal through a boom: two)


def _edge_crossings(a: torch.Tensor, b: torch.Tensor, accel: RayAccel) -> tuple[torch.Tensor, torch.Tensor]:
    """Every face that the edges (a, b) [E, 3] pass through, not only the nearest: (edge index [C], face [C]).
    Each edge is traced from a to b, and again from just past each hit until nothing is left on it; the ends
    (1e-4 of the edge's length) are skipped, where the edge meets its own faces."""
    d = b - a
    start = 1e-4
    s0 = torch.full((a.shape[0],), start, dtype=a.dtype)
    live = torch.arange(a.shape[0])
    edges, hits = [], []
    for _ in range(MAX_CROSSINGS):
        if live.numel() == 0:
            break
        s, h = accel.intersect(a[live] + s0[live, None] * d[live], d[live], (1 - start) - s0[live])
        found = h >= 0
        edges.append(live[found])
        hits.append(h[found])
        s0[live[found]] += s[found] + start
        live = live[found]
    return torch.cat(edges), torch.cat(hits)
