"""Boundary terms of dR/dtheta by edge sampling (Li, Aittala, Durand, Lehtinen 2018).

The image integral I_p = int_pixel L(x) dx has discontinuities along curves in the image plane; moving with
the parameters they contribute  int_curves w(x) (L- - L+) v_n dl  to d(sum_p w_p I_p)/dtheta, where w = dLoss/dI,
v_n the normal velocity of the curve and L-/L+ the radiance on either side (+ along the curve normal n).

Two families of curves are sampled, each by a Monte Carlo estimator over points of the curve:
- primary: projected mesh edges: silhouettes, open-mesh boundaries, and creases of flat-shaded faces. The curve
  point is x = P0 + a (P1 - P0) with P0, P1 the projected (near-clipped) end points; edges are picked with
  probability proportional to their projected length, a uniformly;
- shadow: shadows cast by the silhouette edges of every point / directional light: a point q on such an edge
  casts the ray light -> q onto a receiver y, seen at x = pi(y); picked proportionally to 3D edge length, with
  the Jacobian |dx/da| converting to image-plane length.
Both are returned as a scalar whose gradient is the boundary term: sum stopgrad(w dL / pdf) (n . x(theta)).
L-/L+ come from camera rays through x -/+ eps n, so occluded or inactive edges give dL = 0 by themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .direct import shade
from .interaction import ray_triangle
from .intersections import self_intersections
from .sampling import uniform
from .world import World, camera_rays, occluded, project, trace

STREAM_PRIMARY, STREAM_SHADOW = 0x5EED0001, 0x5EED0002


def boundary_loss(world: World, job, grad_img: torch.Tensor) -> torch.Tensor:
    """Scalar whose gradient w.r.t. the world's parameters is the boundary term of sum(grad_img * image)."""
    g = grad_img.reshape(-1, 3)
    total = torch.zeros(())
    for S in all_samples(world, job):
        pix, inside = S.pixels(world)
        w = (g[pix] * S.coef).sum(-1) * inside
        total = total + (w.detach() * S.normal_motion()).sum()
    return total


def _stratified_pick(lengths: torch.Tensor, M: int, seed: int, counter: torch.Tensor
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


# ---- candidate edges -----------------------------------------------------------------------------------------
def _world_vertices(world: World, j: int, b: int) -> torch.Tensor:
    ow = world.objects[j]
    return ow.world_vertices[b if ow.R.shape[0] > 1 else 0]


def _facing(V: torch.Tensor, faces: torch.Tensor, eye: torch.Tensor | None, direction: torch.Tensor | None):
    """Face normals [F, 3] and the sign of n . (c - eye) (or n . direction): which side the viewer sees."""
    tri = V[faces]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    view = (tri.mean(1) - eye) if eye is not None else direction.expand_as(n)
    return n, (n * view).sum(-1) > 0


def _candidates(world: World, j: int, b: int, eye=None, direction=None, creases: bool = False):
    """Edges [E', 2] of object j in view b that can bound a discontinuity seen from `eye` (or along
    `direction`): silhouettes and boundaries, plus creases (adjacent face normals differ) when asked;
    with their adjacent faces [E', 2] (-1: none)."""
    ow = world.objects[j]
    edges, adj = ow.source.mesh.edges()
    with torch.no_grad():
        V = _world_vertices(world, j, b).detach()
        n, front = _facing(V, ow.faces, eye, direction)
        f0, f1 = adj[:, 0], adj[:, 1]
        open_edge = f1 < 0
        f1c = f1.clamp_min(0)
        keep = open_edge | (front[f0] != front[f1c])
        if creases:
            nn = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)
            keep |= (nn[f0] * nn[f1c]).sum(-1) < 1 - 1e-5
    return edges[keep], adj[keep]


