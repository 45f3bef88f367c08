"""Materials: Lambertian `Diffuse` and GGX `Microfacet`, each value constant or a UV texture [H, W, C].

Both are two-sided by default (like Mitsuba's `twosided`): the shading frame is flipped towards the
viewer; `two_sided=False` makes the back side black.
"""

from __future__ import annotations

import math

import torch

from ..vecmath import dot, normalize, positive_part
from .checks import TensorLike, as_channel, as_rgb

F0_PER_SPECULAR = 0.08  # dielectric F0 = 0.08 specular


def sample_texture(tex: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup with wrap-around of a texture [H, W, C] at uv [N, 2] (u right, v up) -> [N, C].
    Differentiable in the texels and in uv."""
    H, W, C = tex.shape
    x = uv[:, 0] * W - 0.5
    y = (1 - uv[:, 1]) * H - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0i, y0i = x0.long(), y0.long()
    flat = tex.reshape(-1, C)

    def at(yi, xi):
        return flat[(yi % H) * W + (xi % W)]

    return ((1 - fy) * ((1 - fx) * at(y0i, x0i) + fx * at(y0i, x0i + 1))
            + fy * ((1 - fx) * at(y0i + 1, x0i) + fx * at(y0i + 1, x0i + 1)))


def evaluate_value(value: torch.Tensor, uv: torch.Tensor | None, n: int, channels: int = 3) -> torch.Tensor:
    """A material value at n shading points: constants broadcast to [n, C]; textures looked up at uv."""
    if value.dim() == 3:
        if uv is None:
            raise ValueError("material: a texture needs a mesh with uv coordinates")
        out = sample_texture(value, uv)
        return out.expand(n, channels) if out.shape[1] == 1 else out
    return value.reshape(1, -1).expand(n, -1) if value.numel() == channels else value.reshape(1, 1).expand(n, channels)


def ggx_D(cos_h: torch.Tensor, a2: torch.Tensor) -> torch.Tensor:
    """GGX normal distribution D(h) = a^2 / (pi ((n.h)^2 (a^2 - 1) + 1)^2) for cos_h = n.h, a2 = alpha^2."""
    return a2 / (math.pi * (cos_h * cos_h * (a2 - 1) + 1) ** 2)


def smith_g1(c: torch.Tensor, a2: torch.Tensor) -> torch.Tensor:
    """Smith's masking G1(v) = 2 cos / (cos + sqrt(a^2 + (1 - a^2) cos^2)) of GGX, for c = n.v > 0."""
    return 2 * c / (c + torch.sqrt(a2 + (1 - a2) * c * c))


class Diffuse:
    """Lambertian BRDF f = albedo / pi. albedo: number, RGB [3] or texture [H, W, 1|3], in [0, 1]."""

    def __init__(self, albedo: TensorLike = 0.5, two_sided: bool = True):
        self.albedo = as_rgb(albedo, "albedo")
        if bool((self.albedo.detach() > 1).any()):
            raise ValueError("albedo: expected reflectances in [0, 1] (energy conservation), got values above 1")
        self.two_sided = bool(two_sided)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"albedo": self.albedo}

    def albedo_at(self, uv: torch.Tensor | None, n: int, params: dict | None = None) -> torch.Tensor:
        return evaluate_value((params or self.parameters())["albedo"], uv, n)

    def eval(self, uv, n_s: torch.Tensor, wi: torch.Tensor, wo: torch.Tensor, params: dict | None = None
             ) -> torch.Tensor:
        """f(wi, wo) cos(theta_i) for unit shading normal n_s [N, 3], light direction wi, view direction wo
        (both pointing away from the surface) -> [N, 3]. params: tensors replacing parameters() (the renderer's
        replay passes fresh leaves)."""
        cos_i = positive_part(dot(n_s, wi)[:, None])  # a face edge-on to the light: half the slope
        return self.albedo_at(uv, n_s.shape[0], params) * (cos_i / math.pi)


class Microfacet:
    """GGX microfacet BRDF with a Lambertian base (a metallic-roughness model).

    base_color [3] or texture [H, W, 1|3] in [0, 1]; roughness (alpha = roughness^2) in (0, 1], metallic in [0, 1]
    and specular in [0, 12.5] (F0 = 0.08 * specular <= 1 for dielectrics), each a number or a texture [H, W, 1].
    f = (1 - metallic)(1 - F) base/pi + D G F / (4 cos_i cos_o),
    D the GGX normal distribution, G the separable Smith term, F Schlick's approximation.
    """

    def __init__(self, base_color: TensorLike = 0.5, roughness: TensorLike = 0.5, metallic: TensorLike = 0.0,
                 specular: TensorLike = 0.5, two_sided: bool = True):
        self.base_color = as_rgb(base_color, "base_color")
        if bool((self.base_color.detach() > 1).any()):
            raise ValueError("base_color: expected reflectances in [0, 1], got values above 1")
        self.roughness = as_channel(roughness, "roughness", 0.0, 1.0, low_open=True)
        self.metallic = as_channel(metallic, "metallic", 0.0, 1.0)
        self.specular = as_channel(specular, "specular", 0.0, 1.0 / F0_PER_SPECULAR)  # F0 <= 1
        self.two_sided = bool(two_sided)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"base_color": self.base_color, "roughness": self.roughness, "metallic": self.metallic,
                "specular": self.specular}

    def albedo_at(self, uv: torch.Tensor | None, n: int, params: dict | None = None) -> torch.Tensor:
        return evaluate_value((params or self.parameters())["base_color"], uv, n)

    def values(self, uv: torch.Tensor | None, n: int, params: dict | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """At n shading points: base colour [n, 3], GGX alpha = roughness^2 (floored at 1e-4), metallic and
        specular [n, 1]."""
        p = params or self.parameters()
        rough = evaluate_value(p["roughness"], uv, n, 1)
        return (self.albedo_at(uv, n, p), (rough * rough).clamp_min(1e-4), evaluate_value(p["metallic"], uv, n, 1),
                evaluate_value(p["specular"], uv, n, 1))

    def eval(self, uv, n_s: torch.Tensor, wi: torch.Tensor, wo: torch.Tensor, params: dict | None = None
             ) -> torch.Tensor:
        """f(wi, wo) cos(theta_i) -> [N, 3]; see Diffuse.eval."""
        base, a, metal, spec = self.values(uv, n_s.shape[0], params)
        cos_i = dot(n_s, wi)[:, None]
        cos_o = dot(n_s, wo)[:, None]
        valid = (cos_i > 0) & (cos_o > 0)
        ci, co = cos_i.clamp_min(1e-6), cos_o.clamp_min(1e-6)
        h = wi + wo
        h = normalize(h, 1e-12)
        cos_h = dot(n_s, h)[:, None].clamp_min(0)
        a2 = a * a
        F0 = (F0_PER_SPECULAR * spec) * (1 - metal) + base * metal
        F = F0 + (1 - F0) * (1 - dot(wo, h)[:, None].clamp(0, 1)) ** 5
        specular = ggx_D(cos_h, a2) * smith_g1(ci, a2) * smith_g1(co, a2) * F / (4 * ci * co)
        diffuse = (1 - metal) * (1 - F) * base / math.pi
        return torch.where(valid, (diffuse + specular) * ci, torch.zeros_like(base))
