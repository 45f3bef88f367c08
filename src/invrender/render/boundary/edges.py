"""Edge samples, the currency of the boundary estimators: where on a moving image-plane curve a sample lies,
its normal, and the jump it carries; plus the candidate-edge selection and the stratified arc-length sampling
that the primary (camera) and shadow estimators share."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch

from ...accel.base import fingerprint
from ...vecmath import EDGE_ON, dot, normalize
from ..sampling import uniform
from ..world import World, project, trace

DEPTH_TOL = 2e-6  # relative depth within which a surface is at an edge point, neither in front of it nor behind
EDGE_DENSITY = 8.0  # default edge samples per pixel of candidate curve in the image (complex CAD meshes)


def stratified_pick(lengths: torch.Tensor, M: int, seed: int, counter: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """M points spread over the concatenated edges by stratified sampling of arc length: the k-th point lies
    at s_k = (k + xi_k) / M * sum(lengths). Each point's density is uniform in length (pdf = 1 / sum(lengths)),
    and every stretch of edge receives its proportional share, so that the large opposite-signed
    contributions of a closed outline cancel in the estimate instead of adding variance.
    -> (edge index [M], position along that edge in [0, 1] [M])."""
    cum = torch.cumsum(lengths.double(), 0)
    total = cum[-1]
    s = (torch.arange(M, dtype=torch.float64) + uniform(seed, counter, 0).double()) / M * total
    pick = torch.searchsorted(cum, s, right=True).clamp_max(lengths.shape[0] - 1)
    before = cum[pick] - lengths[pick].double()
    u = ((s - before) / lengths[pick].double().clamp_min(1e-30)).clamp(0, 1)
    return pick, u.to(lengths.dtype)


def own_face(world: World, j: int, obj: torch.Tensor, prim: torch.Tensor, F: torch.Tensor) -> torch.Tensor:
    """bool [N]: hit (obj, prim) [N] is one of object j's faces F [N, K] (-1 pads) or a repeat of one (a face
    with the same three corners, e.g. the opposite-winding twin that makes a CAD sheet double-sided: the same
    surface, which the edge adjacency lists once)."""
    mine = (obj == j) & (prim >= 0)
    first = world.objects[j].mesh.first_copies()[torch.where(mine, prim, 0)]  # another object's prim: any index
    return mine & (first[:, None] == F).any(-1)


def trace_past(world: World, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, j: int, F: torch.Tensor,
               step: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Nearest hit (s, obj, prim, b12) along rays o + s d [N, 3] of views b that is none of object j's faces
    F [N, K] (-1 pads) or their repeats: the faces of an edge, which a ray through the edge grazes, are stepped
    over (by `step` [N] past each such hit). Rays through the edge itself rather than beside it: an offset ray
    would step over whatever lies closer to the edge than the offset (the panels of CAD spacecraft are two
    sheets millimetres apart)."""
    hits = trace(world, b, o, d, barycentrics=True)
    for _ in range(2 * F.shape[1]):  # each face and its twin
        own = own_face(world, j, hits[1], hits[2], F).nonzero()[:, 0]
        if own.numel() == 0:
            break
        s0 = hits[0][own] + step[own]
        again = trace(world, b[own], o[own] + s0[:, None] * d[own], d[own], barycentrics=True)
        again = (again[0] + s0, *again[1:])
        hits = tuple(h.index_copy(0, own, a) for h, a in zip(hits, again))
    return hits


def view_vertices(world: World, j: int, b: int) -> torch.Tensor:
    ow = world.objects[j]
    return ow.world_vertices[b if ow.R.shape[0] > 1 else 0]


def facing(V: torch.Tensor, faces: torch.Tensor, eye: torch.Tensor | None, direction: torch.Tensor | None):
    """Face normals [F, 3] and the sign of n . (c - eye) (or n . direction): which side the viewer sees."""
    tri = V[faces]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    view = (tri.mean(1) - eye) if eye is not None else direction.expand_as(n)
    return n, dot(n, view) > 0


def edge_frame(V: torch.Tensor, faces: torch.Tensor, edges: torch.Tensor, adj: torch.Tensor
               ) -> tuple[torch.Tensor, ...]:
    """What `fold_weights` needs of the geometry, whatever the viewer: the edges' end points P0, P1 [E, 3] and
    their first two faces' third vertices less P0, r0, r1 [E, 3]."""
    P0, P1 = V[edges[:, 0]], V[edges[:, 1]]
    return (P0, P1, *(third_vertex(V[faces[adj[:, c].clamp_min(0)]], P0, P1) - P0 for c in range(2)))


