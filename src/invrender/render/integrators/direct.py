"""Direct illumination at camera-ray hits: L(x, wo) = sum over lights of f(wi, wo) cos(theta_i) L_i V(x, wi).

Point light: L_i = I / |p - x|^2, wi = (p - x)/|p - x|. Directional: L_i = E, wi = -direction.
Environment: one cosine-weighted direction per sample, estimator f cos / pdf * L_env(wi) V (pdf = cos / pi).
Area light: one point y per sample, uniform over its area (render/emitters.AreaSampler), estimator
f cos L_e V / p(wi) with p(wi) = |y - x|^2 / (A cos(theta_y)); the light's own faces show L_e from the front.
Visibility V is a query (no gradient); its derivative is the boundary term (boundary.py).
"""

from __future__ import annotations

import math

import torch

from ...vecmath import EDGE_ON, dot, normalize
from ..interaction import Surface, surface
from ..sampling import frame, square_to_cosine_hemisphere, uniform
from ..world import World, occluded

DIM_ENV = 2  # random dimensions 2, 3: the environment direction
DIM_AREA = 4  # random dimensions 4 + 3 l, 5 + 3 l, 6 + 3 l: the point on area light l


def shadow_ray(world: World, S: Surface, kind: str, params: dict[str, torch.Tensor]
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Direction to the light wi [N, 3] (unit), incident radiance scale L_i [N, 3 or 1], distance [N]. A point
    light with a "normal" emits I cos(theta_y) into the half-space that normal faces (a point of an area light)."""
    if kind == "point":
        wi = params["position"] - S.x
        r2 = dot(wi, wi)[:, None]
        r = torch.sqrt(r2)
        Li = params["intensity"] / r2
        if "normal" in params:  # a point of an area light (shadow_edges.area_shadow_boundary): I cos(theta_y)
            Li = Li * (-dot(params["normal"], wi) / r[:, 0]).clamp_min(0)[:, None]
        return wi / r, Li, r[:, 0]
    direction = params["direction"]
    wi = (-direction / direction.norm()).expand_as(S.x)
    return wi, params["irradiance"].expand_as(S.x), torch.full_like(S.x[:, 0], float("inf"))


def area_ray(world: World, l_idx: int, S: Surface, u0: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Towards a point y drawn on area light l_idx from random numbers u0, u1, u2 [N]: the direction wi [N, 3],
    the distance [N] and the solid-angle density p(wi) = p_A |y - x|^2 / cos(theta_y) [N] (0 where x lies on
    the light's dark side), differentiable in the shading points x (the area form of the integrand)."""
    y, n_y, p_A = world.area_sampler(l_idx).sample(u0, u1, u2)
    v = y - S.x
    dist = torch.sqrt(dot(v, v)).clamp_min(1e-12)
    wi = v / dist[:, None]
    cos_y = -dot(n_y, wi)
    p = torch.where(cos_y > 0, p_A * dist * dist / cos_y.clamp_min(1e-12), torch.zeros_like(dist))
    return wi, dist, p


def visible(world: World, b: torch.Tensor, S: Surface, wi: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """V(x, wi) [N] bool for shadow rays leaving x itself, past the faces whose plane passes through x
    (world.occluded's `from_surface`); False without a ray where wi lies below the shading horizon (n_s . wi <
    -EDGE_ON), where f cos+ is 0 whatever V is. A light in x's plane (|n_g . wi| <= EDGE_ON: a kink, where the
    derivative is half the lit side's, Diffuse.eval) is seen as on the lit side: the ray leaves half ray_eps
    above the plane, on the shading normal's side, and passes over the face's far edge."""
    with torch.no_grad():
        ng, ns, w = S.ng.detach(), S.ns.detach(), wi.detach()
        in_plane = dot(ng, w).abs() <= EDGE_ON
        up = torch.where(dot(ng, ns) >= 0, 0.5, -0.5) * world.ray_eps * in_plane
        origin = S.x.detach() + up[:, None] * ng
        s_max = torch.where(torch.isfinite(dist), dist.detach() - 2 * world.ray_eps, torch.full_like(dist, 1e30))
        above = dot(ns, w) >= -EDGE_ON
        if bool(above.all()):
            return ~occluded(world, b, origin, w, s_max, from_surface=True)
        v = torch.zeros_like(above)
        v[above] = ~occluded(world, b[above], origin[above], w[above], s_max[above], from_surface=True)
        return v


def shade(world: World, j: int, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, prim: torch.Tensor,
          counter: torch.Tensor, seed: int, vis: torch.Tensor | None = None,
          hit: tuple[torch.Tensor, torch.Tensor] | None = None, attached: bool = False,
          above: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, Surface]:
    """Radiance [N, 3] leaving the hits of object j towards the camera, the visibility bits [N, L] it used
    (queried when `vis` is None, replayed otherwise) and the surface interaction (re-evaluated, or the ray
    query's `hit` as in `surface`). `attached`: the hits re-evaluated in the material form (interaction.py),
    seen from the camera centres o, the radiance weighted by J / stopgrad(J) of the pixel-area density. `above`:
    the side of the shading normal the camera is taken to be on (`surface`)."""
    S = surface(world, j, b, o, d, prim, hit, attached, above)
    obj = world.objects[j].source
    material = obj.material
    mparams = {k: world.material_params[j][k] for k in material.parameters()}
    wo = normalize(o - S.x) if attached else -d
    L = torch.zeros_like(S.x)
    bits = []
    for l_idx, (kind, params, src) in enumerate(world.lights):
        if kind == "environment":
            u1 = uniform(seed, counter, DIM_ENV)
            u2 = uniform(seed, counter, DIM_ENV + 1)
            local = square_to_cosine_hemisphere(u1, u2)
            ts, tt = frame(S.ns)
            wi = ts * local[:, :1] + tt * local[:, 1:2] + S.ns * local[:, 2:]
            v = visible(world, b, S, wi, torch.full_like(u1, float("inf"))) if vis is None else vis[:, l_idx]
            pdf = local[:, 2:].clamp_min(1e-6) / math.pi
            Li = src.eval(wi, params["radiance"])
            L = L + material.eval(S.uv, S.ns, wi, wo, mparams) / pdf * Li * v[:, None]
        elif kind == "area":
            wi, dist, p = area_ray(world, l_idx, S, *(uniform(seed, counter, DIM_AREA + 3 * l_idx + c)
                                                      for c in range(3)))
            v = visible(world, b, S, wi, dist) & (p > 0) if vis is None else vis[:, l_idx]
            scale = torch.where(v, 1 / p.clamp_min(1e-30), torch.zeros_like(p))[:, None]
            L = L + material.eval(S.uv, S.ns, wi, wo, mparams) * params["radiance"] * scale
        else:
            wi, Li, dist = shadow_ray(world, S, kind, params)
            v = visible(world, b, S, wi, dist) if vis is None else vis[:, l_idx]
            L = L + material.eval(S.uv, S.ns, wi, wo, mparams) * Li * v[:, None]
        bits.append(v)
    if not material.two_sided:
        L = torch.where(S.back[:, None], torch.zeros_like(L), L)
    emission = world.objects[j].emission
    if emission is not None:  # an area light's face, seen from the front
        L = L + emission * (~S.back)[:, None]
    if S.density is not None:  # attached: the sample's weight J / stopgrad(J)
        L = L * (S.density / S.density.detach().clamp_min(1e-30))[:, None]
    vis_out = torch.stack(bits, -1) if bits else torch.zeros(S.x.shape[0], 0, dtype=torch.bool)
    return L, vis_out, S


def background(world: World, d: torch.Tensor) -> torch.Tensor:
    """Radiance of camera rays that miss everything [N, 3]: the environment, or black."""
    for kind, params, src in world.lights:
        if kind == "environment":
            return src.eval(d, params["radiance"])
    return torch.zeros_like(d)