# ---- primary visibility ------------------------------------------------------------------------------------------
def _primary_candidates(world: World, j: int, b: int, eye: torch.Tensor):
    """Segments of object j in view b that can bound a discontinuity in the image: mesh edges (silhouettes,
    boundaries, creases of flat shading) and the object's self-intersection curves. -> end points P0, P1
    [E, 3] (world, differentiable), the two faces [E, 2], and whether each is an intersection curve [E]."""
    ow = world.objects[j]
    E, F = _candidates(world, j, b, eye=eye, creases=ow.source.mesh.shading == "flat")
    V = _world_vertices(world, j, b)
    cuts = self_intersections(ow.source.mesh, ow.vertices, ow.accel)
    Q0, Q1 = cuts.endpoints(V, ow.faces)
    P0, P1 = torch.cat([V[E[:, 0]], Q0]), torch.cat([V[E[:, 1]], Q1])
    implicit = torch.cat([torch.zeros(E.shape[0], dtype=torch.bool), torch.ones(Q0.shape[0], dtype=torch.bool)])
    return P0, P1, torch.cat([F, cuts.faces]), implicit


def primary_boundary(world: World, job, M: int) -> list[EdgeSamples]:
    """Edge samples of the projected silhouettes, boundaries, creases and intersection curves in every view."""
    out = []
    for b in range(world.B):
        eye = world.centers[b].detach()
        segs = []  # (object j, end points, faces, implicit, clipped 3D params, image params, image length)
        for j in range(len(world.objects)):
            P0, P1, F, implicit = _primary_candidates(world, j, b, eye)
            if P0.shape[0] == 0:
                continue
            with torch.no_grad():
                keep, beta, alpha, length = _clip_near_and_image(world, b, P0.detach(), P1.detach())
            segs.append((j, P0[keep], P1[keep], F[keep], implicit[keep], beta, alpha, length))
        if not segs:
            continue
        lengths = torch.cat([s[-1] for s in segs])
        if float(lengths.sum()) <= 0:
            continue
        total_len = lengths.sum()
        counter = torch.arange(M, dtype=torch.int64)
        seed = job.seed ^ STREAM_PRIMARY
        pick, u = _stratified_pick(lengths, M, seed, counter)
        starts = torch.cumsum(torch.tensor([0] + [s[1].shape[0] for s in segs]), 0)
        for k, (j, P0, P1, F, implicit, beta, alpha, _) in enumerate(segs):
            sel = (pick >= starts[k]) & (pick < starts[k + 1])
            if not bool(sel.any()):
                continue
            e = pick[sel] - starts[k]
            A = P0[e] + beta[e, :1] * (P1[e] - P0[e])  # near-clipped 3D end points
            Bq = P0[e] + beta[e, 1:] * (P1[e] - P0[e])
            bv = torch.full((e.shape[0],), b, dtype=torch.int64)
            pA, _ = project(world, bv, A)
            pB, _ = project(world, bv, Bq)
            a = alpha[e, :1] + u[sel][:, None] * (alpha[e, 1:] - alpha[e, :1])
            x = pA + a * (pB - pA)  # differentiable image-plane point of the moving edge
            n = _normal(pB - pA)
            dL = _primary_jump(world, job, bv, j, P0[e].detach(), P1[e].detach(), F[e], implicit[e], x.detach(), n,
                               counter[sel], seed)
            out.append(EdgeSamples(bv, x, n, dL * (total_len / M)))
    return out


def _clip_near_and_image(world: World, b: int, X0: torch.Tensor, X1: torch.Tensor):
    """Clip 3D segments to z > near in camera space, project, clip to the image rectangle.
    -> (kept mask [E], 3D params beta [E', 2], image params alpha [E', 2], image length [E'])."""
    bv = torch.full((X0.shape[0],), b, dtype=torch.int64)
    z0 = ((world.R_c[b] @ X0.T).T + world.t_c[b])[:, 2]
    z1 = ((world.R_c[b] @ X1.T).T + world.t_c[b])[:, 2]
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


