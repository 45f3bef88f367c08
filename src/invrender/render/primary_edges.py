"""Primary boundary term: projected silhouettes, open boundaries, creases of flat shading, seams of smooth shading and
self-intersection curves, with the jump L- - L+ evaluated exactly on the edge (see boundary.py for the estimator)."""

from __future__ import annotations

import math

import torch

from ..vecmath import dot, normalize, ray_plane, triangle_normal
from .edges import (
    DEPTH_TOL,
    EDGE_DENSITY,
    EdgeSamples,
    candidate_edges,
    clip_near_and_image,
    inside_image,
    own_face,
    stratified_pick,
    third_vertex,
    trace_past,
    turned_normal,
    view_vertices,
)
from .fused import shade_crossings
from .intersections import self_intersections
from .world import World, camera_rays, project, trace

STREAM_PRIMARY = 0x5EED0001


def _primary_candidates(world: World, j: int, b: int, eye: torch.Tensor):
    """Segments of object j in view b that can bound a discontinuity in the image: mesh edges (silhouettes,
    boundaries, creases of flat shading) and the object's self-intersection curves. -> end points P0, P1
    [E, 3] (world, differentiable), the adjacent faces [E, K] (-1 pads), and whether each is an intersection
    curve [E] (whose two faces lie on both sides)."""
    ow = world.objects[j]
    E, F = candidate_edges(world, j, b, eye=eye, creases=True)
    V = view_vertices(world, j, b)
    cuts = self_intersections(ow.mesh, ow.vertices, ow.accel)
    Q0, Q1 = cuts.endpoints(V, ow.faces)
    P0, P1 = torch.cat([V[E[:, 0]], Q0]), torch.cat([V[E[:, 1]], Q1])
    implicit = torch.cat([torch.zeros(E.shape[0], dtype=torch.bool), torch.ones(Q0.shape[0], dtype=torch.bool)])
    pad = torch.full((cuts.faces.shape[0], F.shape[1] - 2), -1, dtype=torch.int64)
    return P0, P1, torch.cat([F, torch.cat([cuts.faces, pad], 1)]), implicit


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
                keep, beta, alpha, length = clip_near_and_image(world, b, P0.detach(), P1.detach())
            segs.append((j, P0[keep], P1[keep], F[keep], implicit[keep], beta, alpha, length))
        if not segs:
            continue
        lengths = torch.cat([s[-1] for s in segs])
        total_len = lengths.sum()
        if float(total_len) <= 0:
            continue
        M_b = M  # this view's samples: at least EDGE_DENSITY per pixel of candidate curve by default
        if job.boundary_samples is None:
            M_b = max(M, math.ceil(EDGE_DENSITY * float(total_len)))
        counter = torch.arange(M_b, dtype=torch.int64)
        seed = job.seed ^ STREAM_PRIMARY
        pick, u = stratified_pick(lengths, M_b, seed, counter)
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
            n = turned_normal(pB - pA)
            dL = _primary_jump(world, job, bv, j, P0[e].detach(), P1[e].detach(), F[e], implicit[e], x.detach(), n,
                               counter[sel], seed)
            out.append(EdgeSamples(bv, x, n, dL * (total_len / M_b)))
    return out


