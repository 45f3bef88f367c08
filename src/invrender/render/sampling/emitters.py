"""Sampling directions towards an environment light, for next-event estimation with multiple importance sampling.

A constant sky is sampled uniformly over the sphere, p = 1 / (4 pi). An equirectangular map (scene/light.py's
layout: u = phi / 2 pi, v = theta / pi, theta from +y, phi = atan2(d_x, -d_z)) is sampled by luminance: its
(H - 1) x W cells between rows and between columns are drawn with probability P_c proportional to the largest
luminance the bilinear lookup can return in them (the 2 x 3 texels it reads) times their solid angle
Omega_c = (2 pi / W)(cos theta_0 - cos theta_1), then a direction uniformly in the cell's solid angle:
p(w) = P_c / Omega_c. Every direction with non-zero radiance has p > 0, so the estimator is unbiased.
"""

from __future__ import annotations

import math

import torch

from ...scene.light import EnvironmentLight

LUMINANCE = (0.2126, 0.7152, 0.0722)  # Rec. 709 / sRGB weights


class EnvironmentSampler:
    """Importance sampling of an EnvironmentLight's radiance (its current values, no gradient)."""

    def __init__(self, light: EnvironmentLight, radiance: torch.Tensor):
        L = radiance.detach()
        self.light = light
        self.cells = None
        if L.dim() != 3 or L.shape[0] < 2:
            return
        H, W, _ = L.shape
        lum = (L.reshape(-1, L.shape[-1]) @ torch.tensor(LUMINANCE[:L.shape[-1]]).reshape(-1, 1)).reshape(H, W)
        lum = torch.maximum(lum[:-1], lum[1:])  # the two rows about each cell
        lum = torch.maximum(torch.maximum(lum, lum.roll(1, 1)), lum.roll(-1, 1))  # and the columns beside it
        cos_theta = torch.cos(torch.arange(H, dtype=torch.float64) * (math.pi / (H - 1)))
        omega = ((cos_theta[:-1] - cos_theta[1:]) * (2 * math.pi / W))[:, None].expand(H - 1, W)
        weight = lum.double().clamp_min(0) * omega
        if float(weight.sum()) <= 0:
            return
        self.H, self.W = H, W
        self.cos_theta = cos_theta
        self.cells = (weight / weight.sum()).reshape(-1)
        self.cdf = torch.cumsum(self.cells, 0)
        self.density = (self.cells / omega.reshape(-1)).float()  # P_c / Omega_c

    def sample(self, u0: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Directions w [N, 3] (world, unit, towards the sky) from random numbers u0, u1, u2 [N] -> (w, p(w) [N])."""
        if self.cells is None:
            z = 1 - 2 * u1
            r = torch.sqrt((1 - z * z).clamp_min(0))
            phi = 2 * math.pi * u2
            w = torch.stack([r * torch.cos(phi), z, r * torch.sin(phi)], -1)
            return w, torch.full_like(u1, 1 / (4 * math.pi))
        c = torch.searchsorted(self.cdf, u0.double().clamp_max(float(self.cdf[-1]) * (1 - 1e-12)), right=True)
        c = c.clamp_max(self.cells.numel() - 1)
        row, col = c // self.W, c % self.W
        ct0, ct1 = self.cos_theta[row], self.cos_theta[row + 1]
        cos_t = (ct0 + (ct1 - ct0) * u1.double()).float()
        phi = (col.double() + u2.double()).float() * (2 * math.pi / self.W)
        sin_t = torch.sqrt((1 - cos_t * cos_t).clamp_min(0))
        w = torch.stack([sin_t * torch.sin(phi), cos_t, -sin_t * torch.cos(phi)], -1)
        return w, self.density[c]

    def pdf(self, w: torch.Tensor) -> torch.Tensor:
        """Solid-angle density p(w) [N] of `sample` for unit directions w [N, 3]."""
        if self.cells is None:
            return torch.full_like(w[:, 0], 1 / (4 * math.pi))
        u = torch.remainder(torch.atan2(w[:, 0], -w[:, 2]) / (2 * math.pi), 1.0)
        v = torch.acos(w[:, 1].clamp(-1, 1)) / math.pi
        col = (u * self.W).long().clamp(0, self.W - 1)
        row = (v * (self.H - 1)).long().clamp(0, self.H - 2)
        return self.density[row * self.W + col]


class AreaSampler:
    """Points on an area light, uniformly by area: a face drawn with probability A_f / A, a point uniformly in
    it (u, v -> barycentrics (1 - sqrt u, sqrt u (1 - v), sqrt u v)). Density p_A = 1 / A over the surface;
    seen from x, p(w) = p_A |y - x|^2 / cos(theta_y) in solid angle (cos(theta_y) = n_y . (x - y) / |x - y|,
    n_y the face's unit winding normal, the side that emits). No gradient: the replays take the same points."""

    def __init__(self, triangles: torch.Tensor):
        tri = triangles.detach().double()  # [F, 3, 3] world
        cross = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = cross.norm(dim=-1)
        self.triangles = tri
        self.normals = (cross / area.clamp_min(1e-300)[:, None]).float()
        self.area = float(area.sum() / 2)
        self.cdf = torch.cumsum(area / area.sum(), 0)

    def sample(self, u0: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, float]:
        """Points y [N, 3] and their faces' unit normals [N, 3] from random numbers [N] -> (y, n_y, p_A = 1/A)."""
        f = torch.searchsorted(self.cdf, u0.double().clamp_max(float(self.cdf[-1]) * (1 - 1e-12)), right=True)
        f = f.clamp_max(self.cdf.numel() - 1)
        r = torch.sqrt(u1.double())
        w = torch.stack([1 - r, r * (1 - u2.double()), r * u2.double()], -1)
        y = (self.triangles[f] * w[..., None]).sum(1)
        return y.float(), self.normals[f], 1.0 / self.area
