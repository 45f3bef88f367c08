"""Levenberg-Marquardt and Gauss-Newton on a manifold, with any Jacobian source (Madsen, Nielsen, Tingleff 2004).

At the estimate x, with r = f_ref − f(x) [M], W = diag(w) the per-residual (and IRLS) weights and
J = ∂f(x ⊕ δ)/∂δ [M, P] from the Jacobian source, the step solves

    (JᵀWJ + λ diag(JᵀWJ)) Δθ = JᵀW r                           (Gauss-Newton: λ = 0, step α Δθ)

and the trial point is x ⊕ Δθ. The cost F(x) = Σ w_i ρ(r_i) (ρ = ½ r² without a robust loss) is compared with
the decrease of the quadratic model L(Δθ) = ½ Σ w_i (r_i − J_i Δθ)² through the gain ratio

    ϱ = (F(x) − F(x ⊕ Δθ)) / (L(0) − L(Δθ)),   L(0) − L(Δθ) = Δθᵀ JᵀWr − ½ Δθᵀ JᵀWJ Δθ.

ϱ > 0: accept, λ ← λ max(1/3, 1 − (2ϱ − 1)³), ν ← 2; otherwise reject, λ ← λν, ν ← 2ν (Gauss-Newton: α ← α/2,
backtracking). Stop when ‖Δθ‖ < ε (converged); at the noise floor of a Monte Carlo renderer (converged):
after `stall_steps` trial steps in a row, accepted or not, made with a measured (not a learned) Jacobian,
whose predicted decrease L(0) − L(Δθ) is below `stall_fraction` of F, i.e. the model says x is the minimum of
a non-zero residual (the noise of the renders); after `max_iters` trial steps; or on divergence (a non-finite
cost or Jacobian, `max_rejections` rejections in a row, an exception from the features), returning the best x.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from tqdm.auto import tqdm

from .jacobian_source import JacobianEstimate, JacobianSource
from .problem import LeastSquaresProblem
from .robust import ROBUST_KINDS, mad_scale, robust_loss

METHODS = ("lm", "gauss_newton")


@dataclass
class SolveResult:
    """x: the best estimate (the last accepted point); converged: ‖Δθ‖ < ε was reached; iterations: trial steps
    made; renders: views rendered through the problem (problem.renders); jacobian_renders: the renders the
    Jacobian estimates reported (finite differences: their perturbed views, part of `renders`; the exact
    Jacobian: its derivative renders, made outside the problem and not part of it); message: why it stopped;
    history: one dict per iteration
    (iteration 0 = the start) with iteration, cost (F at the current x), trial_cost, lambda, step_scale,
    step_norm, accepted, gain_ratio, predicted_decrease (L(0) − L(Δθ)), renders (cumulative), seconds
    (cumulative wall time) and the error_fn fields."""

    x: Any
    converged: bool
    iterations: int
    renders: int
    history: list[dict] = field(default_factory=list)
    message: str = ""
    jacobian_renders: int = 0


class _Diverged(Exception):
    """Raised internally to stop the solver with converged=False."""


def _guard(what: str, fn: Callable, *args: Any) -> Any:
    """Call user code (features, Jacobian source), turning any exception into a divergence."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - a failing renderer or feature extractor ends the solve, never raises
        raise _Diverged(f"{what} failed: {type(exc).__name__}: {exc}") from exc


@dataclass
class _Linearisation:
    """Everything the solver holds at the current x: features f, residual r, weights w_p (problem) and w (with
    IRLS), the robust scale σ and the cost F."""

    f: torch.Tensor
    r: torch.Tensor
    w_p: torch.Tensor
    w: torch.Tensor
    sigma: float | None
    F: float


