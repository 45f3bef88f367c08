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

import torch

from .sampling import uniform
from .world import World, project, trace

EPS_PX = 1e-2  # side offset of the two radiance evaluations, in pixels
STREAM_PRIMARY, STREAM_SHADOW = 0x5EED0001, 0x5EED0002


def boundary_loss(world: World, job, grad_img: torch.Tensor) -> torch.Tensor:
    """Scalar whose gradient w.r.t. the world's parameters is the boundary term of sum(grad_img * image)."""
    g = grad_img.reshape(world.B, world.H, world.W, 3)
    M = job.boundary_samples if job.boundary_samples is not None else 4 * job.spp * (world.H + world.W)
    if M == 0:
        return torch.zeros(())
    total = primary_boundary(world, job, g, M)
    for l_idx, (kind, _, _) in enumerate(world.lights):
        if kind in ("point", "directional"):
            total = total + shadow_boundary(world, job, g, M, l_idx)
    return total


# ---- candidate edges -----------------------------------------------------------------------------------------
def _world_vertices(world: World, j: int, b: int) -> torch.Tensor:
    ow = world.objects[j]
    k = b if ow.R.shape[0] > 1 else 0
    return ow.vertices @ ow.R[k].T + ow.t[k]


def _facing(V: torch.Tensor, faces: torch.Tensor, eye: torch.Tensor | None, direction: torch.Tensor | None):
    """Face normals [F, 3] and the sign of n . (c - eye) (or n . direction): which side the viewer sees."""
    tri = V[faces]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    view = (tri.mean(1) - eye) if eye is not None else direction.expand_as(n)
    return n, (n * view).sum(-1) > 0


def _candidates(world: World, j: int, b: int, eye=None, direction=None, creases: bool = False):
    """Edges [E', 2] of object j in view b that can bound a discontinuity seen from `eye` (or along
    `direction`): silhouettes and boundaries, plus creases (adjacent face normals differ) when asked."""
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
    return edges[keep]


# ---- primary visibility ------------------------------------------------------------------------------------------
def primary_boundary(world: World, job, g: torch.Tensor, M: int) -> torch.Tensor:
    total = torch.zeros(())
    for b in range(world.B):
        eye = world.centers[b].detach()
        segs = []  # (object j, edge vertex indices [E, 2], clipped 3D params [E, 2], screen params [E, 2], len)
        for j, ow in enumerate(world.objects):
            E = _candidates(world, j, b, eye=eye, creases=ow.source.mesh.shading == "flat")
            if E.shape[0] == 0:
                continue
            with torch.no_grad():
                V = _world_vertices(world, j, b).detach()
                clip = _clip_near_and_image(world, b, V[E[:, 0]], V[E[:, 1]])
            if clip is not None:
                segs.append((j, E[clip[0]], *clip[1:]))
        if not segs:
            continue
        lengths = torch.cat([s[-1] for s in segs])
        if float(lengths.sum()) <= 0:
            continue
        total_len = lengths.sum()
        counter = torch.arange(M, dtype=torch.int64) + b * M
        seed = job.seed ^ STREAM_PRIMARY
        pick = torch.searchsorted(torch.cumsum(lengths, 0) / total_len, uniform(seed, counter, 0).double()
                                  .to(lengths.dtype)).clamp_max(lengths.shape[0] - 1)
        u = uniform(seed, counter, 1)
        starts = torch.cumsum(torch.tensor([0] + [s[1].shape[0] for s in segs]), 0)
        for k, (j, E, beta, alpha, _) in enumerate(segs):
            sel = (pick >= starts[k]) & (pick < starts[k + 1])
            if not bool(sel.any()):
                continue
            e = pick[sel] - starts[k]
            V = _world_vertices(world, j, b)
            A = V[E[e, 0]] + beta[e, :1] * (V[E[e, 1]] - V[E[e, 0]])  # near-clipped 3D end points
            Bq = V[E[e, 0]] + beta[e, 1:] * (V[E[e, 1]] - V[E[e, 0]])
            bv = torch.full((e.shape[0],), b, dtype=torch.int64)
            pA, _ = project(world, bv, A)
            pB, _ = project(world, bv, Bq)
            a = alpha[e, :1] + u[sel][:, None] * (alpha[e, 1:] - alpha[e, :1])
            x = pA + a * (pB - pA)  # differentiable image-plane point of the moving edge
            total = total + _edge_term(world, job, g, bv, x, (pB - pA).detach(), total_len / M,
                                       counter[sel], seed)
    return total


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
def shadow_boundary(world: World, job, g: torch.Tensor, M: int, l_idx: int) -> torch.Tensor:
    kind, params, _ = world.lights[l_idx]
    total = torch.zeros(())
    for b in range(world.B):
        if kind == "point":
            eye, direction = params["position"].detach(), None
        else:
            eye, direction = None, params["direction"].detach()
        segs = []
        for j in range(len(world.objects)):
            E = _candidates(world, j, b, eye=eye, direction=direction)
            if E.shape[0]:
                with torch.no_grad():
                    V = _world_vertices(world, j, b).detach()
                    segs.append((j, E, (V[E[:, 1]] - V[E[:, 0]]).norm(dim=-1)))
        if not segs:
            continue
        lengths = torch.cat([s[2] for s in segs])
        total_len = lengths.sum()
        if float(total_len) <= 0:
            continue
        counter = torch.arange(M, dtype=torch.int64) + (b * len(world.lights) + l_idx) * M
        seed = job.seed ^ STREAM_SHADOW
        pick = torch.searchsorted(torch.cumsum(lengths, 0) / total_len, uniform(seed, counter, 0)
                                  ).clamp_max(lengths.shape[0] - 1)
        u = uniform(seed, counter, 1)[:, None]
        starts = torch.cumsum(torch.tensor([0] + [s[1].shape[0] for s in segs]), 0)
        for k, (j, E, lens) in enumerate(segs):
            sel = (pick >= starts[k]) & (pick < starts[k + 1])
            if not bool(sel.any()):
                continue
            e = pick[sel] - starts[k]
            a = u[sel]
            total = total + _shadow_term(world, job, g, b, l_idx, j, E[e], a, total_len / (lens[e] * M),
                                         counter[sel], seed)
    return total