# ---- shadows -----------------------------------------------------------------------------------------------------
def shadow_boundary(world: World, job, M: int, l_idx: int) -> list[EdgeSamples]:
    """Edge samples of the shadows cast by light l_idx's silhouette edges, in every view."""
    kind, params, _ = world.lights[l_idx]
    out = []
    for b in range(world.B):
        if kind == "point":
            eye, direction = params["position"].detach(), None
        else:
            eye, direction = None, params["direction"].detach()
        segs = []
        for j in range(len(world.objects)):
            E, F = _candidates(world, j, b, eye=eye, direction=direction)
            if E.shape[0]:
                with torch.no_grad():
                    V = _world_vertices(world, j, b).detach()
                    segs.append((j, E, F, (V[E[:, 1]] - V[E[:, 0]]).norm(dim=-1)))
        if not segs:
            continue
        lengths = torch.cat([s[3] for s in segs])
        total_len = lengths.sum()
        if float(total_len) <= 0:
            continue
        counter = torch.arange(M, dtype=torch.int64) + l_idx * M
        seed = job.seed ^ STREAM_SHADOW
        pick, u = _stratified_pick(lengths, M, seed, counter)
        u = u[:, None]
        starts = torch.cumsum(torch.tensor([0] + [s[1].shape[0] for s in segs]), 0)
        for k, (j, E, F, lens) in enumerate(segs):
            sel = (pick >= starts[k]) & (pick < starts[k + 1])
            if not bool(sel.any()):
                continue
            e = pick[sel] - starts[k]
            a = u[sel]
            out += _shadow_samples(world, job, b, l_idx, j, E[e], F[e], a, total_len / (lens[e] * M), counter[sel],
                                   seed)
    return out


def _shadow_samples(world, job, b, l_idx, j, E, F, a, inv_pdf, counter, seed) -> list[EdgeSamples]:
    kind, params, _ = world.lights[l_idx]
    n = E.shape[0]
    bv = torch.full((n,), b, dtype=torch.int64)
    V = _world_vertices(world, j, b)
    q = V[E[:, 0]] + a * (V[E[:, 1]] - V[E[:, 0]])  # differentiable point on the occluder's edge
    with torch.no_grad():
        qd = q.detach()
        if kind == "point":
            w = qd - params["position"].detach()
            w = w / w.norm(dim=-1, keepdim=True)
        else:
            w = (params["direction"] / params["direction"].norm()).detach().expand_as(qd)
        eps = world.ray_eps
        s, obj, prim = trace(world, bv, qd + w * eps, w)
        # a ray that grazes into one of the edge's own faces (a concave edge) casts no shadow edge
        hit = (obj >= 0) & ~((obj == j) & ((prim == F[:, 0]) | (prim == F[:, 1])))
    if not bool(hit.any()):
        return []
    idx = hit.nonzero()[:, 0]
    out = []
    for r in range(len(world.objects)):
        ridx = idx[obj[idx] == r]
        if ridx.numel() == 0:
            continue
        tri = world.objects[r].triangles(bv[ridx], prim[ridx])  # receiver triangles, differentiable
        if kind == "point":
            p = params["position"].expand(ridx.shape[0], 3)
            dirn = q[ridx] - p
            origin = p
        else:
            dirn = (params["direction"] / params["direction"].norm()).expand(ridx.shape[0], 3)
            origin = q[ridx]
        sr, _, _ = ray_triangle(origin, dirn, tri)
        y = origin + sr[:, None] * dirn  # receiver point, differentiable in light, occluder and receiver
        x, z = project(world, bv[ridx], y)
        with torch.no_grad():
            nr = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).detach()
            e3 = (V[E[ridx, 1]] - V[E[ridx, 0]]).detach()
            dd = dirn.detach()
            denom = (nr * dd).sum(-1, keepdim=True)
            denom = torch.where(denom.abs() < 1e-30, torch.full_like(denom, 1e-30), denom)
            if kind == "point":
                sig = sr.detach()[:, None]
                dy = sig * e3 - sig * (nr * e3).sum(-1, keepdim=True) / denom * dd
            else:
                dy = e3 - (nr * e3).sum(-1, keepdim=True) / denom * dd
            dx = _project_jacobian(world, bv[ridx], y.detach(), dy)
            ok = (z.detach() > 0) & torch.isfinite(dx).all(-1) & _seen_by_camera(world, bv[ridx], y.detach(),
                                                                                  qd[ridx])
        if not bool(ok.any()):
            continue
        sub = ok.nonzero()[:, 0]
        weight = inv_pdf[ridx][sub] * dx[sub].norm(dim=-1)
        n = _normal(dx[sub])
        bs = bv[ridx][sub]
        k = ridx[sub]
        faces = world.objects[j].faces
        thirds = [(V[faces[F[k, c].clamp_min(0)]].sum(1) - V[E[k, 0]] - V[E[k, 1]]).detach() for c in range(2)]
        dL = _shadow_jump(world, bs, l_idx, r, prim[k], qd[k], (V[E[k, 1]] - V[E[k, 0]]).detach(), thirds,
                          F[k, 1] >= 0, tri[sub].detach(), x[sub].detach(), n, counter[k], seed)
        out.append(EdgeSamples(bs, x[sub], n, dL * weight[:, None]))
    return out


