"""Small vector helpers for [..., 3] tensors, written component-wise: on a CPU they run about three times
faster than the generic reduction (a * b).sum(-1) over a size-3 last dimension, and they stay differentiable
in both autodiff modes."""

from __future__ import annotations

import torch


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a . b over the last dimension (size 3) -> [...]."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def length(a: torch.Tensor) -> torch.Tensor:
    """|a| over the last dimension (size 3) -> [...]."""
    return torch.sqrt(dot(a, a))


def normalize(a: torch.Tensor, eps: float = 1e-30) -> torch.Tensor:
    """a / |a| (rows of zero length stay finite)."""
    return a / length(a).clamp_min(eps)[..., None]


def ray_plane(o: torch.Tensor, d: torch.Tensor, p: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Parameter s [...] where the line o + s d meets the plane through p with normal n (any length):
    s = n . (p - o) / n . d (a line parallel to the plane gets a huge s instead of a division by zero).
    The quotient is taken in float64, so that its first and second derivatives (num / den^2 ...) stay finite
    even for a floored denominator (a degenerate triangle's n = 0), where float32 squares underflow to 0/0."""
    den = dot(n, d).double()
    den = torch.where(den.abs() < 1e-30, torch.full_like(den, 1e-30), den)
    return (dot(n, p - o).double() / den).to(o.dtype)
