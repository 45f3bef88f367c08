"""Where a mesh passes through itself: the curves along which two of its triangles intersect.

CAD models of spacecraft are assemblies of parts that sink into each other (a boom into the bus, a mast into
a dish). Where part A's faces pierce part B's, the image shows a discontinuity (A's shading against B's) that
lies on no mesh edge. These segments are found once per mesh, in its own frame, with the ray queries: every
edge (a, b) is traced from a to b; a hit on a triangle h that shares no vertex with the edge is a crossing
point p = a + s (b - a), s = n_h . (v_h - a) / n_h . (b - a). Each crossing is an end point of the segment of
(f, h) for both faces f of the edge; a face pair with two end points is a segment, one with more (a corner found
from both faces' edges) spans its two extreme ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..accel import RayAccel
from ..accel.base import fingerprint
from ..scene.mesh import Mesh
from ..vecmath import dot, length, ray_plane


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
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return A + ray_plane(A, B - A, tri[:, 0], n)[:, None] * (B - A)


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
    # each crossing (edge e, face h) is an end point of the segments (f, h), f a face of e
    f = adj[e_idx]  # [C, K]
    rec = []
    for c in range(f.shape[1]):
        ok = f[:, c] >= 0
        fe, he = f[ok, c], h[e_idx[ok]]
        rec.append((torch.minimum(fe, he), torch.maximum(fe, he), E[e_idx[ok], 0], E[e_idx[ok], 1], he))
    lo, hi, ea, eb, ph = (torch.cat(t) for t in zip(*rec))
    F = faces.shape[0]
    code = lo * F + hi
    order = torch.argsort(code, stable=True)
    code, ea, eb, ph, lo, hi = code[order], ea[order], eb[order], ph[order], lo[order], hi[order]
    _, counts = torch.unique_consecutive(code, return_counts=True)
    first = torch.cumsum(counts, 0) - counts
    pair = (counts >= 2).nonzero()[:, 0]
    i0, i1 = first[pair], first[pair] + 1
    many = counts[pair] > 2
    if bool(many.any()):
        i0[many], i1[many] = _extremes(V, faces, ea, eb, ph, lo, hi, counts, pair[many])
    ends = torch.stack([torch.stack([ea[i0], eb[i0], ph[i0]], -1), torch.stack([ea[i1], eb[i1], ph[i1]], -1)], 1)
    out = Intersections(torch.stack([lo[i0], hi[i0]], -1), ends)
    if len(_CACHE) > 32:
        _CACHE.clear()
    _CACHE[key] = out
    return out


def _extremes(V, faces, ea, eb, ph, lo, hi, counts, groups) -> tuple[torch.Tensor, torch.Tensor]:
    """The records [G] x 2 of the two extreme end points, along the pair's line n_lo x n_hi, of the face pairs
    `groups` [G] that have more than two (some coincide: where two creases cross on a plane both parts share,
    the corner is found once from each face's edge); the segment spans them. Records (ea, eb, ph, lo, hi [R])
    are sorted by pair, counts [pairs] of each."""
    R = ea.shape[0]
    pair_of = torch.repeat_interleave(torch.arange(counts.shape[0]), counts)        # [R]
    slot = torch.full((counts.shape[0],), -1, dtype=torch.int64)
    slot[groups] = torch.arange(groups.shape[0])
    k = (slot[pair_of] >= 0).nonzero()[:, 0]                                     # the groups' records
    g = slot[pair_of[k]]
    tri_lo, tri_hi = V[faces[lo[k]]], V[faces[hi[k]]]
    u = torch.linalg.cross(torch.linalg.cross(tri_lo[:, 1] - tri_lo[:, 0], tri_lo[:, 2] - tri_lo[:, 0]),
                           torch.linalg.cross(tri_hi[:, 1] - tri_hi[:, 0], tri_hi[:, 2] - tri_hi[:, 0]))
    t = (_crossing(V, faces, ea[k], eb[k], ph[k]) * u).sum(-1)
    out = []
    for reduce in ("amin", "amax"):
        best = t.new_zeros(groups.shape[0]).scatter_reduce(0, g, t, reduce, include_self=False)
        at = torch.where(t == best[g], k, R)                                      # the first record at it
        out.append(torch.full_like(groups, R).scatter_reduce(0, g, at, "amin"))
    return out[0], out[1]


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
