"""One interface for every source of the feature Jacobian J = ∂f(x ⊕ δ)/∂δ at δ = 0, J [M, P].

A source is called once per solver iteration with the problem, the current point x and the features there,
f_0 = f(x) [M], and returns the estimate with the number of images it had to render for it, so that solvers
can compare sources by their rendering cost. The interface lives beside the solver that calls it; the sources
live above it, in jacobian/: finite differences (jacobian/finite_diff.py) render perturbed views, the learned
regressor (jacobian/learned.py) may answer with no render at all, and jacobian/autodiff.py differentiates the
renderer.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import torch

from .problem import LeastSquaresProblem


@dataclass(frozen=True)
class JacobianEstimate:
    """J = ∂f/∂δ [M, P] at the point it was asked for, the images rendered for it, and whether it is a
    prediction (made without evaluating f near x, so a solver should ask again when its step fails)."""

    J: torch.Tensor
    renders: int
    predicted: bool = False


class JacobianSource(ABC):
    """`source(problem, x, f0) -> JacobianEstimate`: J [M, P] of f(x ⊕ δ) at δ = 0, with f0 = f(x) [M]."""

    @abstractmethod
    def __call__(self, problem: LeastSquaresProblem, x: Any, f0: torch.Tensor) -> JacobianEstimate: ...

    def step_result(self, accepted: bool) -> None:
        """Told by the solver after every trial step made with this source's last estimate whether the step
        was accepted, i.e. decreased the cost (stateless sources ignore it)."""
        del accepted


def check_f0(f0: torch.Tensor) -> None:
    """Raise ValueError unless f0 is a vector [M]."""
    if not isinstance(f0, torch.Tensor) or f0.dim() != 1 or f0.numel() == 0:
        raise ValueError(f"f0: expected the features at x, a non-empty tensor [M], got {getattr(f0, 'shape', f0)}")