def _shadow_term(world, job, g, b, l_idx, j, E, a, inv_pdf, counter, seed):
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
        hit = obj >= 0
    if not bool(hit.any()):
        return torch.zeros(())
    idx = hit.nonzero()[:, 0]
    total = torch.zeros(())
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
        from .interaction import ray_triangle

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
            ok = (z.detach() > 0) & torch.isfinite(dx).all(-1) & _seen_by_camera(world, bv[ridx], y.detach())
        if not bool(ok.any()):
            continue
        sub = ok.nonzero()[:, 0]
        weight = inv_pdf[ridx][sub] * dx[sub].norm(dim=-1)
        total = total + _edge_term(world, job, g, bv[ridx][sub], x[sub], dx[sub], weight, counter[ridx][sub], seed)
    return total


def _seen_by_camera(world: World, b: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """bool [N]: the camera's first hit along its ray towards y [N, 3] is y itself (the shadow edge on the
    receiver is what the image shows there, not something in front of it)."""
    C = world.centers[b].detach()
    d = y - C
    dist = d.norm(dim=-1)
    s, _, _ = trace(world, b, C, d / dist[:, None])
    return (s - dist).abs() <= 1e-3 * dist + 4 * world.ray_eps


def _project_jacobian(world: World, b: torch.Tensor, y: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """d pi(y) = J_pi(y) dy for world points y [N, 3] and displacements dy [N, 3] -> [N, 2] pixels."""
    Yc = (world.R_c[b] @ y[..., None])[..., 0] + world.t_c[b]
    dYc = (world.R_c[b] @ dy[..., None])[..., 0]
    Z = Yc[:, 2]
    du = world.fx[b] * (dYc[:, 0] / Z - Yc[:, 0] * dYc[:, 2] / Z**2)
    dv = world.fy[b] * (dYc[:, 1] / Z - Yc[:, 1] * dYc[:, 2] / Z**2)
    return torch.stack([du, dv], -1).detach()


# ---- the common estimator ----------------------------------------------------------------------------------------
def _edge_term(world: World, job, g, b, x, tangent, weight, counter, seed) -> torch.Tensor:
    """sum_k stopgrad(w(x_k) . (L- - L+) weight_k) (n_k . x_k(theta)) for image-plane curve points x [N, 2]
    (differentiable) with tangents [N, 2]; n = the tangent turned by +90 degrees."""
    with torch.no_grad():
        xd = x.detach()
        t = tangent / tangent.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        n = torch.stack([-t[:, 1], t[:, 0]], -1)
        inside = (xd[:, 0] >= 0) & (xd[:, 0] < world.W) & (xd[:, 1] >= 0) & (xd[:, 1] < world.H)
        inside &= torch.isfinite(xd).all(-1)
        if not bool(inside.any()):
            return torch.zeros(())
        k = inside.nonzero()[:, 0]
        bk, xk, nk = b[k], xd[k], n[k]
        both = torch.cat([xk - EPS_PX * nk, xk + EPS_PX * nk])
        bb = torch.cat([bk, bk])
        cc = torch.cat([counter[k] * 2, counter[k] * 2 + 1])
        L, _, _, _ = job.radiance(world, cc, bb, both, seed_override=seed)
        dL = L[: k.shape[0]] - L[k.shape[0]:]  # L- - L+
        px = xk.floor().long()
        w = g[bk, px[:, 1], px[:, 0]]
        coef = (w * dL).sum(-1) * (weight[k] if torch.is_tensor(weight) and weight.dim() else weight)
    return (coef * (nk * x[k]).sum(-1)).sum()
