"""Robust losses ρ(r) for iteratively reweighted least squares (IRLS).

The solver minimises F = Σ_i ρ(r_i) and, at each iteration, the quadratic model ½ Σ_i w_i (r_i − J_i δ)² with the
IRLS weights w_i = ρ'(r_i) / r_i. With c = k σ (σ the residual scale, k the tuning constant for 95 % efficiency
on Gaussian noise):

- Huber:  ρ(r) = ½ r² for |r| ≤ c, c|r| − ½ c² beyond;  w = min(1, c / |r|)           (k = 1.345)
- Cauchy: ρ(r) = ½ c² log(1 + (r / c)²);                 w = 1 / (1 + (r / c)²)        (k = 2.3849)
- None:   ρ(r) = ½ r²;                                    w = 1

σ defaults to the normalised median absolute deviation, σ = 1.4826 median|r − median r|.
"""

from __future__ import annotations

import torch

TUNING = {"huber": 1.345, "cauchy": 2.3849}
ROBUST_KINDS = (None, *TUNING)
MAD_TO_SIGMA = 1.4826  # 1 / Φ⁻¹(3/4): MAD of a Gaussian in units of its standard deviation


def mad_scale(r: torch.Tensor) -> torch.Tensor:
    """σ = 1.4826 median|r − median r| of residuals r [M]; floored at 1e-6 max|r| (and 1e-12) so that a residual
    vector with more than half its entries exactly zero still gives a usable scale. Returns a scalar tensor."""
    dev = (r - r.median()).abs()
    floor = torch.clamp(1e-6 * r.abs().max(), min=1e-12)
    return torch.maximum(MAD_TO_SIGMA * dev.median(), floor)


def huber(r: torch.Tensor, c: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber loss with threshold c > 0 (units of r): (ρ(r) [M], w(r) [M])."""
    a = r.abs()
    inside = a <= c
    rho = torch.where(inside, 0.5 * r * r, c * a - 0.5 * c * c)
    w = torch.where(inside, torch.ones_like(r), c / a.clamp_min(1e-30))
    return rho, w


def cauchy(r: torch.Tensor, c: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """Cauchy (Lorentzian) loss with scale c > 0 (units of r): (ρ(r) [M], w(r) [M])."""
    u2 = (r / c) ** 2
    return 0.5 * c * c * torch.log1p(u2), 1.0 / (1.0 + u2)


def robust_loss(kind: str | None, r: torch.Tensor, scale: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(ρ(r) [M], IRLS weights w [M]) of the loss `kind` (None, "huber", "cauchy") for residuals r [M].

    scale: the residual standard deviation σ in units of r (threshold c = k σ); default: `mad_scale(r)`.
    """
    if kind is None:
        return 0.5 * r * r, torch.ones_like(r)
    if kind not in TUNING:
        raise ValueError(f"robust: expected one of {ROBUST_KINDS}, got {kind!r}")
    if scale is not None and not scale > 0:
        raise ValueError(f"robust_scale: expected > 0, got {scale}")
    sigma = mad_scale(r) if scale is None else scale
    c = TUNING[kind] * sigma
    return huber(r, c) if kind == "huber" else cauchy(r, c)