@torch.no_grad()
def _primary_jump(world: World, job, b, j, P0, P1, F, implicit, x, n, counter, seed) -> torch.Tensor:
    """L- - L+ [N, 3] across segments P0 P1 [N, 3] of object j (faces F [N, K]) at image points x [N, 2],
    evaluated exactly on the segment: each side shows the nearest of the faces that lie there (a mesh edge's
    faces lie on the side of their third vertex, the two faces of an intersection curve on both sides), or,
    where none lies, what the camera sees beside the edge (`_beside`). Segments hidden behind other surfaces give 0.
    (Offsetting two rays by a small eps instead double counts slivers thinner than eps near silhouettes.)"""
    N = x.shape[0]
    if N == 0:
        return torch.zeros(0, 3)
    ok = inside_image(world, x)
    o, d = camera_rays(world, b, x)
    V = view_vertices(world, j, int(b[0])).detach()
    # the point of the edge line closest to the ray: X_e = o + s_e d
    u = P1 - P0
    w0 = o - P0
    a_, b_, c_ = dot(d, d), dot(d, u), dot(u, u)
    d_, e_ = dot(d, w0), dot(u, w0)
    den = (a_ * c_ - b_ * b_).clamp_min(1e-30)
    s_e = (b_ * e_ - c_ * d_) / den
    s_hit, obj_hit, prim_hit = trace(world, b, o, d)
    adjacent = own_face(world, j, obj_hit, prim_hit, F)
    # visible: the ray through x first meets one of the edge's own faces, or nothing before the edge (a sliver of
    # another face a hair in front still hides it, so the depth tolerance is tight)
    ok &= (s_e > 0) & (adjacent | (s_hit >= s_e * (1 - DEPTH_TOL)))
    faces = world.objects[j].faces
    # probe rays a hundredth of a pixel off the edge on either side decide which face each side shows
    probe = {sigma: camera_rays(world, b, x + 1e-2 * sigma * n)[1] for sigma in (-1.0, 1.0)}
    X_e = o + s_e[:, None] * d
    # which side of the edge each adjacent face lies on, and its depth along a probe ray on that side
    sides, depth, along = [], [], {}
    K = F.shape[1]
    for c in range(K):
        f = F[:, c].clamp_min(0)
        tri = V[faces[f]]
        third = third_vertex(tri, P0, P1)
        p3, _ = project(world, b, third)
        side = torch.sign(((p3 - x) * n).sum(-1))
        side = torch.where(F[:, c] >= 0, side, torch.zeros_like(side))
        sides.append(side)
        ng = triangle_normal(tri)
        depth_c = {}
        for sigma in (-1.0, 1.0):  # depth of the face's plane along a probe ray just off the edge on each side
            dp = probe[sigma]
            s_f = ray_plane(o, dp, tri[:, 0], ng)
            depth_c[sigma] = torch.where(s_f > 0, s_f, torch.full_like(s_f, float("inf")))  # met behind: not seen
            # the face is shaded off the edge point in 3D, along the face (an image-plane offset would slide
            # far along a face seen edge-on): the direction from the edge point to the probe's point on it
            along[(c, sigma)] = normalize(o + torch.where(torch.isfinite(s_f), s_f, torch.zeros_like(s_f))[:, None]
                                          * dp - X_e)
        depth.append(depth_c)
    # each side shows the nearest of the faces that lie on it
    on, nearest = {}, {}
    for sigma in (-1.0, 1.0):
        on[sigma] = torch.stack([((sides[c] == sigma) | implicit) & ok & (F[:, c] >= 0) for c in range(K)], -1)
        d_on = torch.where(on[sigma], torch.stack([depth[c][sigma] for c in range(K)], -1), float("inf"))
        nearest[sigma] = d_on.argmin(-1)
    rows = torch.arange(N)
    seen = {sigma: torch.stack([along[(c, sigma)] for c in range(K)], 1)[rows, nearest[sigma]] for sigma in (-1.0, 1.0)}
    # (crossing curves are shaded just past themselves whatever their groove: with the groove rule on them the
    # ISS pose x gradient goes from +71 to -54 against FD +39 (2026-12-19, 8 seeds), while an open tube through a
    # plate and the CubeSat's pose view need it; see the strict xfail test_open_tube_through_an_open_plate)
    offset = _shading_offset(world, P1 - P0, seen[-1.0], seen[1.0], o - X_e,
                             on[-1.0].any(-1) & on[1.0].any(-1) & ~implicit, s_e)[:, None]
    L_side = []
    for sigma in (-1.0, 1.0):
        L = torch.zeros(N, 3)
        for c in range(K):
            k = (on[sigma].any(-1) & (nearest[sigma] == c)).nonzero()[:, 0]
            if k.numel():
                shade_dir = normalize(X_e[k] + along[(c, sigma)][k] * offset[k] - o[k])
                L[k] = shade_crossings(world, j, b[k], o[k], shade_dir, F[k, c], counter[k] * (K + 1) + c, seed)
        # no adjacent face on this side: what the camera sees there past the edge's own faces
        k = (ok & ~on[sigma].any(-1)).nonzero()[:, 0]
        if k.numel():
            dirs, hits = _beside(world, b[k], o[k], d[k], probe[sigma][k], probe[-sigma][k], X_e[k], s_e[k], j,
                                 F[k])
            Lb, _, _ = job.radiance_from(world, counter[k] * (K + 1) + K, b[k], o[k], dirs, seed, hits=hits)
            L[k] = Lb
        L_side.append(L)
    return L_side[0] - L_side[1]


