"""Unidirectional path tracing with next-event estimation and multiple importance sampling, and its gradient by
Path Replay Backpropagation (Vicini, Speierer and Jakob 2021).

The radiance along a camera ray is estimated by a random walk x_0, x_1, ... (the rendering equation unrolled):

    L = sum_k beta_k E_k,    beta_0 = 1,    beta_{k+1} = beta_k f_k(w_k) cos / (p_k(w_k) q_k),

where E_k is what the walk collects at step k: the radiance of the sky if the ray of step k escapes, or of an
area light's front if it hits one (weighted by the power heuristic w = p_bsdf^2 / (p_bsdf^2 + p_light^2)
against the light's own sampling; 1 for camera rays; the walk ends on a light), else the next-event estimates
at x_k of every light (point and directional lights: their one direction; the environment: one
luminance-sampled direction; an area light: one point uniform over its area, p_light = |y - x|^2 / (A cos);
the last two weighted w = p_light^2 / (p_light^2 + p_bsdf^2)). w_k is drawn
from the BRDF (render/sampling/bsdf.py), q_k is Russian roulette's survival probability (min(max beta, 0.95) from
`rr_depth` segments on). Depths count segments, the camera ray included, as Mitsuba's `max_depth` does: 1 sees
the lights directly (the sky, area lights) and nothing lit, 2 is direct light.

PRB (material form, Zhang et al. 2020): in a replay every vertex x_k is re-evaluated attached to its triangle
(fixed barycentrics, render/interaction.py), so the path is a function of theta through its vertices, and the
estimate factors as L = sum_k beta_k E_k with beta_{k+1} = beta_k g_k, where the segment x_k -> x_{k+1} carries

    g_k = f_k(wo_k, wi_k) |n_{k+1} . wi_k| |e1 x e2|_{k+1} / (r_k^2 stopgrad(p_A)),    r_k wi_k = x_{k+1} - x_k

(the solid-angle density converted to the area of the attached triangle, held fixed; a segment that escapes to the
sky keeps its sampled direction: g_k = f_k(wo_k, wi_k) / stopgrad(p)), and the camera vertex the pixel-area density
ratio J / stopgrad(J). The derivative of one path's estimate is then

    dL/dtheta = sum_k [ beta_k dE_k/dtheta + R_k d(log g_k)/dtheta ] + L d(log J)/dtheta,
    R_k = L - sum_{j <= k} beta_j E_j,

R_k the radiance the path gathers after x_k's next-event estimate (the densities, Russian roulette and MIS weights
detached: an unbiased estimator of the interior term; the boundary terms of visibility are boundary.py's). Every
factor is 1 in value: g_k / stopgrad(g_k) carries the derivative alone. The backward pass estimates each path's L
again (no graph; render/compiled/path_fused.py's compiled loop where it applies), then replays every path with the same
random numbers, step by step, and backpropagates each step's terms before the next: memory does not grow with the
path's depth. The factor of segment k is known at step k + 1, once x_{k+1} is re-evaluated: the replay keeps the
previous vertex (point, normal, view, uv, object) of each path, nothing older.

Random dimensions: the camera's pixel samples use 0 and 1; step k uses DIM_PATH + k (4 + 3 n_lights) + (0, 1, 2:
the BRDF lobe and direction; 3: Russian roulette; 4 + 3 l, 5 + 3 l, 6 + 3 l: the sample of light l).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...vecmath import dot, normalize
from ..boundary.secondary_edges import STREAM_SECONDARY, contour_samples
from ..boundary.secondary_shadows import STREAM_SHADOW_SEEN, shadow_samples
from ..interaction import surface
from ..sampling import bsdf, uniform
from ..world import World, trace
from .direct import area_ray, shadow_ray, visible

DIM_PATH = 4
STREAM_PAST = 0x5EED0007  # the paths continued past a contour seen from a path vertex
RR_MAX_SURVIVAL = 0.95


@dataclass(frozen=True)
class PathSettings:
    """max_depth: longest path in segments, camera ray included (>= 1); rr_depth: Russian roulette from this
    many segments on (>= 1)."""

    max_depth: int = 6
    rr_depth: int = 5


@dataclass
class Adjoint:
    """What the replay of a chunk needs: each path's estimate L [N, 3] (a pass without a graph), dLoss/dL [N, 3]
    (the image's gradient at the path's pixel over spp), and `accumulate(loss)`, which backpropagates one step's
    scalar loss into the parameters' gradients. With `contours`, each step's loss also carries the boundary term
    of the contours seen from the path's vertices (render/boundary/secondary_edges.py)."""

    L: torch.Tensor
    g: torch.Tensor
    accumulate: object
    contours: bool = False  # add the indirect visibility term (render/boundary/secondary_edges.py) at every vertex


