"""Indirect visibility term of the path tracer (render/integrators/path.py) in the material form: the occluding
contours seen from the path's vertices (secondary edge sampling, Li, Aittala, Durand and Lehtinen 2018).

At a path vertex x the walk estimates I = int f(x, w) L_in(x, w) dw over the directions w. L_in jumps where w
crosses the contour of an occluder seen from x (a silhouette or open boundary edge of a mesh). In the material
form (every vertex attached to its triangle, interaction.py) the side of the contour's own faces moves with it
and carries no term, as for the camera's contours (primary_edges.py); the surface seen past it does:

    dI/dtheta  <-  -sigma int_C f(w) L_B(w) n . (v_C - v_B) dl

in the image plane of a virtual pinhole at x looking along w (unit focal length: dw = du at its centre), sigma the
side of the contour's normal n on which the background lies, L_B the radiance arriving from there (a path
continuing from x past the edge), v_C the contour's image velocity and v_B that of the attached surface point seen
past it (0 for the sky, which stays put as x moves). One sample per path vertex: an edge of any object picked by
length (density 1 / total length over the scene's edges), a point on it uniform, kept where the edge is a contour
seen from x, above x's surface and visible from x. Unbiased, and noisy where few of the scene's edges are contours.
"""

from __future__ import annotations

import torch

from ...vecmath import dot, normalize
from ..interaction import Surface, attached_points, surface
from ..sampling import frame, pixel_points, uniform
from ..world import World, camera_rays, trace
from .edges import DEPTH_TOL, own_face, third_vertex, trace_past, turned_normal, view_vertices

STREAM_SECONDARY = 0x5EED0006
GRAZING = 1e-4  # cosine above x's plane below which a direction is taken as in it (f cos is below that there)
STREAM_SKY = 0x5EED0008  # the direct integrator's sky contours
SKY_CONTOUR_EDGES = 16  # contour samples at one camera hit per pixel (the edge picked, not the hit, is the noise)


def edge_table(world: World) -> tuple[torch.Tensor, ...]:
    """Every object's edges (mesh.edges()) for picking by length, made once per world: (object [E], edge index
    within its object [E], cumulative length share [E] float64, total length in metres)."""
    if "secondary edges" not in world.memo:
        obj, local, lengths = [], [], []
        for j, ow in enumerate(world.objects):
            edges, _ = ow.mesh.edges()
            V = view_vertices(world, j, 0).detach()
            lengths.append((V[edges[:, 1]] - V[edges[:, 0]]).norm(dim=-1).double())
            obj.append(torch.full((edges.shape[0],), j, dtype=torch.int64))
            local.append(torch.arange(edges.shape[0]))
        length = torch.cat(lengths)
        total = float(length.sum())
        world.memo["secondary edges"] = (torch.cat(obj), torch.cat(local), torch.cumsum(length, 0) / total, total)
    return world.memo["secondary edges"]


def virtual_image(x: torch.Tensor, w: torch.Tensor, t1: torch.Tensor, t2: torch.Tensor, y: torch.Tensor
                   ) -> torch.Tensor:
    """Points y [N, 3] in the image [N, 2] of pinholes at x [N, 3] looking along w (tangents t1, t2; unit focal)."""
    v = y - x
    return torch.stack([dot(v, t1), dot(v, t2)], -1) / dot(v, w)[:, None]


