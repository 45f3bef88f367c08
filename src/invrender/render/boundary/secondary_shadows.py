"""Shadows seen through bounces, for the path tracer (render/integrators/path.py) in the material form: the shadow
edges of point and directional lights on the surfaces that a path vertex sees.

At a path vertex x the walk estimates I = int f(x, w) L_in(x, w) dw; the light that a surface point y seen along w
sends back towards x holds the next-event estimate of a point or directional light at y, whose visibility jumps
across the shadow curve that the light's silhouette edges cast on y's surface. Both sides of that curve are the
same surface (attached, moving alike), so in the virtual pinhole image at x looking along w (unit focal length,
dw = du at its centre; secondary_edges.py) the term is

    dI/dtheta  <-  int_C f(w) L_l(y -> x) (v_C - v_y) . n_(lit -> dark) dl,

L_l the light's contribution at y towards x, v_C the image velocity of the shadow curve (the cast of an occluder
edge point q moving with the light, the occluder and the receiver's plane) and v_y that of the receiver's attached
point. One sample per path vertex and light: a silhouette edge of the light picked by length, a point q on it, cast
onto the receiver y, kept where x sees y; which side is lit, by the light's visibility from two points of the
receiver beside y.
"""

from __future__ import annotations

import torch

from ...vecmath import dot, normalize, triangle_normal
from ..integrators.direct import shadow_ray
from ..interaction import Surface, attached_points, ray_triangle, surface
from ..sampling import frame, uniform
from ..world import World, occluded, trace
from .edges import own_face, turned_normal
from .secondary_edges import virtual_image
from .shadow_edges import cast_onto, cast_tangent, light_rays, off_edge_on, silhouette_segments

STREAM_SHADOW_SEEN = 0x5EED0009
# the lit-side probes' distance beside the shadow curve, in units of the scene's extent (at 1e-4 most probes of a
# faceted sphere's shadow on a floor fell on one side: the cast point is not the forward pass's boundary to that)
SIDE_PROBE = 1e-3


def light_silhouettes(world: World, l_idx: int) -> tuple[torch.Tensor, ...]:
    """Every object's segments that cast shadow edges of light l_idx (view 0), made once per world: (object [E],
    end points P0, P1 [E, 3] (differentiable), faces [E, 2], weights [E] and edge-on normals [E, 3]
    (silhouette_segments), cumulative length share [E] float64, total length)."""
    key = ("light silhouettes", l_idx)
    if key not in world.memo:
        kind, params, _ = world.lights[l_idx]
        eye = params["position"].detach() if kind == "point" else None
        direction = params["direction"].detach() if kind == "directional" else None
        obj, P0s, P1s, Fs, ws, outs = [], [], [], [], [], []
        for j in range(len(world.objects)):
            P0, P1, F, _, w, outward = silhouette_segments(world, j, 0, eye, direction)
            obj.append(torch.full((P0.shape[0],), j, dtype=torch.int64))
            P0s.append(P0)
            P1s.append(P1)
            Fs.append(F)
            ws.append(w)
            outs.append(outward)
        P0, P1 = torch.cat(P0s), torch.cat(P1s)
        length = (P1 - P0).detach().norm(dim=-1).double()
        total = float(length.sum())
        cdf = torch.cumsum(length, 0) / max(total, 1e-300)
        world.memo[key] = (torch.cat(obj), P0, P1, torch.cat(Fs), torch.cat(ws), torch.cat(outs), cdf, total)
    return world.memo[key]