def power_heuristic(p_a: torch.Tensor, p_b: torch.Tensor) -> torch.Tensor:
    """Veach's power heuristic (beta = 2): the weight p_a^2 / (p_a^2 + p_b^2) of the strategy that drew the sample."""
    a2 = p_a * p_a
    return a2 / (a2 + p_b * p_b).clamp_min(1e-30)


def _ratio(f: torch.Tensor) -> torch.Tensor:
    """f / stop_grad(f), 0 where f is 0: its derivative is (df/dtheta) / f."""
    fd = f.detach()
    nz = fd > 0
    return torch.where(nz, f / torch.where(nz, fd, torch.ones_like(fd)), torch.zeros_like(f))


def _segment_ratio(world: World, prev: tuple, x_prev: torch.Tensor, S_of: dict, d: torch.Tensor, n: int
                   ) -> torch.Tensor:
    """g_{k-1} / stopgrad(g_{k-1}) [n, 3] of the alive paths' last segment (module docstring): prev = (object
    [n], uv [n, 2], n_s [n, 3], wo [n, 3]) of the vertex x_{k-1} at x_prev [n, 3], S_of = {object: (rows,
    Surface)} of the hits x_k (attached to their triangles, or as found: then wi_k is d), d [n, 3] the sampled
    directions (kept where the ray escaped)."""
    j_prev, uv_prev, ns_prev, wo_prev = prev
    wi, G = d, torch.ones(n)
    for idx, S in S_of.values():
        if S.area is None:  # the hits as found: g_k's derivative is f_k's alone
            continue
        v = S.x - x_prev[idx]
        r2 = dot(v, v).clamp_min(1e-30)
        w = v / torch.sqrt(r2)[:, None]
        wi = wi.index_copy(0, idx, w)
        G = G.index_copy(0, idx, dot(S.ng, w).abs() * S.area / r2)
    g = torch.zeros(n, 3)
    for j in torch.unique(j_prev).tolist():
        rows = (j_prev == j).nonzero()[:, 0]
        material = world.objects[j].source.material
        mp = {name: world.material_params[j][name] for name in material.parameters()}
        uv = None if world.objects[j].mesh.uv is None else uv_prev[rows]
        g = g.index_copy(0, rows, material.eval(uv, ns_prev[rows], wi[rows], wo_prev[rows], mp).to(g.dtype))
    return _ratio(g * G[:, None])