class _Solver:
    """The problem seen through the cost F = Σ w_p ρ(r): features at a point, residuals, relinearisation."""

    def __init__(self, problem: LeastSquaresProblem, robust: str | None, robust_scale: float | None):
        self.problem, self.robust, self.robust_scale = problem, robust, robust_scale
        self.f_ref = torch.empty(0)

    def features(self, x: Any) -> torch.Tensor:
        """f(x) [M], one view."""
        return _guard("features", self.problem.features_at, x, torch.zeros(1, self.problem.num_params))[0]

    def residual(self, f: torch.Tensor) -> torch.Tensor:
        """r = f_ref − f [M], float64."""
        if f.shape != self.f_ref.shape:
            raise _Diverged(f"features: f has shape {list(f.shape)}, f_ref {list(self.f_ref.shape)}")
        return (self.f_ref - f).to(torch.float64)

    def cost(self, r: torch.Tensor, w_p: torch.Tensor, sigma: float | None) -> tuple[torch.Tensor, float]:
        """(IRLS weights [M], F = Σ w_p ρ(r))."""
        rho, w_irls = robust_loss(self.robust, r, sigma)
        return w_irls, float((w_p * rho).sum())

    def linearise(self, x: Any, f: torch.Tensor | None) -> _Linearisation:
        """Relinearise at x and evaluate f there (reusing `f` when the problem has no relinearize step)."""
        p = self.problem
        if p.has_relinearize or f is None:
            _guard("relinearize", p.relinearize, x)
            f = self.features(x)
        self.f_ref = _guard("f_ref", p.f_ref)
        r = self.residual(f)
        w_p = _guard("weights", p.weights, r).to(torch.float64)
        sigma = None if self.robust is None else (self.robust_scale or float(mad_scale(r)))
        w_irls, F = self.cost(r, w_p, sigma)
        if not math.isfinite(F):
            raise _Diverged(f"non-finite cost {F} at the current estimate")
        return _Linearisation(f, r, w_p, w_p * w_irls, sigma, F)