def contour_samples(world: World, b: torch.Tensor, S: Surface, wo: torch.Tensor, material, mp: dict,
                    counter: torch.Tensor, seed: int, radiance) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One contour sample per vertex S [N] (attached, of one object, in views b [N], seen from wo [N, 3], with
    `material` and its values mp), its random numbers keyed by (seed, counter [N]). `radiance(b, o, d, hits,
    counter)` -> [n, 3]: what arrives at o from direction d whose nearest hits are `hits` (a continued path).
    -> (rows [m] of the vertices that got a term, coef [m, 3] = -sigma f L_B |dl_u / dl| / p (detached), normal
    motion [m] n . (u_C - (u_B - stopgrad u_B)), differentiable in the scene): the term is sum coef * motion."""
    obj_of, local_of, cdf, total = edge_table(world)
    e = torch.searchsorted(cdf, uniform(seed, counter, 0).double().clamp_max(float(cdf[-1]) * (1 - 1e-12)),
                           right=True).clamp_max(cdf.numel() - 1)
    j_e, t = obj_of[e], uniform(seed, counter, 1)[:, None]
    N = S.x.shape[0]
    A, B = torch.zeros(N, 3), torch.zeros(N, 3)  # the edges' end points (detached)
    E = torch.zeros(N, 2, dtype=torch.int64)
    F = torch.full((N, 2), -1, dtype=torch.int64)
    thirds = torch.zeros(2, N, 3)
    views = int(b.max()) + 1 if N else 1
    key = j_e * views + b  # (object, view) as one code: a 1-D unique (unique over rows, dim=0, is slow)
    with torch.no_grad():
        for code in torch.unique(key).tolist():  # end points, faces and their third corners
            j, bj = divmod(code, views)
            rows = (key == code).nonzero()[:, 0]
            ow = world.objects[j]
            edges, adj = ow.mesh.edges()
            V = view_vertices(world, j, bj).detach()
            E[rows], F[rows] = edges[local_of[e[rows]]], adj[local_of[e[rows]], :2]
            A[rows], B[rows] = V[E[rows, 0]], V[E[rows, 1]]
            for c in range(2):
                thirds[c, rows] = third_vertex(V[ow.faces[F[rows, c].clamp_min(0)]], A[rows], B[rows])
        x = S.x.detach()
        qd = A + t * (B - A)
        ng, ns = S.ng.detach(), S.ns.detach()
        v = qd - x
        dist = v.norm(dim=-1).clamp_min(1e-30)
        w = v / dist[:, None]
        m = torch.linalg.cross(B - A, A - x)  # the plane through the edge and x: a contour where both faces fold
        contour = (F[:, 1] < 0) | (dot(m, thirds[0] - A) * dot(m, thirds[1] - A) >= 0)
        eps = world.ray_eps
        # above x (by more than GRAZING: the edges of x's own triangle lie in its plane and pass the fold test)
        keep = (contour & (dot(ng, w) > GRAZING) & (dot(ns, w) > 0) & (dist > 4 * eps)).nonzero()[:, 0]
        # rays from x's offset origin through the edge point itself (a ray parallel to x -> q would pass beside
        # the edge, inside the occluder on one side of it)
        o = x + ng * eps
        v_o = qd - o
        s_e = v_o.norm(dim=-1).clamp_min(1e-30)
        w_o = v_o / s_e[:, None]
        if keep.numel():  # visible from x: nothing before the edge but its own faces
            s_hit, o_hit, p_hit = trace(world, b[keep], o[keep], w_o[keep])
            own = torch.zeros(keep.numel(), dtype=torch.bool)
            for j in torch.unique(j_e[keep]).tolist():
                r = (j_e[keep] == j).nonzero()[:, 0]
                own[r] = own_face(world, j, o_hit[r], p_hit[r], F[keep][r])
            keep = keep[own | (s_hit >= s_e[keep] * (1 - DEPTH_TOL))]
    empty = (torch.zeros(0, dtype=torch.int64), torch.zeros(0, 3), torch.zeros(0))
    if keep.numel() == 0:
        return empty
    k = keep
    q = torch.zeros(k.numel(), 3)  # the kept contour points, moving with their edges (differentiable)
    for code in torch.unique(key[k]).tolist():
        j, bj = divmod(code, views)
        r = (key[k] == code).nonzero()[:, 0]
        V = view_vertices(world, j, bj)
        P0, P1 = V[E[k[r], 0]], V[E[k[r], 1]]
        q = q.index_copy(0, r, P0 + t[k[r]] * (P1 - P0))
    rows_out, coefs, motions = [], [], []
    with torch.no_grad():
        t1, t2 = frame(w[k])
        e_u = torch.stack([dot(B[k] - A[k], t1), dot(B[k] - A[k], t2)], -1) / dist[k][:, None]
        n_u = turned_normal(e_u)
        weight = e_u.norm(dim=-1) / (B[k] - A[k]).norm(dim=-1).clamp_min(1e-30) * total  # |dl_u/dl| / p
        covered = {1.0: torch.zeros(k.numel(), dtype=torch.bool), -1.0: torch.zeros(k.numel(), dtype=torch.bool)}
        m3 = n_u[:, :1] * t1 + n_u[:, 1:] * t2  # n_u as a world direction: the side of the plane through x and
        for c in range(2):  # the edge, which holds for corners behind x too (a large face's), unlike a projection
            side = torch.sign(dot(m3, thirds[c, k] - x[k]))
            for sigma in covered:
                covered[sigma] |= (F[k, c] >= 0) & (side == sigma)
        f = material.eval(S.uv[k] if S.uv is not None else None, ns[k], w[k], wo[k].detach(), mp).detach()
    for sigma, cov in covered.items():
        r = (~cov).nonzero()[:, 0]
        if r.numel() == 0:
            continue
        kr = k[r]
        with torch.no_grad():  # past the edge point on its uncovered side: the background, own faces stepped over
            start = o[kr] + (s_e[kr] * (1 + DEPTH_TOL))[:, None] * w_o[kr]
            hits = _past(world, b[kr], start, w_o[kr], j_e[kr], F[kr], DEPTH_TOL * s_e[kr])
            hits = (hits[0] + s_e[kr] * (1 + DEPTH_TOL), *hits[1:])
            L_B = radiance(b[kr], o[kr], w_o[kr], hits, counter[kr] * 2 + int(sigma > 0))
            coef = -sigma * f[r] * L_B * weight[r][:, None]
        # n . (u_C - (u_B - stopgrad u_B)) in the virtual image of the moving vertex x(theta)
        xr = S.x[kr]
        u_C = virtual_image(xr, w[kr], t1[r], t2[r], q[r])
        Y, hit = attached_points(world, b[kr], hits[1], hits[2], hits[3])
        u_Y = virtual_image(xr, w[kr], t1[r], t2[r], torch.where(hit[:, None], Y, xr.detach() + w[kr]))
        u_B = torch.where(hit[:, None], u_Y - u_Y.detach(), torch.zeros_like(u_Y))
        rows_out.append(kr)
        coefs.append(coef)
        motions.append((n_u[r] * (u_C - u_B)).sum(-1))
    if not rows_out:
        return empty
    return torch.cat(rows_out), torch.cat(coefs), torch.cat(motions)


def _past(world: World, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, j: torch.Tensor, F: torch.Tensor,
          step: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """trace_past for rays whose edges belong to objects j [N] (several objects in one batch)."""
    out = None
    for jj in torch.unique(j).tolist():
        r = (j == jj).nonzero()[:, 0]
        h = trace_past(world, b[r], o[r], d[r], jj, F[r], step[r])
        if out is None:
            out = [torch.zeros((j.shape[0],) + x.shape[1:], dtype=x.dtype) for x in h]
            out[1].fill_(-1)
        for a, x in zip(out, h):
            a[r] = x
    return tuple(out)


def sky_contour_loss(world: World, job, grad_img: torch.Tensor) -> torch.Tensor:
    """The direct integrator's sky term seen past contours: its environment estimate at a camera ray's hit x is
    int f L_env V dw, whose visibility V jumps at the contours seen from x. A scalar whose gradient is that
    boundary term of sum(grad_img * image): SKY_CONTOUR_EDGES contour_samples at the hit of one camera sample per
    pixel (their own random numbers), with L_B the sky where the background is the
    sky and 0 where it is a surface (the direct integrator's surfaces send no sky light on). The edge picked, not
    where in the pixel the hit lies, makes the term's noise: 16 edges at one hit have the variance of 16 hits with
    one edge each (Spot, 4 views, 128 px) at a third of the cost."""
    env = world.environment()
    if env is None:
        return torch.zeros(())
    radiance = next(params["radiance"] for kind, params, _ in world.lights if kind == "environment").detach()
    g = grad_img.reshape(-1, 3)
    seed = job.seed ^ STREAM_SKY

    def sky(b, o, d, hits, counter):
        return torch.where((hits[1] < 0)[:, None], env.eval(d, radiance), torch.zeros_like(d))

    K = SKY_CONTOUR_EDGES
    total = torch.zeros(())
    HW = world.H * world.W
    per_chunk = max(1, job.chunk // K)
    for p0 in range(0, world.B * HW, per_chunk):  # pixels over all views, one camera sample each
        pix = torch.arange(p0, min(world.B * HW, p0 + per_chunk))
        b, i = pix // HW, pix % HW  # the view, and the pixel within it (the sample's counter)
        o, d = camera_rays(world, b, pixel_points(seed, i, world.W, 1))
        with torch.no_grad():
            _, obj, prim = trace(world, b, o.detach(), d.detach())
        for j in torch.unique(obj[obj >= 0]).tolist():
            if j in world.emitters.values():
                continue
            idx = (obj == j).nonzero()[:, 0]
            S = surface(world, j, b[idx], o[idx], d[idx], prim[idx], attached=True)
            wo = normalize(o[idx] - S.x)
            rep = torch.arange(idx.numel()).repeat_interleave(K)  # each hit K times, its contour samples' rows
            S, wo, idx = S.at(rep), wo[rep], idx[rep]
            counter = i[idx] * K + torch.arange(K).repeat(rep.numel() // K)
            material = world.objects[j].source.material
            mp = {name: world.material_params[j][name] for name in material.parameters()}
            rows, coef, motion = contour_samples(world, b[idx], S, wo, material, mp, counter, seed, sky)
            if not material.two_sided:
                coef = coef * (~S.back[rows])[:, None]
            w = (g[pix[idx][rows]] * coef).sum(-1).detach() / K
            total = total + (w * motion).sum()
    return total