def shadow_samples(world: World, b: torch.Tensor, S: Surface, wo: torch.Tensor, material, mp: dict,
                   counter: torch.Tensor, seed: int, l_idx: int
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One sample of light l_idx's shadow curves per vertex S [N] (attached, of one object, views b [N], seen from
    wo, with `material` and its values mp), keyed by (seed, counter [N]) -> (rows [m], coef [m, 3] detached,
    normal motion [m]): the term is sum coef * motion (see the module docstring)."""
    obj_of, P0_all, P1_all, F_all, w_all, out_all, cdf, total = light_silhouettes(world, l_idx)
    empty = (torch.zeros(0, dtype=torch.int64), torch.zeros(0, 3), torch.zeros(0))
    if total <= 0 or bool((b > 0).any()):  # batched views: not sampled (the silhouettes are view 0's)
        return empty
    kind, params, _ = world.lights[l_idx]
    eps = world.ray_eps
    e = torch.searchsorted(cdf, uniform(seed, counter, 0).double().clamp_max(float(cdf[-1]) * (1 - 1e-12)),
                           right=True).clamp_max(cdf.numel() - 1)
    t = uniform(seed, counter, 1)[:, None]
    q = P0_all[e] + t * (P1_all[e] - P0_all[e])  # differentiable occluder point
    with torch.no_grad():
        qd = q.detach()
        w_l = normalize(light_rays(kind, params, qd)[1].detach())
        _, r_obj, r_prim, _ = trace(world, b, off_edge_on(world, qd, out_all[e]) + w_l * eps, w_l, barycentrics=True)
        cast = r_obj >= 0
        for j in torch.unique(obj_of[e]).tolist():  # a ray into one of the edge's own faces casts no edge
            rows = (obj_of[e] == j).nonzero()[:, 0]
            cast[rows] &= ~own_face(world, j, r_obj[rows], r_prim[rows], F_all[e][rows])
    keep = cast.nonzero()[:, 0]
    rows_out, coefs, motions = [], [], []
    for r in torch.unique(r_obj[keep]).tolist():
        k = keep[r_obj[keep] == r]
        tri = world.objects[r].triangles(b[k], r_prim[k])  # receiver triangles, differentiable
        origin, dirn, s_q = light_rays(kind, params, q[k])
        y, s_y, beyond = cast_onto(origin, dirn, tri, s_q)  # the shadow curve point, differentiable
        with torch.no_grad():
            yd, x = y.detach(), S.x[k].detach()
            v = yd - x
            dist = v.norm(dim=-1).clamp_min(1e-30)
            w = v / dist[:, None]
            ok = beyond & (dot(S.ng[k].detach(), w) > 0) & (dot(S.ns[k].detach(), w) > 0) & (dist > 4 * eps)
            # x sees y: the first hit from x towards y is the receiver triangle, at y
            o = x + S.ng[k].detach() * eps
            s_hit, h_obj, h_prim = trace(world, b[k], o, normalize(yd - o))
            ok &= (h_obj == r) & (h_prim == r_prim[k]) & ((s_hit - (yd - o).norm(dim=-1)).abs() <= 8 * eps)
            sub = ok.nonzero()[:, 0]
        if sub.numel() == 0:
            continue
        ks = k[sub]
        with torch.no_grad():
            dd, nr, tri_d = dirn[sub].detach(), triangle_normal(tri[sub].detach()), tri[sub].detach()
            e3 = (P1_all[e[ks]] - P0_all[e[ks]]).detach()
            s_cast = s_y[sub].detach() if kind == "point" else torch.ones_like(s_y[sub])
            dy = cast_tangent(e3, nr, dd, s_cast)  # the curve's tangent on the receiver, per unit t
            t1, t2 = frame(w[sub])
            e_u = torch.stack([dot(dy, t1), dot(dy, t2)], -1) / dist[sub][:, None]
            n_u = turned_normal(e_u)
            weight = e_u.norm(dim=-1) / e3.norm(dim=-1).clamp_min(1e-30) * total * w_all[e[ks]]
            # which side is lit: the light's visibility from two receiver points beside y, across the curve
            across = normalize(torch.linalg.cross(nr, dy))
            probe = SIDE_PROBE * world.extent
            lit = []
            for sign in (1.0, -1.0):
                p = yd[sub] + sign * probe * across
                p = p - dot(nr, p - tri_d[:, 0])[:, None] * nr  # onto the receiver's plane
                to_l = (params["position"].detach() - p) if kind == "point" else -dd
                reach = to_l.norm(dim=-1) if kind == "point" else torch.full_like(p[:, 0], 1e30)
                lit.append(~occluded(world, b[ks], p, normalize(to_l), reach - 2 * eps, from_surface=True))
            one = lit[0] ^ lit[1]
            m3 = n_u[:, :1] * t1 + n_u[:, 1:] * t2  # n_u as a world direction
            lit_side = torch.where(lit[0], 1.0, -1.0) * torch.sign(dot(m3, across)) * one  # +1: lit along +n_u
            # L_l(y -> x): the light's contribution at the receiver, towards x
            Sy = surface(world, r, b[ks], x[sub], w[sub], r_prim[ks])
            wi, Li, _ = shadow_ray(world, Sy, kind, {k_: v_.detach() for k_, v_ in params.items()})
            mr = world.objects[r].source.material
            mpr = {name: world.material_params[r][name].detach() for name in mr.parameters()}
            L_y = mr.eval(Sy.uv, Sy.ns, wi, -w[sub], mpr) * Li
            if not mr.two_sided:
                L_y = L_y * (~Sy.back)[:, None]
            f = material.eval(S.uv[ks] if S.uv is not None else None, S.ns[ks].detach(), w[sub], wo[ks].detach(),
                              mp).detach()
            coef = -lit_side[:, None] * f * L_y * weight[:, None]
            _, w1, w2 = ray_triangle(origin[sub].detach(), dd, tri_d)
        xr = S.x[ks]
        u_C = virtual_image(xr, w[sub], t1, t2, y[sub])
        Y, _ = attached_points(world, b[ks], torch.full_like(ks, r), r_prim[ks], torch.stack([w1, w2], -1))
        u_Y = virtual_image(xr, w[sub], t1, t2, Y)
        rows_out.append(ks)
        coefs.append(coef)
        motions.append((n_u * (u_C - (u_Y - u_Y.detach()))).sum(-1))
    if not rows_out:
        return empty
    return torch.cat(rows_out), torch.cat(coefs), torch.cat(motions)
