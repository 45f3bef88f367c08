"""Manifolds the solver steps on: a point x and a local step δ ∈ R^P combine as x' = x ⊕ δ (the retraction).

- Poses (`pose_manifold`): δ = (δω, δt) [6], R ← exp([δω]×) R, t ← t + δt (ir.Pose.retract); with `gibbs=True`
  the rotation increment is the Gibbs vector of the seed paper, R ← R(g = δω) R, which agrees with exp([δω]×)
  to first order (R(g) = I + 2[g]× + O(g²)), so its Jacobian columns are twice those of the exponential map.
- Vectors (`vector_manifold`): x ← x + δ.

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