def trace_paths(world: World, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, counter: torch.Tensor, seed: int,
                settings: PathSettings, adjoint: Adjoint | None = None, graph: bool = False,
                first_hits: tuple[torch.Tensor, ...] | None = None, above: torch.Tensor | None = None,
                attached: bool = True, first_area_emission: bool = True):
    """Radiance [N, 3] along camera rays (o, d) [N, 3] of views b [N], the paths' random numbers keyed by
    (seed, counter [N], dimension). Returns (L, first, surfaces): first = (object [N] int8, primitive [N] int32,
    an empty visibility record) of the camera rays' hits, surfaces = {object: (indices, Surface)} of those hits
    (for AOVs). With `adjoint`, replays the paths and backpropagates every step (see the module docstring). With
    `graph`, L keeps the autograd graph of the whole walk instead (plain autodiff of the same estimate, whose
    memory grows with the path length: the reference PRB is tested against). `first_hits`: the camera rays'
    nearest hits (s, obj, prim, b12), if known; `above` [N] bool: the side of the first hits' shading normals
    the rays are taken to come from (interaction.surface; the two sides of a shading horizon). `attached`: a
    replay re-evaluates the vertices in the material form (False: the hits as found, for material and light
    parameters alone, whose gradient is the same). `first_area_emission`: False leaves out the area lights seen
    along the first rays (the radiance past a contour at a camera hit, whose direct part the soft shadows' term
    of shadow_edges.py carries)."""
    N = o.shape[0]
    replay = adjoint is not None or graph
    attached = attached and replay and torch.is_grad_enabled()  # the material form (module docstring)
    env = next(((params, src) for kind, params, src in world.lights if kind == "environment"), None)
    sampler = world.environment_sampler()
    L = torch.zeros(N, 3)
    collected = torch.zeros(N, 3) if adjoint is not None else None
    loss = torch.zeros(())

    def gather(rows: torch.Tensor, e: torch.Tensor) -> None:
        """beta_k E_k [n, 3] of the paths `rows`: into L, and for a replay into what they have collected and into
        this step's loss (its beta_k dE_k/dtheta term)."""
        nonlocal L, loss
        L = L.index_add(0, rows, e) if graph else L.index_add_(0, rows, e.detach())
        if adjoint is not None:
            collected.index_add_(0, rows, e.detach())
            loss = loss + (adjoint.g[rows] * e).sum()

    def weigh(rows: torch.Tensor, ratio: torch.Tensor, R: torch.Tensor | None) -> None:
        """A factor of the estimate that is 1 in value, `ratio` [n, 3], on what the alive paths `rows` gather from
        here on (R [n, 3] of it): a replay adds the R_k d(log g_k) term, plain autodiff multiplies beta."""
        nonlocal beta, loss
        if graph:
            beta = beta.index_copy(0, rows, beta[rows] * ratio)
        elif adjoint is not None:
            loss = loss + (adjoint.g[alive[rows]] * R * ratio).sum()

    alive = torch.arange(N)  # the paths still walking, and their views, counters, rays and throughputs:
    ba, ca = b, counter
    beta = torch.ones(N, 3)
    p_prev = None  # BRDF density of each alive path's ray (None: camera rays)
    x_prev, prev = o, None  # each alive path's last vertex (the camera centre first) and its (object, uv, n_s, wo)
    first_obj = torch.full((N,), -1, dtype=torch.int8)
    first_prim = torch.full((N,), -1, dtype=torch.int32)
    surfaces = {}
    dims_per_step = 4 + 3 * len(world.lights)
    light_of = {j: l_idx for l_idx, j in world.emitters.items()}
    for k in range(settings.max_depth):
        s, obj, prim, b12 = trace(world, ba, o, d, barycentrics=True) if k or first_hits is None else first_hits
        if k == 0:
            first_obj[:], first_prim[:] = obj.to(torch.int8), prim.to(torch.int32)
        S_of = {}  # the hits of each object, re-evaluated (attached to their triangles in a replay)
        for j in torch.unique(obj[obj >= 0]).tolist():
            idx = (obj == j).nonzero()[:, 0]
            side = above[idx] if k == 0 and above is not None else None
            S_of[j] = (idx, surface(world, j, ba[idx], o[idx], d[idx], prim[idx],
                                    None if attached else (s[idx], b12[idx]), attached=attached, above=side))
            if k == 0:
                surfaces[j] = (alive[idx], S_of[j][1])
        if replay:  # the factor of the segment that led here: J / stopgrad(J) for camera rays, else g_{k-1}
            if k == 0:
                for idx, S in S_of.values():
                    if attached:
                        weigh(idx, _ratio(S.density)[:, None], None if adjoint is None else adjoint.L[idx])
            else:
                weigh(torch.arange(alive.shape[0]), _segment_ratio(world, prev, x_prev, S_of, d, alive.shape[0]),
                      None if adjoint is None else adjoint.L[alive] - collected[alive])
        miss = (obj < 0).nonzero()[:, 0]
        if env is not None and miss.numel():  # E_k of an escaping ray: the sky, MIS-weighted
            dm = d[miss]
            w = 1.0 if p_prev is None else power_heuristic(p_prev[miss], sampler.pdf(dm))[:, None]
            gather(alive[miss], beta[miss] * w * env[1].eval(dm, env[0]["radiance"]))
        for j, l_idx in light_of.items():  # E_k of a ray that meets an area light: its front's radiance
            if j not in S_of or (k == 0 and not first_area_emission):
                continue
            idx, S = S_of[j]
            w = 1.0
            if p_prev is not None:
                cos_y = dot(S.ng, -d[idx]).detach()  # S.ng faces the ray
                p_light = s[idx] ** 2 / (world.area_sampler(l_idx).area * cos_y.clamp_min(1e-12))
                w = power_heuristic(p_prev[idx], p_light)[:, None]
            gather(alive[idx], beta[idx] * w * world.objects[j].emission * (~S.back)[:, None])
        if k + 2 > settings.max_depth:  # no segment left for a light or a bounce
            if adjoint is not None:
                adjoint.accumulate(loss)
            break
        nxt = []
        for j, (idx, S) in S_of.items():
            if j in light_of:  # a walk ends on a light
                continue
            a, bj, cj = alive[idx], ba[idx], ca[idx]
            dim = DIM_PATH + dims_per_step * k
            material = world.objects[j].source.material
            mp = world.material_params[j]
            mp = {name: mp[name] for name in material.parameters()}
            wo = normalize(x_prev[idx] - S.x) if attached else -d[idx]
            front = torch.ones_like(S.back) if material.two_sided else ~S.back
            nee = torch.zeros(idx.numel(), 3)
            for l_idx, (kind, params, src) in enumerate(world.lights):  # next-event estimation: E_k at x_k
                u = [uniform(seed, cj, dim + 4 + 3 * l_idx + c) for c in range(3)]
                if kind in ("environment", "area"):
                    if kind == "environment":
                        wi, p_light = sampler.sample(*u)
                        dist = torch.full_like(p_light, float("inf"))
                        Le = src.eval(wi, params["radiance"])
                    else:
                        wi, dist, p_light = area_ray(world, l_idx, S, *u)
                        Le = params["radiance"]
                    v = visible(world, bj, S, wi, dist) & (p_light > 0)
                    w = power_heuristic(p_light.detach(), bsdf.pdf(material, S.uv, S.ns, wi, wo, mp))
                    scale = torch.where(v, w / p_light.clamp_min(1e-30), torch.zeros_like(w))[:, None]
                    nee = nee + material.eval(S.uv, S.ns, wi, wo, mp) * Le * scale
                else:
                    wi, Li, dist = shadow_ray(world, S, kind, params)
                    v = visible(world, bj, S, wi, dist)
                    nee = nee + material.eval(S.uv, S.ns, wi, wo, mp) * Li * v[:, None]
            gather(a, beta[idx] * nee * front[:, None])
            if adjoint is not None and adjoint.contours:  # the contours seen from x_k: the indirect visibility term
                rest = PathSettings(settings.max_depth - k - 1, max(1, settings.rr_depth - k - 1))

                def past(bs, os, ds, hits, cs, k=k, rest=rest):
                    return trace_paths(world, bs, os, ds, cs, (seed ^ STREAM_PAST) + k, rest, first_hits=hits,
                                       first_area_emission=k > 0)[0]

                terms = [contour_samples(world, bj, S, wo, material, mp, cj, (seed ^ STREAM_SECONDARY) + k, past)]
                terms += [shadow_samples(world, bj, S, wo, material, mp, cj, (seed ^ STREAM_SHADOW_SEEN) + 64 * k + li,
                                         li)  # the lights' shadows on a later vertex
                          for li, (kind, _, _) in enumerate(world.lights)
                          if kind in ("point", "directional") and k + 3 <= settings.max_depth]
                for rows, coef, motion in terms:  # sum stopgrad(g beta_k coef) motion
                    w_c = (adjoint.g[a[rows]] * beta[idx][rows] * front[rows, None] * coef).sum(-1).detach()
                    loss = loss + (w_c * motion).sum()
            # the next direction w_k ~ p_k, the throughput beta_{k+1} (its derivative: the next step's g_k), RR
            wi, p = bsdf.sample(material, S.uv, S.ns, wo, *(uniform(seed, cj, dim + c) for c in range(3)), mp)
            f = material.eval(S.uv, S.ns, wi, wo, mp).detach()
            beta_next = beta[idx] * f / p.clamp_min(1e-30)[:, None]
            go = front & (p > 0) & (dot(S.ng, wi) > 0) & (beta_next.detach().amax(-1) > 0)
            if k + 1 >= settings.rr_depth:
                q = beta_next.detach().amax(-1).clamp_max(RR_MAX_SURVIVAL)
                go &= uniform(seed, cj, dim + 3) < q
                beta_next = beta_next / q.clamp_min(1e-30)[:, None]
            keep = go.nonzero()[:, 0]
            uv = S.uv if S.uv is not None else torch.zeros(idx.numel(), 2)
            nxt.append((a[keep], bj[keep], cj[keep], (S.x + S.ng * world.ray_eps)[keep].detach(), wi[keep],
                        beta_next[keep], p[keep], S.x[keep], torch.full((keep.numel(),), j), uv[keep],
                        S.ns[keep], wo[keep]))
        if adjoint is not None:
            adjoint.accumulate(loss)
            loss = torch.zeros(())
        if not nxt:
            break
        alive, ba, ca, o, d, beta, p_prev, x_prev, *prev = (torch.cat(parts) for parts in zip(*nxt))
        if alive.numel() == 0:
            break
    return L, (first_obj, first_prim, torch.zeros(N, 0, dtype=torch.bool)), surfaces
