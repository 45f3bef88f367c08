"""Primary boundary term in the material form (interaction.py): the occluding contours, i.e. projected silhouettes
and open boundaries, sliding over the surfaces seen past them (see boundary.py for the estimator).

A contour is a mesh edge, so the surface on the side of its own faces moves with it and carries no term; the
surface seen on the other side (behind, or the sky) contributes f (v_C - v) . n_out. Creases, shading seams, the
curves where parts cross and the edges of parts flush on others move with the surfaces on both sides and carry
none; where a contour touches the surface past it (a part standing on a plate) v_C - v vanishes with the gap."""

from __future__ import annotations

import math

import torch

from ...vecmath import dot
from ..interaction import attached_motion
from ..world import World, camera_rays, project, trace
from .edges import (
    DEPTH_TOL,
    EDGE_DENSITY,
    EdgeSamples,
    candidate_edges,
    clip_near_and_image,
    edge_on_faces,
    inside_image,
    own_face,
    stratified_pick,
    third_vertex,
    trace_past,
    turned_normal,
    view_vertices,
)

STREAM_PRIMARY = 0x5EED0001


def primary_boundary(world: World, job, M: int) -> list[EdgeSamples]:
    """Edge samples of the occluding contours (silhouettes and open boundaries) in every view."""
    out = []
    for b in range(world.B):
        eye = world.centers[b].detach()
        segs = []  # (object j, end points, faces, weights, clipped 3D params, image params, image length)
        for j in range(len(world.objects)):
            E, F, w = candidate_edges(world, j, b, eye=eye)
            if E.shape[0] == 0:
                continue
            V = view_vertices(world, j, b)
            P0, P1 = V[E[:, 0]], V[E[:, 1]]
            with torch.no_grad():
                keep, beta, alpha, length = clip_near_and_image(world, b, P0.detach(), P1.detach())
            segs.append((j, P0[keep], P1[keep], F[keep], w[keep], beta, alpha, length))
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
        for k, (j, P0, P1, F, w, beta, alpha, _) in enumerate(segs):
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
            for sigma, idx, L, hits in _uncovered_sides(world, job, bv, j, P0[e].detach(), P1[e].detach(), F[e],
                                                        x.detach(), n, counter[sel], seed):
                # f_sigma (v_C - v_sigma) . n_out: the contour moves over the surface seen past it
                motion = attached_motion(world, bv[idx], *hits[1:])
                weight = w[e][idx, None] * (total_len / M_b)  # w: 1/2 at a face seen edge-on
                out.append(EdgeSamples(bv[idx], x[idx] - motion, n[idx], -sigma * L * weight))
    return out


@torch.no_grad()
def _uncovered_sides(world: World, job, b, j, P0, P1, F, x, n, counter, seed):
    """The sides of segments P0 P1 [N, 3] of object j (faces F [N, K]) at image points x [N, 2] where none of
    their faces lies, for the segments the camera sees: -> a list of (sigma (+1 along n, -1 against), the
    samples' indices [k], the radiance L [k, 3] seen there and its hits (s, obj, prim, b12)). On a side that
    shows one of the segment's own faces the surface moves with the segment, which carries no term there."""
    N = x.shape[0]
    if N == 0:
        return []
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
    faces = world.objects[j].faces
    # a face of the edge seen edge-on (the kink of edges.fold_weights): the camera rays through the edge lie in
    # its plane and graze its far edges; where the edge is a contour they pass on the plane's far side, so they are
    # cast from the camera moved DEPTH_TOL of the depth that way
    edge_on, outward = edge_on_faces(V[faces[F.clamp_min(0)]], F, P0, P1, world.centers[b].detach(), None)
    o = o + (4 * DEPTH_TOL * s_e.abs())[:, None] * outward
    s_hit, obj_hit, prim_hit = trace(world, b, o, d)
    adjacent = own_face(world, j, obj_hit, prim_hit, F)
    # visible: the ray through x first meets one of the edge's own faces, or nothing before the edge (a sliver of
    # another face a hair in front still hides it, so the depth tolerance is tight)
    ok &= (s_e > 0) & (adjacent | (s_hit >= s_e * (1 - DEPTH_TOL)))
    X_e = o + s_e[:, None] * d
    covered = {-1.0: torch.zeros(N, dtype=torch.bool), 1.0: torch.zeros(N, dtype=torch.bool)}
    for c in range(F.shape[1]):  # the side of each adjacent face: that of its third vertex; none seen edge-on
        p3, _ = project(world, b, third_vertex(V[faces[F[:, c].clamp_min(0)]], P0, P1))
        side = torch.sign(((p3 - x) * n).sum(-1))
        for sigma in (-1.0, 1.0):
            covered[sigma] |= (F[:, c] >= 0) & (side == sigma) & ~edge_on[:, c]
    out = []
    for sigma in (-1.0, 1.0):
        k = (ok & ~covered[sigma]).nonzero()[:, 0]
        if k.numel() == 0:
            continue
        probe = camera_rays(world, b[k], x[k] + 1e-2 * sigma * n[k])[1]  # a hundredth of a pixel off the edge
        dirs, hits = _beside(world, b[k], o[k], d[k], probe, X_e[k], s_e[k], j, F[k])
        L, _, _ = job.radiance_from(world, counter[k] * 2 + int(sigma > 0), b[k], o[k], dirs, seed, hits=hits)
        out.append((sigma, k, L, hits))
    return out


def _beside(world: World, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, d_side: torch.Tensor,
            X_e: torch.Tensor, s_e: torch.Tensor, j: int, F: torch.Tensor
            ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """What the camera sees beside an edge point X_e [N, 3] (depth s_e [N] along the ray (o, d) [N, 3] through it)
    on the side where none of the edge's faces F [N, K] of object j lie.

    Where a surface passes through the edge point on that side (a part standing on a plate, two parts side by side
    with their boundary edges on one line), that surface, seen along the probe d_side [N, 3] just off the edge,
    the edge's faces stepped over: it touches the edge, so it moves with it where both belong to one rigid object.
    Anywhere else, the nearest hit along the ray through the edge point from just past it, the edge's faces
    stepped over (a sheet a hair behind the edge counts, where a probe off the edge would pass beside it).
    -> (ray directions [N, 3] from o, their nearest hits (s, obj, prim, b12), s along them from o)."""
    step = DEPTH_TOL * s_e
    start = o + (s_e * (1 + DEPTH_TOL))[:, None] * d  # from just past the surfaces counted as at the edge
    hits = trace_past(world, b, start, d, j, F, step)
    hits = (hits[0] + s_e * (1 + DEPTH_TOL), *hits[1:])
    dirs = d.clone()
    side = trace_past(world, b, o, d_side, j, F, step)
    touching = _through(world, b, side, X_e, s_e).nonzero()[:, 0]
    hits = tuple(h.index_copy(0, touching, hs[touching]) for h, hs in zip(hits, side))
    dirs[touching] = d_side[touching]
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