@torch.no_grad()
def _shadow_jump(world: World, b, l_idx, r, prim_r, q, edge, thirds, two_faces, tri_r, x, n, counter, seed
                 ) -> torch.Tensor:
    """L- - L+ [N, 3] across the shadow that the point q [N, 3] of an edge (direction edge [N, 3]) casts on receiver
    triangles tri_r (object r),
    seen at image points x with normals n: +-(light l_idx's contribution at the receiver), lit on the side
    away from the occluder: the third vertices of the edge's faces, cast from the light onto the receiver
    plane, land on the shadowed side (the one cast farther from the edge decides: a face seen edge-on from the
    light casts onto the edge itself). 0 where something else shadows the lit side too."""
    kind, params, _ = world.lights[l_idx]
    eps = world.ray_eps
    nr = torch.linalg.cross(tri_r[:, 1] - tri_r[:, 0], tri_r[:, 2] - tri_r[:, 0])
    offsets = []
    for third in thirds:
        if kind == "point":  # the ray light -> third vertex, met with the receiver plane
            origin = params["position"].detach().expand_as(third)
            ray = third - origin
        else:
            origin, ray = third, (params["direction"] / params["direction"].norm()).detach().expand_as(third)
        den = (nr * ray).sum(-1)
        den = torch.where(den.abs() < 1e-30, torch.full_like(den, 1e-30), den)
        x3, _ = project(world, b, origin + ((nr * (tri_r[:, 0] - origin)).sum(-1) / den)[:, None] * ray)
        offsets.append(((x3 - x) * n).sum(-1))
    second = two_faces & (offsets[1].abs() > offsets[0].abs())
    shadow_side = torch.sign(torch.where(second, offsets[1], offsets[0]))  # +1: the shadow lies along +n
    o, d = camera_rays(world, b, x)
    bits = torch.zeros(x.shape[0], len(world.lights), dtype=torch.bool)
    bits[:, l_idx] = True
    L_l, _, S = shade(world, r, b, o, d, prim_r, counter, seed, vis=bits)
    # the lit side really is lit: the light path that passes just outside the edge (q_out, moved off q across
    # the plane of the edge and the light ray, away from the occluder's faces) is free all the way from the
    # light to the receiver. Moving across that plane, not within a face, keeps the path off faces seen edge-on.
    third = torch.where(second[:, None], thirds[1], thirds[0])
    if kind == "point":
        w = q - params["position"].detach()
        dist_l = w.norm(dim=-1)
        w = w / dist_l[:, None]
    else:
        w = (params["direction"] / params["direction"].norm()).detach().expand_as(q)
        dist_l = None
    across = torch.linalg.cross(edge, w)
    across = across / across.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    away = -torch.sign(((third - q) * across).sum(-1, keepdim=True))
    q_out = q + away * across * (4 * eps)
    free = ~occluded(world, b, q_out, -w, None if dist_l is None else dist_l - 2 * eps)
    dist_r = (S.x - q).norm(dim=-1)
    s_r, _, _ = trace(world, b, q_out, w)
    free &= s_r >= dist_r * (1 - 1e-3) - 4 * eps
    return L_l * (free * shadow_side)[:, None]


