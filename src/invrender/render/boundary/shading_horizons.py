"""Shading-horizon term of the material form (interaction.py): the curves inside smooth-shaded faces where the view
crosses the shading normal's horizon.

A hit is seen from the back of its shading normal n_s where n_s . (c - x) < 0 (c the camera centre), and is then
shaded with -n_s (two-sided) or black (one-sided): `surface`. With vertex normals, n_s(b) = sum_k b_k n_k, so on a
triangle the curve

    g(b) = n_s(b) . (c - x(b)) = 0,    x(b) = sum_k b_k v_k,

is a conic in the barycentric coordinates b, in a band beside the silhouettes. It moves over the surface when the
camera moves relative to the object: at fixed b, g changes by dg, and the curve by db = -dg grad_b g / |grad_b g|^2.
Both sides lie on the same moving surface, so the term of boundary.py is int (f_A - f_B) (v_C - v) . n dl, v_C - v
= J_pi (dx/db) db the image velocity of the curve relative to the surface.

Each triangle whose vertices lie on both sides has one arc, from the root of g on one crossed edge to the root on
the other; it is sampled along that chord (the arc's sagitta is second order in the triangle's size). A triangle
whose three vertices lie on one side but whose edge crosses the horizon twice (a sliver of the band inside one
triangle) is not sampled.
"""

from __future__ import annotations

import torch

from ..world import World, project, project_jacobian, trace
from .edges import EdgeSamples, spread_over_segments, turned_normal, view_vertices
from .pixel_borders import moving_objects

STREAM_HORIZON = 0x5EED0004
ROOT_STEPS = 40  # bisection steps for the root of g on a crossed edge (float64: 2^-40 of the edge)


def horizon_samples(world: World, job, M: int) -> list[EdgeSamples]:
    """Edge samples of the shading horizons of the smooth-shaded objects that move, in every view (M of them per
    view with job.boundary_samples, else EDGE_DENSITY per pixel of arc)."""
    smooth = [j for j in moving_objects(world) if world.objects[j].vertex_normals is not None]
    out = []
    for b in range(world.B):
        c = world.centers[b].detach().double()
        arcs = [(j, *_arcs(world, j, b, c)) for j in smooth]
        arcs = [a for a in arcs if a[1].shape[0]]
        seed = job.seed ^ STREAM_HORIZON
        # EDGE_DENSITY points per pixel of arc, without the contours' floor of M: the arcs are short (on the
        # 256 px sphere 373 px, against M = 32768) and their term's noise is small beside the others'
        floor = M if job.boundary_samples is not None else 0
        for k, e, u, inv_pdf, counter in spread_over_segments(world, job, b, floor, [(a[2], a[3]) for a in arcs],
                                                              seed, b << 40):
            j, prim, P0, P1, b0, b1 = arcs[k]
            a = u.double()[:, None]
            out += _samples(world, job, b, j, prim[e], b0[e] + a * (b1[e] - b0[e]), P1[e] - P0[e], inv_pdf, counter,
                            seed)
    return out


@torch.no_grad()
def _arcs(world: World, j: int, b: int, c: torch.Tensor):
    """The horizon arcs of object j in view b (camera centre c [3], float64): triangles prim [A] whose vertices lie
    on both sides of g = 0, the arc's end points P0, P1 [A, 3] (world) and their barycentric coordinates [A, 3]."""
    ow = world.objects[j]
    V = view_vertices(world, j, b).detach().double()
    N = ow.rotate(torch.tensor([b]), ow.vertex_normals.detach()).double()  # [V, 3] world
    g_v = (N * (c - V)).sum(-1)  # g at the vertices
    above = (g_v >= 0)[ow.faces]
    prim = (above.any(1) & ~above.all(1)).nonzero()[:, 0]
    if prim.numel() == 0:
        empty = torch.zeros(0, 3, dtype=torch.float64)
        return prim, empty, empty, empty, empty
    F = ow.faces[prim]
    ends, bary = [], []
    for k in range(3):  # the edges (k, k + 1) that the horizon crosses, in order
        i0, i1 = F[:, k], F[:, (k + 1) % 3]
        crossed = above[prim, k] != above[prim, (k + 1) % 3]
        t = _root(V[i0], V[i1], N[i0], N[i1], c)
        ends.append((crossed, V[i0] + t[:, None] * (V[i1] - V[i0])))
        w = torch.zeros(prim.shape[0], 3, dtype=torch.float64)
        w[:, k] = 1 - t
        w[:, (k + 1) % 3] = t
        bary.append(w)
    crossed = torch.stack([e[0] for e in ends], 1)  # [A, 3], two True per row
    first = crossed.int().argmax(1)  # the first crossed edge, then the last
    last = 2 - crossed.flip(1).int().argmax(1)
    P = torch.stack([e[1] for e in ends], 1)
    Bc = torch.stack(bary, 1)
    rows = torch.arange(prim.shape[0])
    return prim, P[rows, first], P[rows, last], Bc[rows, first], Bc[rows, last]


