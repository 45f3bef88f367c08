"""Manifolds the solver steps on: a point x and a local step δ ∈ R^P combine as x' = x ⊕ δ (the retraction).

- Poses (`pose_manifold`): δ = (δω, δt) [6], R ← exp([δω]×) R, t ← t + δt (ir.Pose.retract); with `gibbs=True`
  the rotation increment is the Gibbs vector of the seed paper, R ← R(g = δω) R, which agrees with exp([δω]×)
  to first order (R(g) = I + 2[g]× + O(g²)), so its Jacobian columns are twice those of the exponential map.
- Vectors (`vector_manifold`): x ← x + δ.
- A pose with the light (`lit_pose_manifold`): x = (pose, sun direction d ∈ S², log exposure log s), δ = (δω, δt,
  δa, δb, δlog s) [9]: the pose as above, d ← cos|δ_d| d + sin|δ_d| δ_d / |δ_d| with δ_d = δa e₁ + δb e₂ in the
  tangent plane of d (the exponential map of S²), log s ← log s + δlog s.

Both retractions are batched: δ [B, P] gives a batch of B points (a batched ir.Pose, or x [B, P]), which is
what `LeastSquaresProblem.features_at` renders in one call.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from ..scene.pose import Pose

POSE_PARAM_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")
LIT_PARAM_NAMES = (*POSE_PARAM_NAMES, "sun_a", "sun_b", "log_exposure")


@dataclass(frozen=True)
class Manifold:
    """A retraction x ⊕ δ with δ ∈ R^P.

    retract: (x, δ [P] or [B, P]) -> x' (one point, or a batch of B points).
    param_names: the P names of the local coordinates (e.g. rx, ry, rz in rad and tx, ty, tz in scene units).
    """

    retract: Callable[[Any, torch.Tensor], Any]
    param_names: tuple[str, ...]

    @property
    def dim(self) -> int:
        """P, the number of local coordinates."""
        return len(self.param_names)


def pose_manifold(gibbs: bool = False) -> Manifold:
    """SE(3) poses as SO(3) × R³, δ = (δω [rad], δt [scene units]) [6]: R ← exp([δω]×) R (Gibbs vector δω with
    `gibbs`), t ← t + δt (Pose.retract). x is an ir.Pose; a batch δ [B, 6] gives a batched ir.Pose."""

    def retract(x: Pose, delta: torch.Tensor) -> Pose:
        if not isinstance(x, Pose):
            raise ValueError(f"x: expected an ir.Pose, got {type(x).__name__}")
        return x.retract(delta.to(x.translation.dtype), gibbs=gibbs)

    return Manifold(retract, POSE_PARAM_NAMES)


def vector_manifold(num_params: int, param_names: Sequence[str] | None = None) -> Manifold:
    """R^P with x ⊕ δ = x + δ; x [P] (a batch δ [B, P] gives x + δ [B, P])."""
    if num_params < 1:
        raise ValueError(f"num_params: expected >= 1, got {num_params}")
    names = tuple(param_names) if param_names is not None else tuple(f"x{i}" for i in range(num_params))
    if len(names) != num_params:
        raise ValueError(f"param_names: expected {num_params} names, got {len(names)}")

    def retract(x: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or x.shape != (num_params,):
            raise ValueError(f"x: expected a tensor [{num_params}], got {getattr(x, 'shape', type(x).__name__)}")
        return x + delta.to(x.dtype)

    return Manifold(retract, names)


def tangent_basis(d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """An orthonormal basis (e₁, e₂) [3] each of the plane ⊥ the unit vector d [3]: e₁ = d × a / |d × a| for the
    coordinate axis a least aligned with d, e₂ = d × e₁ (a pure function of d, so every perturbation of one x
    uses the same axes)."""
    a = torch.zeros_like(d)
    a[int(d.abs().argmin())] = 1
    e1 = torch.linalg.cross(d, a)
    e1 = e1 / e1.norm()
    return e1, torch.linalg.cross(d, e1)


@dataclass(frozen=True)
class LitPose:
    """A pose with the sun and an exposure: pose (an ir.Pose, possibly batched [B]), sun: the unit direction the
    light travels [3] (or [B, 3]), log_exposure: log s of the image scale s (albedo times exposure relative to
    the model's) [] (or [B]). The point of `lit_pose_manifold`."""

    pose: Pose
    sun: torch.Tensor
    log_exposure: torch.Tensor

    @property
    def batch_size(self) -> int | None:
        return self.pose.batch_size


def lit_pose_manifold() -> Manifold:
    """Poses with the sun direction and the exposure (module docstring), δ [9] in rad, scene units, rad, rad and
    log units; x is a LitPose (a batch δ [B, 9] gives a batched LitPose)."""

    def retract(x: LitPose, delta: torch.Tensor) -> LitPose:
        if not isinstance(x, LitPose):
            raise ValueError(f"x: expected an optim.LitPose, got {type(x).__name__}")
        delta = delta.to(torch.float64)
        d = x.sun.detach().to(torch.float64)
        e1, e2 = tangent_basis(d)
        v = delta[..., 6:7] * e1 + delta[..., 7:8] * e2                     # δ_d in the tangent plane [..., 3]
        angle = v.norm(dim=-1, keepdim=True)
        sinc = torch.where(angle > 1e-12, torch.sin(angle) / angle.clamp_min(1e-300), torch.ones_like(angle))
        sun = torch.cos(angle) * d + sinc * v
        dtype = x.pose.translation.dtype
        return LitPose(x.pose.retract(delta[..., :6].to(dtype)), (sun / sun.norm(dim=-1, keepdim=True)).to(dtype),
                       (x.log_exposure.to(torch.float64) + delta[..., 8]).to(dtype))

    return Manifold(retract, LIT_PARAM_NAMES)
