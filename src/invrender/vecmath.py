"""Small vector helpers for [..., 3] tensors, written component-wise: on a CPU they run about three times
faster than the generic reduction (a * b).sum(-1) over a size-3 last dimension, and they stay differentiable
in both autodiff modes."""

from __future__ import annotations

import torch

EDGE_ON = 1e-6  # |sin| of the angle under which a face counts as seen edge-on (from a viewer or a light)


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
    s = n . (p - o) / n . d (a line parallel to the plane gets a huge s instead of a division by zero), in the
    dtype of o. Taken in float64 throughout: |p - o| may be many times the plane's own size (a CAD sliver seen
    from 63 m), so float32 rounding of n . (p - o) moves the point by millimetres, and the quotient's first and
    second derivatives (num / den^2 ...) stay finite even for a floored denominator (a degenerate triangle's
    n = 0), where float32 squares underflow to 0/0. Give it a triangle's normal from `triangle_normal`."""
    o64, d64, p64, n64 = o.double(), d.double(), p.double(), n.double()
    den = dot(n64, d64)
    den = torch.where(den.abs() < 1e-30, torch.full_like(den, 1e-30), den)
    return (dot(n64, p64 - o64) / den).to(o.dtype)


def triangle_normal(tri: torch.Tensor) -> torch.Tensor:
    """(v1 - v0) x (v2 - v0) [..., 3] in float64 of triangles tri [..., 3, 3] (not unit): in float32 the cross
    product of a sliver's nearly parallel edges keeps few digits of its direction."""
    t = tri.double()
    return torch.linalg.cross(t[..., 1, :] - t[..., 0, :], t[..., 2, :] - t[..., 0, :])


def positive_part(x: torch.Tensor, band: float = EDGE_ON) -> torch.Tensor:
    """max(x, 0) whose derivative is 1/2 where |x| <= band: at a kink that float rounding puts on either side
    (cos(theta_i) of a face exactly edge-on to a light), the mean of the two one-sided derivatives, which central
    differences measure; 1 above the band, 0 below."""
    slope = torch.where(x > band, 1.0, torch.where(x < -band, 0.0, 0.5)).to(x.dtype).detach()
    return x.clamp_min(0).detach() + slope * (x - x.detach())
