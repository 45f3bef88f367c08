"""Finite-difference Jacobians from a batch of perturbed renders (Bhaskara et al. 2022).

Least squares over N_s perturbations Δθ_i of the local coordinates, rendered as one batch:

    J = ΔF ΔΘᵀ (ΔΘ ΔΘᵀ)⁻¹,   ΔF = [f_1 − f_0 … f_Ns − f_0] [M, N_s],   ΔΘ = [Δθ_1 … Δθ_Ns] [P, N_s],

the J minimising ‖ΔF − J ΔΘ‖_F, solved here by a Cholesky factorisation of the Gram matrix ΔΘ ΔΘᵀ (after
scaling each DoF by its step size, so rotations in rad and translations in metres are equally conditioned).
Monte Carlo renderers must render the N_s views with the same seed as f_0 (common random numbers), otherwise
ΔF is dominated by noise of order σ_MC / |Δθ|.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch

from ..optim.jacobian_source import JacobianEstimate, JacobianSource, check_f0

if TYPE_CHECKING:
    from ..optim.problem import LeastSquaresProblem

DESIGN_KINDS = ("axes", "symmetric", "random", "custom")


def _check_steps(steps: torch.Tensor, name: str) -> torch.Tensor:
    steps = torch.as_tensor(steps, dtype=torch.float64)
    if steps.dim() != 1 or steps.numel() == 0 or not bool(torch.isfinite(steps).all()) or not bool((steps > 0).all()):
        raise ValueError(f"{name}: expected finite per-DoF step sizes [P] > 0, got {steps.tolist()}")
    return steps


def pose_steps(distance: float, rotation: float = 1e-3, translation_fraction: float = 1e-3) -> torch.Tensor:
    """Per-DoF step sizes [6] for a pose, (rx, ry, rz) = `rotation` rad, (tx, ty, tz) = `translation_fraction`
    × `distance` (the camera-object distance, scene units), float64.

    Steps that move the image by similar amounts keep the regression well balanced (a "random" design mixes
    DoF, so the second-order term of a large step leaks into the columns of a small one): a rotation δr moves
    the points of an object of radius ρ by about ρ δr, a translation δt by δt, so translation_fraction ≈
    ρ · rotation / distance balances them.
    """
    if not distance > 0:
        raise ValueError(f"distance: expected > 0, got {distance}")
    return torch.tensor([rotation] * 3 + [translation_fraction * distance] * 3, dtype=torch.float64)


@dataclass(frozen=True)
class PerturbationDesign:
    """The perturbations ΔΘᵀ [N_s, P] of a least-squares Jacobian.

    magnitudes: per-DoF step sizes m [P] in the units of δ (e.g. 1e-3 rad for rotations and 1e-3 of the
        distance for translations, see `pose_steps`).
    kind: "axes": Δθ_k = m_k e_k (N_s = P, forward differences);
          "symmetric": ±m_k e_k (N_s = 2P; the least-squares J then equals central differences);
          "random": Δθ_i = √P m ⊙ u_i, u_i uniform on the unit sphere S^{P−1} (N_s = num_random ≥ P, default 2P;
          each DoF moves by m_k in the mean square), drawn once from `seed`; forward differences, first-order
          accurate like "axes" but with the DoF mixed (balance the magnitudes, see `pose_steps`);
          "custom": the rows of `deltas` (see `from_deltas`).
    """

    magnitudes: torch.Tensor
    kind: str = "axes"
    num_random: int | None = None
    seed: int = 0
    deltas_given: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.kind not in DESIGN_KINDS:
            raise ValueError(f"kind: expected one of {DESIGN_KINDS}, got {self.kind!r}")
        object.__setattr__(self, "magnitudes", _check_steps(self.magnitudes, "magnitudes"))
        P = self.magnitudes.numel()
        if self.kind == "random" and self.num_random is not None and self.num_random < P:
            raise ValueError(f"num_random: expected >= P = {P} perturbations, got {self.num_random}")
        if self.kind == "custom":
            d = self.deltas_given
            if d is None or d.dim() != 2 or d.shape[1] != P or not bool(torch.isfinite(d).all()):
                raise ValueError(f"deltas: expected finite perturbations [N_s, {P}], got {getattr(d, 'shape', d)}")

    @staticmethod
    def from_deltas(deltas: torch.Tensor) -> PerturbationDesign:
        """A design of given perturbations ΔΘᵀ [N_s, P] (the magnitudes become the per-DoF RMS, floored)."""
        d = torch.as_tensor(deltas, dtype=torch.float64)
        if d.dim() != 2 or d.shape[0] == 0:
            raise ValueError(f"deltas: expected perturbations [N_s, P], got shape {list(d.shape)}")
        rms = d.pow(2).mean(0).sqrt()
        floor = torch.clamp(1e-12 * rms.max(), min=1e-300)
        return PerturbationDesign(rms.clamp_min(floor), kind="custom", deltas_given=d)

    @property
    def num_params(self) -> int:
        return self.magnitudes.numel()

    def deltas(self) -> torch.Tensor:
        """ΔΘᵀ [N_s, P], float64."""
        P, m = self.num_params, self.magnitudes
        if self.kind == "axes":
            return torch.diag(m)
        if self.kind == "symmetric":
            return torch.cat([torch.diag(m), -torch.diag(m)])
        if self.kind == "random":
            g = torch.Generator().manual_seed(self.seed)
            u = torch.randn(self.num_random or 2 * P, P, generator=g, dtype=torch.float64)
            return (P ** 0.5) * m * u / u.norm(dim=1, keepdim=True)
        return self.deltas_given


def least_squares_jacobian(dTheta_T: torch.Tensor, dF_T: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """J = ΔF ΔΘᵀ (ΔΘ ΔΘᵀ)⁻¹ [M, P] from ΔΘᵀ [N_s, P] and ΔFᵀ [N_s, M].

    Solved in the scaled coordinates ΔΘ̃ = ΔΘ / scale (scale [P] > 0): Jᵀ = diag(1/scale) G̃⁻¹ ΔΘ̃ ΔFᵀ with the
    Gram matrix G̃ = ΔΘ̃ ΔΘ̃ᵀ factorised by Cholesky. Raises ValueError("design: ...") when G̃ is rank deficient
    (relative reciprocal condition below 1e-10), i.e. the perturbations do not span all P DoF.
    """
    D = dTheta_T / scale                                  # ΔΘ̃ᵀ [N_s, P]
    G = D.T @ D                                           # ΔΘ̃ ΔΘ̃ᵀ [P, P]
    eig = torch.linalg.eigvalsh(G)
    if not eig[0] > 1e-10 * eig[-1]:
        raise ValueError(f"design: the perturbations do not span all {G.shape[0]} DoF (Gram matrix ΔΘΔΘᵀ is rank "
                         f"deficient, eigenvalues {eig.tolist()})")
    L = torch.linalg.cholesky(G)
    Jt = torch.cholesky_solve(D.T @ dF_T, L)              # G̃⁻¹ ΔΘ̃ ΔFᵀ [P, M]
    return (Jt / scale[:, None]).T


class LeastSquaresJacobian(JacobianSource):
    """J = ΔF ΔΘᵀ (ΔΘ ΔΘᵀ)⁻¹ over the N_s perturbations of `design`, rendered in one `features_at` batch
    (N_s renders per call). Returns J [M, P] in the dtype of f0."""

    def __init__(self, design: PerturbationDesign):
        if not isinstance(design, PerturbationDesign):
            raise ValueError(f"design: expected a PerturbationDesign, got {type(design).__name__}")
        self.design = design
        self._dTheta_T = design.deltas()
        least_squares_jacobian(self._dTheta_T, torch.zeros(len(self._dTheta_T), 1, dtype=torch.float64),
                               design.magnitudes)  # validates the rank once, before anything is rendered

    def __call__(self, problem: LeastSquaresProblem, x: Any, f0: torch.Tensor) -> JacobianEstimate:
        check_f0(f0)
        if self.design.num_params != problem.num_params:
            raise ValueError(f"design: has {self.design.num_params} DoF, the problem {problem.num_params}")
        F = problem.features_at(x, self._dTheta_T.to(f0.dtype))          # f_i [N_s, M]
        dF_T = (F - f0).to(torch.float64)                                 # ΔFᵀ [N_s, M]
        J = least_squares_jacobian(self._dTheta_T, dF_T, self.design.magnitudes)
        return JacobianEstimate(J.to(f0.dtype), renders=len(self._dTheta_T))


class CentralDifferenceJacobian(JacobianSource):
    """J[:, k] = (f(x ⊕ h_k e_k) − f(x ⊕ −h_k e_k)) / 2h_k, the 2P views rendered in one batch (error O(h²)).

    steps: h [P] in the units of δ (e.g. `pose_steps`)."""

    def __init__(self, steps: torch.Tensor):
        self.steps = _check_steps(steps, "steps")

    def __call__(self, problem: LeastSquaresProblem, x: Any, f0: torch.Tensor) -> JacobianEstimate:
        check_f0(f0)
        P = self.steps.numel()
        if P != problem.num_params:
            raise ValueError(f"steps: has {P} DoF, the problem {problem.num_params}")
        H = torch.diag(self.steps)
        F = problem.features_at(x, torch.cat([H, -H]).to(f0.dtype)).to(torch.float64)   # [2P, M]
        J = (F[:P] - F[P:]).T / (2 * self.steps)
        return JacobianEstimate(J.to(f0.dtype), renders=2 * P)