def _beside(world: World, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, d_side: torch.Tensor,
            d_across: torch.Tensor, X_e: torch.Tensor, s_e: torch.Tensor, j: int, F: torch.Tensor
            ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """What the camera sees beside an edge point X_e [N, 3] (depth s_e [N] along the ray (o, d) [N, 3] through it)
    on the side where none of the edge's faces F [N, K] of object j lie.

    Where a surface passes through the edge point and goes on across the edge (a part standing on a plate: the
    plate, hidden behind the part on the other side), that surface, seen along the probe d_side [N, 3] just off
    the edge: the probes on both sides (d_side, d_across), past the edge's own faces, meet surfaces through the
    edge point. Anywhere else, the nearest hit along the ray through the edge point from just past it, the edge's
    faces stepped over: a sliver of another sheet poking out by less than the probe's offset counts, and a
    surface that ends at the edge (two parts side by side, their boundary edges on one line) does not, so that
    each edge's jump is its own part against what lies past both and the two add up to the image's one jump.
    -> (ray directions [N, 3] from o, their nearest hits (s, obj, prim, b12), s along them from o)."""
    step = DEPTH_TOL * s_e
    start = o + (s_e * (1 + DEPTH_TOL))[:, None] * d  # from just past the surfaces counted as at the edge
    hits = trace_past(world, b, start, d, j, F, step)
    hits = (hits[0] + s_e * (1 + DEPTH_TOL), *hits[1:])
    dirs = d.clone()
    side = trace_past(world, b, o, d_side, j, F, step)
    k = _through(world, b, side, X_e, s_e).nonzero()[:, 0]
    on = _through(world, b[k], trace_past(world, b[k], o[k], d_across[k], j, F[k], step[k]), X_e[k], s_e[k])
    goes_on = k[on]
    hits = tuple(h.index_copy(0, goes_on, hs[goes_on]) for h, hs in zip(hits, side))
    dirs[goes_on] = d_side[goes_on]
    return dirs, hits


def _through(world: World, b: torch.Tensor, hits: tuple[torch.Tensor, ...], X: torch.Tensor, s: torch.Tensor
             ) -> torch.Tensor:
    """bool [N]: the hit triangles' planes pass through the points X [N, 3] (at depth s [N]), to DEPTH_TOL."""
    obj, prim = hits[1], hits[2]
    out = torch.zeros(obj.shape[0], dtype=torch.bool)
    for r, ow in enumerate(world.objects):
        k = (obj == r).nonzero()[:, 0]
        if k.numel():
            corner = ow.triangles(b[k], prim[k])[:, 0].detach()
            out[k] = dot(ow.face_normals(b[k], prim[k]), X[k] - corner).abs() <= 4 * DEPTH_TOL * s[k]
    return out


def _shading_offset(world: World, tangent: torch.Tensor, u_minus: torch.Tensor, u_plus: torch.Tensor,
                    view: torch.Tensor, both: torch.Tensor, s_e: torch.Tensor) -> torch.Tensor:
    """How far [N] past an edge or crossing curve (direction `tangent` [N, 3]) its two sides are shaded, given
    the directions u_minus, u_plus [N, 3] along the faces that the two sides show, away from the curve, the
    direction to the viewer [N, 3], and whether both sides show one of the curve's faces [N]: just past the
    curve, except where the viewer looks into a groove narrower than 90 degrees between the two faces (a concave
    crease; `both` is False for crossing curves, see the caller). There the forward pass's shadow rays, which
    leave a face eps along its normal (towards the viewer), start behind the other face where they are closer to
    the curve than eps cot(alpha) (alpha: the groove's opening angle): a strip of false shadow along the curve,
    moving with it, whose far boundary no estimator samples. Such a curve is shaded past the strip (1.5 eps
    cot(alpha), at most 16 eps). Anywhere else a sliver of shadow just past the curve is real (a part poking a
    few millimetres out of a plate under a grazing light casts one beside itself)."""
    past = DEPTH_TOL * s_e
    t = normalize(tangent)
    ua, ub, v = (normalize(w - dot(w, t)[:, None] * t) for w in (u_minus, u_plus, view))
    cos_alpha = dot(ua, ub).clamp(-1, 1)
    # the viewer inside the wedge spanned by ua and ub (their non-negative combinations)
    inside = (dot(torch.linalg.cross(ua, v), torch.linalg.cross(ua, ub)) >= 0) & (
        dot(torch.linalg.cross(ub, v), torch.linalg.cross(ub, ua)) >= 0)
    groove = both & inside & (cos_alpha > 0)
    cot = cos_alpha / (1 - cos_alpha ** 2).clamp_min(1e-12).sqrt()
    strip = (1.5 * cot).clamp_max(16.0) * world.ray_eps
    return torch.where(groove, torch.maximum(strip, past), past)