def _seen_by_camera(world: World, b: torch.Tensor, y: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """bool [N]: the camera's first hit along its ray towards y [N, 3] is y itself (the shadow edge on the
    receiver is what the image shows there, not something in front of it), and that ray does not graze the
    occluding edge point q (within a quarter pixel): there the shadow edge hides behind the occluder's own
    silhouette (a light next to the camera), whose jump the primary estimator already counts."""
    C = world.centers[b].detach()
    d = y - C
    dist = d.norm(dim=-1)
    u = d / dist[:, None]
    s, _, _ = trace(world, b, C, u)
    seen = (s - dist).abs() <= 1e-3 * dist + 4 * world.ray_eps
    along = ((q - C) * u).sum(-1)
    miss = (q - C - along[:, None] * u).norm(dim=-1)  # distance of q from the camera ray
    return seen & ~((along > 0) & (along < dist) & (miss < 0.25 / world.fx[b] * along))


def _project_jacobian(world: World, b: torch.Tensor, y: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """d pi(y) = J_pi(y) dy for world points y [N, 3] and displacements dy [N, 3] -> [N, 2] pixels."""
    Yc = (world.R_c[b] @ y[..., None])[..., 0] + world.t_c[b]
    dYc = (world.R_c[b] @ dy[..., None])[..., 0]
    Z = Yc[:, 2]
    du = world.fx[b] * (dYc[:, 0] / Z - Yc[:, 0] * dYc[:, 2] / Z**2)
    dv = world.fy[b] * (dYc[:, 1] / Z - Yc[:, 1] * dYc[:, 2] / Z**2)
    return torch.stack([du, dv], -1).detach()


# ---- the jumps L- - L+ ---------------------------------------------------------------------------------------------
def _normal(tangent: torch.Tensor) -> torch.Tensor:
    """Unit image-plane normals n [N, 2]: the tangents turned by +90 degrees."""
    t = tangent.detach()
    t = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    return torch.stack([-t[:, 1], t[:, 0]], -1)


def _inside(world: World, x: torch.Tensor) -> torch.Tensor:
    return (x[:, 0] >= 0) & (x[:, 0] < world.W) & (x[:, 1] >= 0) & (x[:, 1] < world.H) & torch.isfinite(x).all(-1)


@torch.no_grad()
def _primary_jump(world: World, job, b, j, P0, P1, F, implicit, x, n, counter, seed) -> torch.Tensor:
    """L- - L+ [N, 3] across segments P0 P1 [N, 3] of object j (faces F [N, 2]) at image points x [N, 2],
    evaluated exactly on the segment: each side shows the nearest of the faces that lie there (a mesh edge's
    faces lie on the side of their third vertex, the two faces of an intersection curve on both sides), or,
    where none lies, whatever the camera sees behind the edge. Segments hidden behind other surfaces give 0.
    (Offsetting two rays by a small eps instead double counts slivers thinner than eps near silhouettes.)"""
    N = x.shape[0]
    dL = torch.zeros(N, 3)
    if N == 0:
        return dL
    ok = _inside(world, x)
    o, d = camera_rays(world, b, x)
    V = _world_vertices(world, j, int(b[0])).detach()
    # the point of the edge line closest to the ray: X_e = o + s_e d
    u = P1 - P0
    w0 = o - P0
    a_, b_, c_ = (d * d).sum(-1), (d * u).sum(-1), (u * u).sum(-1)
    d_, e_ = (d * w0).sum(-1), (u * w0).sum(-1)
    den = (a_ * c_ - b_ * b_).clamp_min(1e-30)
    s_e = (b_ * e_ - c_ * d_) / den
    s_hit, obj_hit, prim_hit = trace(world, b, o, d)
    adjacent = (obj_hit == j) & ((prim_hit == F[:, 0]) | (prim_hit == F[:, 1]))
    # visible: the ray through x first meets one of the edge's own faces, or nothing before the edge (a sliver of
    # another face a hair in front still hides it, so the depth tolerance is tight)
    ok &= (s_e > 0) & (adjacent | (s_hit >= s_e * (1 - 1e-5)))
    faces = world.objects[j].faces
    # which side of the edge each adjacent face lies on, and its depth along a probe ray on that side
    sides, depth = [], []
    for c in range(2):
        f = F[:, c].clamp_min(0)
        tri = V[faces[f]]
        third = (tri.sum(1) - P0 - P1)
        p3, _ = project(world, b, third)
        side = torch.sign(((p3 - x) * n).sum(-1))
        side = torch.where(F[:, c] >= 0, side, torch.zeros_like(side))
        sides.append(side)
        ng = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        depth_c = {}
        for sigma in (-1.0, 1.0):  # depth of the face's plane along a probe ray just off the edge on each side
            _, dp = camera_rays(world, b, x + 1e-2 * sigma * n)
            den = (dp * ng).sum(-1)
            s_f = ((tri[:, 0] - o) * ng).sum(-1) / torch.where(den.abs() < 1e-30, torch.full_like(den, 1e-30), den)
            depth_c[sigma] = torch.where(s_f > 0, s_f, torch.full_like(s_f, float("inf")))  # met behind: not seen
        depth.append(depth_c)
    L_side = []
    for sigma in (-1.0, 1.0):
        L = torch.zeros(N, 3)
        on = [((sides[c] == sigma) | implicit) & ok for c in range(2)]
        use1 = on[1] & (~on[0] | (depth[1][sigma] < depth[0][sigma]))
        use0 = on[0] & ~use1
        for c, use in ((0, use0), (1, use1)):
            k = use.nonzero()[:, 0]
            if k.numel():
                Lk, _, _ = shade(world, j, b[k], o[k], d[k], F[k, c], counter[k] * 3 + c, seed)
                L[k] = Lk
        # no adjacent face on this side: what lies behind the edge
        k = (ok & ~on[0] & ~on[1]).nonzero()[:, 0]
        if k.numel():
            ob, db = camera_rays(world, b[k], x[k] + 1e-3 * sigma * n[k])
            start = ob + (s_e[k] + 4 * world.ray_eps)[:, None] * db
            Lb, _, _, _ = job.radiance_from(world, counter[k] * 3 + 2, b[k], start, db, seed)
            L[k] = Lb
        L_side.append(L)
    return L_side[0] - L_side[1]


# ---- the estimator ------------------------------------------------------------------------------------------------
@dataclass
class EdgeSamples:
    """Boundary samples of one estimator: views b [N], differentiable image points x [N, 2], normals n [N, 2]
    (detached) and the weighted jumps coef [N, 3] = (L- - L+) / pdf. Their contribution to
    d(sum_p w_p I_p)/dtheta is sum_k w(x_k) . coef_k (n_k . dx_k/dtheta)."""

    b: torch.Tensor
    x: torch.Tensor
    n: torch.Tensor
    coef: torch.Tensor

    def pixels(self, world: World) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat pixel index (over all views) of each sample, and the mask of samples inside the image."""
        xd = self.x.detach()
        inside = _inside(world, xd)
        px = xd.floor().long()
        px[:, 0] = px[:, 0].clamp(0, world.W - 1)
        px[:, 1] = px[:, 1].clamp(0, world.H - 1)
        return (self.b * world.H + px[:, 1]) * world.W + px[:, 0], inside

    def normal_motion(self) -> torch.Tensor:
        """n . x(theta) [N]: its derivative is the normal velocity of the curve at each sample."""
        return (self.n * self.x).sum(-1)


def all_samples(world: World, job) -> list[EdgeSamples]:
    """Every boundary estimator's samples: primary edges, then the shadow edges of each point/directional light."""
    M = job.boundary_samples if job.boundary_samples is not None else 4 * job.spp * (world.H + world.W)
    if M == 0:
        return []
    out = primary_boundary(world, job, M)
    for l_idx, (kind, _, _) in enumerate(world.lights):
        if kind in ("point", "directional"):
            out += shadow_boundary(world, job, M, l_idx)
    return out
