"""Sampling the materials' BRDFs (scene/material.py holds their values f cos): directions wi and their solid-angle
densities p(wi), for the path tracer's continuation rays and for multiple importance sampling.

Diffuse: cosine-weighted hemisphere about the shading normal, p = cos(theta_i) / pi.
Microfacet: a mixture of the Lambertian base (cosine) and the GGX lobe sampled through its visible normals
(Heitz 2018, "Sampling the GGX Distribution of Visible Normals"): h ~ D_wo(h) = G1(wo) max(0, wo.h) D(h) / cos_o,
wi = reflect(wo, h), so p_spec(wi) = D_wo(h) / (4 wo.h) = G1(wo) D(h) / (4 cos_o). The specular share of the
mixture follows the two lobes' albedos at wo (Schlick's F against the diffuse weight), held in [0.1, 0.9] so that
both lobes cover the hemisphere.
"""

from __future__ import annotations

import math

import torch

from ...scene.material import F0_PER_SPECULAR, Diffuse, Microfacet, ggx_D, smith_g1
from ...vecmath import dot, normalize
from . import frame, square_to_cosine_hemisphere

SPECULAR_SHARE = (0.1, 0.9)  # bounds of the probability of sampling the GGX lobe


def _to_world(n: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    s, t = frame(n)
    return s * local[:, :1] + t * local[:, 1:2] + n * local[:, 2:]


def _specular_share(material: Microfacet, uv, n_s: torch.Tensor, wo: torch.Tensor, params: dict) -> torch.Tensor:
    """Probability [N] of sampling the GGX lobe: its Fresnel weight at wo against the Lambertian base's."""
    base, _, metal, spec = material.values(uv, n_s.shape[0], params)
    F0 = (F0_PER_SPECULAR * spec) * (1 - metal) + base * metal
    F = F0 + (1 - F0) * (1 - dot(n_s, wo)[:, None].clamp(0, 1)) ** 5
    w_spec = F.mean(-1)
    w_diff = ((1 - metal) * (1 - F) * base).mean(-1)
    return (w_spec / (w_spec + w_diff).clamp_min(1e-12)).clamp(*SPECULAR_SHARE)


def _ggx_visible_normal(wo_local: torch.Tensor, alpha: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor
                        ) -> torch.Tensor:
    """A microfacet normal [N, 3] (local frame, z = n) drawn from GGX's distribution of normals visible from
    wo_local [N, 3] (z > 0), isotropic alpha [N, 1] (Heitz 2018, algorithm 1)."""
    v = normalize(torch.cat([alpha * wo_local[:, :2], wo_local[:, 2:]], -1))  # the view in the hemisphere config.
    len2 = v[:, 0] ** 2 + v[:, 1] ** 2
    inv = torch.rsqrt(len2.clamp_min(1e-30))
    t1 = torch.where((len2 > 0)[:, None], torch.stack([-v[:, 1] * inv, v[:, 0] * inv, torch.zeros_like(inv)], -1),
                     torch.tensor([1.0, 0.0, 0.0]).expand_as(v))
    t2 = torch.linalg.cross(v, t1)
    r = torch.sqrt(u1)
    phi = 2 * math.pi * u2
    p1, p2 = r * torch.cos(phi), r * torch.sin(phi)
    s = 0.5 * (1 + v[:, 2])
    p2 = (1 - s) * torch.sqrt((1 - p1 * p1).clamp_min(0)) + s * p2
    nh = (p1[:, None] * t1 + p2[:, None] * t2
          + torch.sqrt((1 - p1 * p1 - p2 * p2).clamp_min(0))[:, None] * v)
    return normalize(torch.cat([alpha * nh[:, :2], nh[:, 2:].clamp_min(0)], -1))


def pdf(material, uv, n_s: torch.Tensor, wi: torch.Tensor, wo: torch.Tensor, params: dict) -> torch.Tensor:
    """Solid-angle density p(wi) [N] with which `sample` draws wi [N, 3] at view direction wo (no gradient)."""
    with torch.no_grad():
        cos_i = dot(n_s, wi)
        p_diffuse = cos_i.clamp_min(0) / math.pi
        if isinstance(material, Diffuse):
            return p_diffuse
        _, alpha, _, _ = material.values(uv, n_s.shape[0], params)
        a2 = (alpha * alpha)[:, 0]
        cos_o = dot(n_s, wo).clamp_min(1e-6)
        h = normalize(wi + wo, 1e-12)
        p_spec = ggx_D(dot(n_s, h).clamp_min(0), a2) * smith_g1(cos_o, a2) / (4 * cos_o)
        k = _specular_share(material, uv, n_s, wo, params)
        return torch.where(cos_i > 0, k * p_spec + (1 - k) * p_diffuse, torch.zeros_like(cos_i))


def sample(material, uv, n_s: torch.Tensor, wo: torch.Tensor, u_lobe: torch.Tensor, u1: torch.Tensor,
           u2: torch.Tensor, params: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw wi [N, 3] (world, unit) at shading normals n_s [N, 3] and view directions wo [N, 3] from random
    numbers u_lobe, u1, u2 [N] in [0, 1) -> (wi, p(wi) [N]); no gradient (the estimator f cos / p replays wi as a
    fixed direction). p is 0 where wi falls below the shading horizon (the path ends there)."""
    with torch.no_grad():
        diffuse_dir = _to_world(n_s, square_to_cosine_hemisphere(u1, u2))
        if isinstance(material, Diffuse):
            return diffuse_dir, dot(n_s, diffuse_dir).clamp_min(0) / math.pi
        if not isinstance(material, Microfacet):
            raise TypeError(f"material: no sampling routine for {type(material).__name__}")
        s, t = frame(n_s)
        wo_local = torch.stack([dot(wo, s), dot(wo, t), dot(wo, n_s).clamp_min(1e-6)], -1)
        _, alpha, _, _ = material.values(uv, n_s.shape[0], params)
        h_local = _ggx_visible_normal(wo_local, alpha, u1, u2)
        h = _to_world(n_s, h_local)
        specular_dir = 2 * dot(wo, h)[:, None] * h - wo
        k = _specular_share(material, uv, n_s, wo, params)
        wi = torch.where((u_lobe < k)[:, None], specular_dir, diffuse_dir)
        return wi, pdf(material, uv, n_s, wi, wo, params)