def _solve_normal(A: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Δθ = A⁻¹ g for a symmetric positive semi-definite A [P, P] (Cholesky; the pseudo-inverse if singular)."""
    L, info = torch.linalg.cholesky_ex(A)
    if int(info) == 0:
        return torch.cholesky_solve(g[:, None], L)[:, 0]
    return torch.linalg.pinv(A, hermitian=True) @ g


def levenberg_marquardt(problem: LeastSquaresProblem, x0: Any, jacobian: JacobianSource, max_iters: int = 20,
                        eps: float = 1e-6, lambda0: float = 1e-3, method: str = "lm", robust: str | None = None,
                        robust_scale: float | None = None, max_rejections: int = 10,
                        stall_steps: int | None = None, stall_fraction: float = 0.01,
                        callback: Callable[[dict, Any], None] | None = None, progress: bool = False) -> SolveResult:
    """Minimise Σ w_i ρ(r_i), r = f_ref − f(x), from x0 by Levenberg-Marquardt (or Gauss-Newton) steps on the
    manifold of `problem`, with J [M, P] from `jacobian` (see the module docstring for the equations).

    max_iters: trial steps at most; eps: stop when ‖Δθ‖ < eps (units of δ: rad and scene units for a pose);
    lambda0: initial damping λ (dimensionless, relative to diag(JᵀWJ)); method: "lm" or "gauss_newton";
    robust: None, "huber" or "cauchy" (IRLS), robust_scale: the residual σ in feature units (default: the MAD
    of the residuals, re-estimated at every relinearisation); max_rejections: consecutive rejected steps before
    giving up; stall_steps, stall_fraction: stop (converged) after that many steps in a row that predicted a
    decrease below stall_fraction · F (None: never); callback(record, x) after every iteration; progress: show
    a tqdm bar with the cost.
    Never raises once started: divergence returns converged=False with the best x so far.
    """
    if not isinstance(problem, LeastSquaresProblem):
        raise ValueError(f"problem: expected a LeastSquaresProblem, got {type(problem).__name__}")
    if not isinstance(jacobian, JacobianSource):
        raise ValueError(f"jacobian: expected a JacobianSource, got {type(jacobian).__name__}")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if robust not in ROBUST_KINDS:
        raise ValueError(f"robust: expected one of {ROBUST_KINDS}, got {robust!r}")
    if robust_scale is not None and not robust_scale > 0:
        raise ValueError(f"robust_scale: expected > 0, got {robust_scale}")
    if not (isinstance(max_iters, int) and max_iters >= 0):
        raise ValueError(f"max_iters: expected an integer >= 0, got {max_iters!r}")
    if not eps > 0:
        raise ValueError(f"eps: expected > 0, got {eps}")
    if method == "lm" and not lambda0 > 0:
        raise ValueError(f"lambda0: expected > 0, got {lambda0}")
    if not (isinstance(max_rejections, int) and max_rejections >= 1):
        raise ValueError(f"max_rejections: expected an integer >= 1, got {max_rejections!r}")
    if stall_steps is not None and not (isinstance(stall_steps, int) and stall_steps >= 1):
        raise ValueError(f"stall_steps: expected None or an integer >= 1, got {stall_steps!r}")
    if not 0 < stall_fraction < 1:
        raise ValueError(f"stall_fraction: expected a fraction in (0, 1), got {stall_fraction}")

    solver = _Solver(problem, robust, robust_scale)
    start, renders0 = time.perf_counter(), problem.renders
    history: list[dict] = []
    x, converged, iterations, message = x0, False, 0, f"reached max_iters = {max_iters}"
    lam = lambda0 if method == "lm" else 0.0
    nu, alpha, rejections, stalls, jacobian_renders = 2.0, 1.0, 0, 0, 0
    bar = tqdm(total=max_iters, desc=method, disable=not progress, leave=False)

    def record(entry: dict) -> None:
        entry.update(renders=problem.renders - renders0, seconds=time.perf_counter() - start)
        entry.update(_guard("error_fn", problem.error_fn, x))
        history.append(entry)
        bar.set_postfix(cost=f"{entry['cost']:.4e}")
        if callback is not None:
            callback(entry, x)

    try:
        lin = solver.linearise(x, None)
        record(dict(iteration=0, cost=lin.F, trial_cost=lin.F, step_norm=0.0, **{"lambda": lam},
                    step_scale=alpha, accepted=True, gain_ratio=math.nan, predicted_decrease=0.0))
        est: JacobianEstimate | None = None
        while iterations < max_iters:
            if est is None:
                est = _guard("jacobian", jacobian, problem, x, lin.f)
                jacobian_renders += est.renders
                J = est.J.to(torch.float64)
                if J.shape != (lin.r.numel(), problem.num_params) or not bool(torch.isfinite(J).all()):
                    raise _Diverged(f"jacobian: expected a finite J [{lin.r.numel()}, {problem.num_params}], "
                                    f"got shape {list(J.shape)}")
                JtW = J.T * lin.w                                        # JᵀW [P, M]
                A, g = JtW @ J, JtW @ lin.r                              # JᵀWJ [P, P], JᵀWr [P]
            # (JᵀWJ + λ diag(JᵀWJ)) Δθ = JᵀWr; Gauss-Newton: λ = 0 and the step scaled by α
            h = alpha * _solve_normal(A + lam * torch.diag(torch.diagonal(A)), g)
            step_norm = float(h.norm())
            if not math.isfinite(step_norm):
                raise _Diverged("non-finite step Δθ")
            if step_norm < eps:
                converged, message = True, f"converged: |Δθ| = {step_norm:.3e} < eps = {eps:.1e}"
                break
            iterations += 1
            x_trial = problem.retract(x, h.to(lin.f.dtype))
            f_trial = solver.features(x_trial)
            _, F_trial = solver.cost(solver.residual(f_trial), lin.w_p, lin.sigma)
            predicted = float(h @ g - 0.5 * h @ (A @ h))                 # L(0) − L(Δθ)
            gain = (lin.F - F_trial) / predicted if predicted > 0 and math.isfinite(F_trial) else -math.inf
            accepted = gain > 0
            # the noise floor is declared on measured Jacobians only: a learned one's promise may just be stale
            small = predicted < stall_fraction * lin.F and not est.predicted
            stalls = stalls + 1 if small else 0                                      # before lin moves on
            jacobian.step_result(accepted)
            lam_used, alpha_used = lam, alpha
            if accepted:
                x, rejections, alpha = x_trial, 0, 1.0
                if method == "lm":
                    lam, nu = lam * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), 2.0
                lin = solver.linearise(x, f_trial)
                est = None
            else:
                rejections += 1
                if method == "lm":
                    lam, nu = lam * nu, 2.0 * nu
                else:
                    alpha = alpha / 2.0
                if est.predicted:
                    est = None                                           # a predicted J failed: ask again at x
            record(dict(iteration=iterations, cost=lin.F, trial_cost=F_trial, step_norm=step_norm,
                        **{"lambda": lam_used}, step_scale=alpha_used, accepted=accepted, gain_ratio=gain,
                        predicted_decrease=predicted))
            bar.update(1)
            if stall_steps is not None and stalls >= stall_steps:
                converged = True
                message = (f"converged at the noise floor: {stalls} steps in a row each predicted a decrease "
                           f"below {stall_fraction:g} of the cost")
                break
            if rejections >= max_rejections:
                raise _Diverged(f"{rejections} rejected steps in a row")
    except _Diverged as exc:
        converged, message = False, f"diverged: {exc}"
    finally:
        bar.close()
    return SolveResult(x=x, converged=converged, iterations=iterations, renders=problem.renders - renders0,
                       history=history, message=message, jacobian_renders=jacobian_renders)