def _root(v0, v1, n0, n1, c) -> torch.Tensor:
    """t [E] in [0, 1] where g(t) = (n0 + t (n1 - n0)) . (c - v0 - t (v1 - v0)) changes sign (bisection; where it
    does not, an end)."""
    lo, hi = torch.zeros(v0.shape[0], dtype=torch.float64), torch.ones(v0.shape[0], dtype=torch.float64)
    g_lo = (n0 * (c - v0)).sum(-1)
    for _ in range(ROOT_STEPS):
        mid = 0.5 * (lo + hi)
        g = ((n0 + mid[:, None] * (n1 - n0)) * (c - v0 - mid[:, None] * (v1 - v0))).sum(-1)
        same = (g >= 0) == (g_lo >= 0)
        lo, hi = torch.where(same, mid, lo), torch.where(same, hi, mid)
    return 0.5 * (lo + hi)


def _samples(world: World, job, b: int, j: int, prim: torch.Tensor, bary: torch.Tensor, chord: torch.Tensor,
             inv_pdf: torch.Tensor, counter: torch.Tensor, seed: int) -> list[EdgeSamples]:
    """Samples at barycentric points bary [N, 3] (float64) of triangles prim of object j, on chords [N, 3] (world);
    the jump across the horizon is job.radiance_at's (the direct estimate, or a path's)."""
    ow = world.objects[j]
    n = prim.shape[0]
    bv = torch.full((n,), b, dtype=torch.int64)
    tri = ow.triangles(bv, prim)  # differentiable [N, 3, 3]
    n_k = ow.rotate(bv.repeat_interleave(3), ow.vertex_normals[ow.faces[prim]].reshape(-1, 3)).reshape(n, 3, 3)
    w = bary.to(tri.dtype)
    x = (w[..., None] * tri).sum(1)
    ns, r = (w[..., None] * n_k).sum(1), world.centers[b] - x
    g = (ns * r).sum(-1)  # g(b; theta)
    with torch.no_grad():
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        c = world.centers[b].detach()
        grad = torch.stack([((n_k[:, 1] - n_k[:, 0]) * r).sum(-1) - (ns * e1).sum(-1),
                            ((n_k[:, 2] - n_k[:, 0]) * r).sum(-1) - (ns * e2).sum(-1)], -1)  # grad_b g [N, 2]
        step = grad / (grad * grad).sum(-1, keepdim=True).clamp_min(1e-30)
        X0 = x.detach()
        tangent = project_jacobian(world, bv, X0, chord.to(X0.dtype))  # image tangent per unit chord parameter
        up = project_jacobian(world, bv, X0, step[:, :1] * e1 + step[:, 1:] * e2)  # towards g > 0 (above)
        nrm = turned_normal(tangent)
        # visible: in front of the camera, whose first hit towards x is x itself
        x0_img, z0 = project(world, bv, X0)
        dist = (X0 - c).norm(dim=-1)
        d = (X0 - c) / dist[:, None]
        o = c.expand_as(d)
        s, obj, hit_prim = trace(world, bv, o, d)
        seen = (((obj == j) & (hit_prim == prim)) | ((s - dist).abs() <= 1e-5 * dist)) & (z0 > 0)
        # both sides in one shading call: the first n rows from above n_s, the others from below
        two = lambda t: torch.cat([t, t])  # noqa: E731
        L = job.radiance_at(world, j, two(counter), two(bv), two(o), two(d), two(prim), two(dist),
                            two(w[:, 1:].to(d.dtype)), seed,
                            torch.cat([torch.ones_like(seen), torch.zeros_like(seen)]))
        L_above, L_below = L[:n], L[n:]
        # n out of region A: A is the side below the horizon where n points up, the side above otherwise
        n_up = (nrm * up).sum(-1) > 0
        jump = torch.where(n_up[:, None], L_below - L_above, L_above - L_below)
        coef = jump * (inv_pdf.to(jump.dtype) * tangent.norm(dim=-1))[:, None] * seen[:, None]
    # the curve point relative to the surface: x(b) fixed, moved by db = -dg grad / |grad|^2
    dg = g - g.detach()
    dX = -(dg[:, None] * step[:, :1]) * e1 - (dg[:, None] * step[:, 1:]) * e2
    x_img = x0_img.detach() + project_jacobian(world, bv, X0, dX)
    return [EdgeSamples(bv, x_img.to(nrm.dtype), nrm, coef.to(nrm.dtype))]