def fold_weights(V: torch.Tensor, faces: torch.Tensor, edges: torch.Tensor, adj: torch.Tensor,
                 eye: torch.Tensor | None, direction: torch.Tensor | None,
                 frame: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
    """[E] float: how much each edge counts as a fold of its first two faces adj[:, :2] seen from `eye` (or along
    `direction`). 1 where both faces lie on the same side of the plane through the edge and the viewer (the
    surface folds back there: a silhouette), 0 where they lie on opposite sides. Unlike a comparison of which
    sides the two faces show, this does not depend on their winding, which CAD models do not keep consistent.

    A face within EDGE_ON of that plane is seen edge-on and lies on neither side: the image has a kink there, the
    edge a silhouette for the viewer moved one way and not the other, so it counts 1/2, the mean of the two
    one-sided derivatives (what central differences measure). Two faces both seen edge-on fold (1) where they
    lie on one side of the edge within the plane and are flat (0) where they lie on opposite sides. `frame`:
    edge_frame(V, faces, edges, adj), when known."""
    P0, P1, *r = edge_frame(V, faces, edges, adj) if frame is None else frame
    m = torch.linalg.cross(P1 - P0, (P0 - eye) if eye is not None else direction.expand_as(P0))
    side = [dot(m, r_c) for r_c in r]
    on = [in_plane(s_c, m, r_c) for s_c, r_c in zip(side, r)]
    w = (side[0] * side[1] > 0).to(V.dtype)
    w = torch.where(on[0] ^ on[1], torch.full_like(w, 0.5), w)
    both = (on[0] & on[1]).nonzero()[:, 0]
    if both.numel():  # two faces in the plane: folded onto one side of the edge (1) or flat (0)
        e = normalize(P1[both] - P0[both])
        across = [r_c[both] - dot(r_c[both], e)[:, None] * e for r_c in r]
        w[both] = (dot(across[0], across[1]) > 0).to(V.dtype)
    return w


def view_side(P0: torch.Tensor, P1: torch.Tensor, p: torch.Tensor, eye: torch.Tensor | None,
              direction: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Which side of the plane through the segments P0 P1 [N, 3] and the viewer (`eye`, or along `direction`) the
    points p [N, 3] lie on -> (signed distance times |m| [N], bool [N]: within EDGE_ON of the plane, i.e. the face
    of the segment and p is seen edge-on)."""
    m = torch.linalg.cross(P1 - P0, (P0 - eye) if eye is not None else direction.expand_as(P0))
    r = p - P0
    side = dot(m, r)
    return side, in_plane(side, m, r)


def in_plane(side: torch.Tensor, m: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """bool [N]: side = m . r puts r within EDGE_ON (the sine of the angle) of the plane of normal m."""
    return side * side <= EDGE_ON * EDGE_ON * dot(m, m) * dot(r, r)


def edge_on_faces(tri: torch.Tensor, F: torch.Tensor, P0: torch.Tensor, P1: torch.Tensor, eye: torch.Tensor | None,
                  direction: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Which faces F [N, K] (-1 pads; triangles tri [N, K, 3, 3]) of edges P0 P1 [N, 3] are seen edge-on from
    `eye` [N, 3] (or along `direction`) while the edge's other face is not -> (bool [N, K], and the unit normal
    [N, 3] of the first such face turned away from the other face, 0 where there is none). Rays through such an
    edge lie in that face's plane and graze its far edges; in the one-sided limit where the edge is a contour
    (weight 1/2, `fold_weights`) they pass on the plane's side away from the other face."""
    third = tri.sum(-2) - P0[:, None] - P1[:, None]
    on = torch.stack([view_side(P0, P1, third[:, c], eye, direction)[1] for c in range(F.shape[1])], -1) & (F >= 0)
    swap = [1, 0, *range(2, F.shape[1])]  # the first two faces: each other's other face
    normal = normalize(torch.linalg.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]))
    away = -torch.sign(dot(normal, third[:, swap] - tri[..., 0, :]))
    on &= (away != 0) & ~on[:, swap] & (F[:, swap] >= 0)
    first = on.to(torch.int64).argmax(-1)
    outward = (normal * away[..., None]).gather(1, first[:, None, None].expand(-1, 1, 3))[:, 0]
    return on, outward * on.any(-1, keepdim=True)


def folds(V: torch.Tensor, faces: torch.Tensor, edges: torch.Tensor, adj: torch.Tensor, eye: torch.Tensor | None,
          direction: torch.Tensor | None, frame: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
    """bool [E]: the edge is a fold seen from `eye` (or along `direction`) for the viewer moved at least one way
    (`fold_weights` > 0)."""
    return fold_weights(V, faces, edges, adj, eye, direction, frame) > 0


def third_vertex(tri: torch.Tensor, P0: torch.Tensor, P1: torch.Tensor) -> torch.Tensor:
    """The corner [N, 3] of triangles tri [N, 3, 3] opposite their edge P0 P1 [N, 3]: the corners' sum less the
    edge's end points (split copies of a vertex share its position, so this holds for welded edges too)."""
    return tri.sum(1) - P0 - P1


def candidate_edges(world: World, j: int, b: int, eye=None, direction=None, creases: bool = False):
    """Edges [E', 2] of object j in view b that can bound a discontinuity seen from `eye` (or along
    `direction`): silhouettes (folds) and boundaries, plus creases when asked (flat shading: adjacent face
    normals differ; smooth shading: seams, where split vertices carry different normals or UVs, and the
    terminators, the silhouettes seen from each point or directional light: smooth normals still light the
    faces turned away from the light, which their own mesh shadows, so the radiance jumps across an edge whose
    normals are shared); with their adjacent faces [E', K] (-1: none) and the weight [E'] their boundary term
    carries (1, or 1/2 for a silhouette with a face seen edge-on: `fold_weights`). Edges of more than two faces
    (parts meeting along them) are always kept."""
    ow = world.objects[j]
    mesh = ow.mesh
    edges, adj = mesh.edges()
    with torch.no_grad():
        V = view_vertices(world, j, b).detach()
        f0, f1 = adj[:, 0], adj[:, 1]
        # the folds in the object frame, where the edges' geometry stays put while only the pose changes (kept on
        # the mesh across renders: 48 bytes an edge): the viewer there is R^-1 (eye - t), R^-1 direction (side
        # products keep their signs under any invertible R)
        Vo = ow.vertices.detach()
        key = fingerprint(Vo)
        if getattr(mesh, "_edge_frame", (None,))[0] != key:
            mesh._edge_frame = (key, edge_frame(Vo, ow.faces, edges, adj))
        frame = mesh._edge_frame[1]
        pose = b if ow.R.shape[0] > 1 else 0
        R_inv, t = torch.linalg.inv(ow.R.detach()[pose]), ow.t.detach()[pose]

        def in_object(eye_w, direction_w):
            return (None if eye_w is None else R_inv @ (eye_w - t),
                    None if direction_w is None else R_inv @ direction_w)

        w = torch.where(f1 < 0, torch.ones((), dtype=V.dtype),
                        fold_weights(Vo, ow.faces, edges, adj, *in_object(eye, direction), frame))
        if adj.shape[1] > 2:
            w = torch.where(adj[:, 2] >= 0, torch.ones((), dtype=V.dtype), w)
        keep = w > 0
        if creases and mesh.shading == "flat":
            tri = V[ow.faces]
            n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            nn = normalize(n)
            keep |= dot(nn[f0], nn[f1.clamp_min(0)]) < 1 - 1e-5
        elif creases:
            keep |= mesh.seams()
            for kind, params, _ in world.lights:
                if kind == "point":
                    keep |= folds(Vo, ow.faces, edges, adj, *in_object(params["position"].detach(), None), frame)
                elif kind == "directional":
                    keep |= folds(Vo, ow.faces, edges, adj, *in_object(None, params["direction"].detach()), frame)
    return edges[keep], adj[keep], torch.where(w[keep] > 0, w[keep], torch.ones((), dtype=V.dtype))


def turned_normal(tangent: torch.Tensor) -> torch.Tensor:
    """Unit image-plane normals n [N, 2]: the tangents turned by +90 degrees."""
    t = tangent.detach()
    t = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    return torch.stack([-t[:, 1], t[:, 0]], -1)


def inside_image(world: World, x: torch.Tensor) -> torch.Tensor:
    return (x[:, 0] >= 0) & (x[:, 0] < world.W) & (x[:, 1] >= 0) & (x[:, 1] < world.H) & torch.isfinite(x).all(-1)


@dataclass
class EdgeSamples:
    """Boundary samples of one estimator: views b [N], differentiable image points x [N, 2] (whose value is where
    the sample lands and whose derivative is the curve's velocity relative to the surface the sample weighs, see
    boundary.py), normals n [N, 2] (detached) and the weighted radiance coef [N, 3] (a jump or one side's
    radiance, over the pdf). Their contribution to d(sum_p w_p I_p)/dtheta is sum_k w(x_k) . coef_k
    (n_k . dx_k/dtheta)."""

    b: torch.Tensor
    x: torch.Tensor
    n: torch.Tensor
    coef: torch.Tensor

    def pixels(self, world: World) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat pixel index (over all views) of each sample, and the mask of samples inside the image."""
        xd = self.x.detach()
        inside = inside_image(world, xd)
        px = xd.floor().long()
        px[:, 0] = px[:, 0].clamp(0, world.W - 1)
        px[:, 1] = px[:, 1].clamp(0, world.H - 1)
        return (self.b * world.H + px[:, 1]) * world.W + px[:, 0], inside

    def normal_motion(self) -> torch.Tensor:
        """n . x(theta) [N]: its derivative is the normal velocity of the curve at each sample."""
        return (self.n * self.x).sum(-1)


def clip_near_and_image(world: World, b: int, X0: torch.Tensor, X1: torch.Tensor):
    """Clip 3D segments to z > near in camera space, project, clip to the image rectangle.
    -> (kept mask [E], 3D params beta [E', 2], image params alpha [E', 2], image length [E'])."""
    bv = torch.full((X0.shape[0],), b, dtype=torch.int64)
    _, z0 = project(world, bv, X0)
    _, z1 = project(world, bv, X1)
    near = 1e-3 * world.extent
    keep = (z0 > near) | (z1 > near)
    dz = torch.where((z1 - z0).abs() < 1e-30, torch.full_like(z0, 1e-30), z1 - z0)
    bc = ((near - z0) / dz).clamp(0, 1)
    beta0 = torch.where(z0 > near, torch.zeros_like(z0), bc)
    beta1 = torch.where(z1 > near, torch.ones_like(z0), bc)
    A = X0 + beta0[:, None] * (X1 - X0)
    B = X0 + beta1[:, None] * (X1 - X0)
    pA, _ = project(world, bv, A)
    pB, _ = project(world, bv, B)
    d = pB - pA
    # Liang-Barsky against [0, W] x [0, H]
    lo = torch.zeros_like(z0)
    hi = torch.ones_like(z0)
    for p, q in ((-d[:, 0], pA[:, 0]), (d[:, 0], world.W - pA[:, 0]), (-d[:, 1], pA[:, 1]),
                 (d[:, 1], world.H - pA[:, 1])):
        par = p.abs() < 1e-12
        r = q / torch.where(par, torch.ones_like(p), p)
        keep &= ~(par & (q < 0))
        lo = torch.where(~par & (p < 0), torch.maximum(lo, r), lo)
        hi = torch.where(~par & (p > 0), torch.minimum(hi, r), hi)
    length = (hi - lo).clamp_min(0) * d.norm(dim=-1)
    keep &= length > 0
    return keep, torch.stack([beta0, beta1], -1)[keep], torch.stack([lo, hi], -1)[keep], length[keep]


def spread_over_segments(world: World, job, b: int, M: int, groups: list[tuple[torch.Tensor, torch.Tensor]],
                         seed: int, offset: int) -> Iterator[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor,
                                                                   torch.Tensor]]:
    """Stratified arc-length points (stratified_pick) over the 3D segments of several groups, (P0, P1) [E_k, 3]
    each, in view b: M of them, and by default (job.boundary_samples None) at least EDGE_DENSITY per pixel of the
    segments' length in the image. Yields, for each group k that receives points, (k, their segments e, positions
    u [n] in [0, 1] along them, 1 / pdf = total length / (length_e M_b), counters [n] = offset + point index)."""
    if not groups:
        return
    lengths = torch.cat([(P1 - P0).detach().norm(dim=-1) for P0, P1 in groups])
    total_len = lengths.sum()
    if float(total_len) <= 0:
        return
    M_b = M
    if job.boundary_samples is None:
        with torch.no_grad():
            dtype = world.fx.dtype
            seen = sum(float(clip_near_and_image(world, b, P0.detach().to(dtype), P1.detach().to(dtype))[3].sum())
                       for P0, P1 in groups)
        M_b = max(M, math.ceil(EDGE_DENSITY * seen))
    if M_b == 0:
        return
    counter = torch.arange(M_b, dtype=torch.int64) + offset
    pick, u = stratified_pick(lengths, M_b, seed, counter)
    starts = torch.cumsum(torch.tensor([0] + [P0.shape[0] for P0, _ in groups]), 0)
    for k in range(len(groups)):
        sel = (pick >= starts[k]) & (pick < starts[k + 1])
        if bool(sel.any()):
            e = pick[sel] - starts[k]
            yield k, e, u[sel], total_len / (lengths[starts[k] + e] * M_b), counter[sel]
