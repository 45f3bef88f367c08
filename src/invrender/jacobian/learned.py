"""A learned Jacobian J_pred = G_w(f_0), trained online on finite-difference Jacobians (Bhaskara et al. 2022).

Structure (chosen so that a few training pairs already generalise on a smooth problem): the regressor predicts
the *change* of the Jacobian from the nearest finite-difference anchor in feature space,

    J_pred(f_0) = J_a + S ⊙ G_w(Π (f_0 − f_a) / σ_z),   a = argmin_i ‖Π (f_0 − f_i)‖,

where (f_i, J_i) are the buffered finite-difference pairs, Π [d, M] a fixed Gaussian random projection that
compresses the features to d numbers, σ_z a fixed input scale, S the per-DoF column scale (‖J[:, k]‖ of the
first finite-difference Jacobian, so rotation and translation columns weigh alike) and G_w a bias-free MLP
d → hidden → M·P with tanh, G_w(Δz) = W₂ tanh(W₁ Δz). W₁ is a fixed random layer (random features) and W₂
minimises the Frobenius loss Σ_ij ‖G_w(Δz_ij) − ΔJ_ij‖²_F over the pairs (Δz_ij, ΔJ_ij) = (Π(f_j − f_i)/σ_z,
(J_j − J_i)/S) of the buffer, with a small ridge term, in closed form. (Adam steps on W₁ and W₂ were tried and
dropped: with a handful of pairs the problem is underdetermined, and Adam's per-coordinate normalised steps
leave arbitrary components in the null space of the data, so a constant Jacobian came back 1e-4 off and G_w
did worse than the anchor alone; the exact ridge solution has none.) G_w is odd and G_w(0) = 0, so J_pred =
J_a at the anchor, and away from it G_w supplies the change of J seen along the buffered path. On a smooth
problem most of the saving comes from reusing the anchor (the Jacobian changes slowly near the optimum).

Trust policy: each call predicts J_pred and returns it (0 renders) when
  - the relative validation errors ‖(J_pred − J_fd)/S‖_F / ‖J_fd/S‖_F measured at the last `window` calls of
    the base source (before refitting) are all below `threshold` (with `optimistic`, a buffer with fewer
    validations than that is trusted on the ones it has, none at first: a wrong guess costs one rejected
    trial render, a right one saves a whole finite-difference batch),
  - the last step the solver made with this source's estimate decreased the cost, and
  - fewer than `check_every` predictions were made since the base was last called (None: no forced checks);
otherwise it calls the base source (counting its renders), validates the prediction against it, adds the pair
to the buffer and refits. The buffer and G_w persist across solves (e.g. frames of a tracking sequence); a
change of the feature length M resets them. In a coarse-to-fine solve the finer levels need not start with a
finite-difference batch: `SeedsFinerLevels` featurises each coarse batch at the finer levels too, and the
finer level's source takes the result as an anchor (`add_anchor`).
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any

import torch

from ..optim.jacobian_source import JacobianEstimate, JacobianSource, check_f0
from .finite_diff import least_squares_jacobian

if TYPE_CHECKING:
    from ..features.base import Features
    from ..optim.problem import LeastSquaresProblem


def relative_error(J_pred: torch.Tensor, J_ref: torch.Tensor, S: torch.Tensor) -> float:
    """‖(J_pred − J_ref)/S‖_F / ‖J_ref/S‖_F for J [M, P] and per-DoF column scales S [P]."""
    return float(((J_pred - J_ref) / S).norm() / (J_ref / S).norm().clamp_min(1e-30))


class LearnedJacobian(JacobianSource):
    """An online-trained regressor of the Jacobian in front of a finite-difference `base` source.

    base: the source it learns from and falls back to (e.g. a LeastSquaresJacobian).
    hidden: width of G_w's hidden layer; code_dim: d, the length of the compressed features Π f.
    threshold: the largest relative validation error at which predictions are trusted (default 0.2).
    window: how many of the most recent validations must pass; check_every: force a base call after this many
        consecutive predictions (None: never; without checks a stale prediction that still decreases the cost
        is kept and convergence slows down: on a 6-frame blob tracking sequence, check_every = 6 took 123
        renders against 245 for plain forward differences, every frame converged in ≤ 6 iterations).
    optimistic: trust a buffer before it has `window` validations (see the trust policy above).
    buffer_size: finite-difference pairs kept; ridge: the relative ridge weight μ of the W₂ fit.
    anchor_predictions: how many predictions an anchor added from elsewhere (`add_anchor`: another pyramid
        level's renders, featurised at this level) answers before the base is asked (with check_every set):
        1, because the coarse level's larger steps bias it (ISS: a seeded anchor trusted for 2 steps left 3 of
        10 solves 0.13-0.8 deg off; trusted for 1, all 10 converged and Itokawa's median perturbed renders
        fell from 48 to 36).
    unit: optional per-DoF units u [P] (e.g. the finite-difference steps of the solve): the regressor then learns
        J diag(u), the change of the features per unit step, and answers J = J_u diag(u)⁻¹. A tracking sequence
        sets u to each frame's steps (`estimate_pose(learned=...)`), which follow the range, so the Jacobian in
        these units changes little from frame to frame while J itself grows as the range shrinks.
    Counters: `base_calls`, `predictions`; `validation_errors` lists every validation.
    """

    def __init__(self, base: JacobianSource, hidden: int = 16, code_dim: int = 32, threshold: float = 0.2,
                 window: int = 1, check_every: int | None = 6, buffer_size: int = 16, ridge: float = 1e-6,
                 seed: int = 0, optimistic: bool = True, anchor_predictions: int = 1):
        if not isinstance(base, JacobianSource):
            raise ValueError(f"base: expected a JacobianSource, got {type(base).__name__}")
        for name, v in (("hidden", hidden), ("code_dim", code_dim), ("window", window),
                        ("buffer_size", buffer_size), ("anchor_predictions", anchor_predictions)):
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
        if not threshold > 0:
            raise ValueError(f"threshold: expected > 0, got {threshold}")
        if check_every is not None and not (isinstance(check_every, int) and check_every >= 1):
            raise ValueError(f"check_every: expected None or an integer >= 1, got {check_every!r}")
        if not ridge > 0:
            raise ValueError(f"ridge: expected > 0, got {ridge}")
        self.base = base
        self.hidden, self.code_dim, self.threshold, self.window = hidden, code_dim, threshold, window
        self.check_every, self.buffer_size, self.ridge, self.seed = check_every, buffer_size, ridge, seed
        self.optimistic = bool(optimistic)
        self.anchor_predictions = anchor_predictions
        self.base_calls = 0
        self.predictions = 0
        self.unit: torch.Tensor | None = None
        self.validation_errors: list[float] = []
        self._reset(None)

    def _reset(self, shape: tuple[int, int] | None) -> None:
        self._shape = shape                                   # (M, P) the buffer and G_w are built for
        self._buffer: deque[tuple[torch.Tensor, torch.Tensor]] = deque(maxlen=self.buffer_size)  # (z_i [d], J_i)
        self._since_check = 0
        self._last_accepted: bool | None = None
        self._sigma_z: torch.Tensor | None = None
        if shape is None:
            return
        M, P = shape
        g = torch.Generator().manual_seed(self.seed)
        self._Pi = torch.randn(self.code_dim, M, generator=g, dtype=torch.float64) / M ** 0.5   # Π [d, M]
        self._G = torch.nn.Sequential(torch.nn.Linear(self.code_dim, self.hidden, bias=False), torch.nn.Tanh(),
                                      torch.nn.Linear(self.hidden, M * P, bias=False)).double()
        self._G.requires_grad_(False)
        torch.nn.init.zeros_(self._G[2].weight)
        self._S: torch.Tensor | None = None                  # per-DoF column scale S [P]

    def step_result(self, accepted: bool) -> None:
        self._last_accepted = accepted

    def add_anchor(self, f0: torch.Tensor, J: torch.Tensor) -> None:
        """Add an anchor (f0 [M], J [M, P]) measured elsewhere, e.g. at a coarser pyramid level from renders that
        finer features can reuse (tasks/pose.py); a buffer built for another shape is reset first. The next call
        trusts it for `anchor_predictions` predictions, as an anchor whose step was accepted (a rejected step
        measures J anew)."""
        check_f0(f0)
        if J.dim() != 2 or J.shape[0] != f0.numel():
            raise ValueError(f"J: expected a Jacobian [{f0.numel()}, P], got {list(J.shape)}")
        self._use_shape(tuple(J.shape))
        self._add_pair(f0, self._to_units(J.to(torch.float64)))
        self._since_check = 0 if self.check_every is None else max(0, self.check_every - self.anchor_predictions)
        self._last_accepted = True

    def predict(self, f0: torch.Tensor) -> torch.Tensor:
        """J_pred(f_0) [M, P] (float64; per unit step u when `unit` is set) from the nearest buffered anchor; needs
        at least one base call."""
        z0 = self._Pi @ f0.to(torch.float64)
        z_a, J_a = min(self._buffer, key=lambda p: float((p[0] - z0).norm()))
        if self._sigma_z is None:
            return J_a
        with torch.no_grad():
            dJ = self._G((z0 - z_a) / self._sigma_z).view(J_a.shape)
        return J_a + self._S * dJ

    def _trusted(self) -> bool:
        recent = self.validation_errors[-self.window:]
        enough = len(recent) == self.window or self.optimistic
        return (enough and all(e < self.threshold for e in recent) and self._last_accepted is True
                and (self.check_every is None or self._since_check < self.check_every))

    def __call__(self, problem: LeastSquaresProblem, x: Any, f0: torch.Tensor) -> JacobianEstimate:
        check_f0(f0)
        self._use_shape((f0.numel(), problem.num_params))
        J_pred = self.predict(f0) if self._buffer else None
        if J_pred is not None and self._trusted():
            self._since_check += 1
            self.predictions += 1
            return JacobianEstimate(self._from_units(J_pred).to(f0.dtype), renders=0, predicted=True)
        est = self.base(problem, x, f0)
        self.base_calls += 1
        J_fd = self._to_units(est.J.to(torch.float64))
        if J_pred is not None:  # a buffered pair exists, so S is set
            self.validation_errors.append(relative_error(J_pred, J_fd, self._S))
        self._add_pair(f0, J_fd)
        self._since_check = 0
        self._last_accepted = None
        return est

    def _to_units(self, J: torch.Tensor) -> torch.Tensor:
        """J diag(u) (J itself without units)."""
        return J if self.unit is None else J * self.unit.to(J)

    def _from_units(self, J_u: torch.Tensor) -> torch.Tensor:
        """J = J_u diag(u)⁻¹."""
        return J_u if self.unit is None else J_u / self.unit.to(J_u)

    def _use_shape(self, shape: tuple[int, int]) -> None:
        """Keep the buffer and G_w for Jacobians of `shape` (M, P); another shape starts them afresh."""
        if self._shape != shape:
            self._reset(shape)
            self.validation_errors.clear()

    def _add_pair(self, f0: torch.Tensor, J: torch.Tensor) -> None:
        """Buffer (Π f0, J [M, P] float64) and refit G_w; the first pair fixes the column scale S."""
        if self._S is None:
            norms = J.norm(dim=0)
            self._S = norms.clamp_min(1e-12 * float(norms.max().clamp_min(1e-300)))
        self._buffer.append((self._Pi @ f0.to(torch.float64), J))
        self._refit()

    def _refit(self) -> None:
        """W₂ = argmin ½ Σ_ij ‖W₂ h_ij − ΔJ_ij / S‖² + ½ μ ‖W₂‖²_F over all ordered pairs i ≠ j of the buffer, with
        h_ij = tanh(W₁ Δz_ij) and μ = `ridge` · mean ‖h_ij‖², solved exactly (a Cholesky solve of the hidden ×
        hidden normal equations). The right-hand side Σ_ij h_ij ΔJ_ijᵀ is contracted through the N buffered
        Jacobians, Σ_n c_n J_nᵀ with c_n = Σ_i h_in − Σ_j h_nj, never forming the N(N − 1) differences (a tracking
        sequence's full buffer of 256x256 features held 1 GB of them and spent 15 s a frame on the refit)."""
        N = len(self._buffer)
        if N < 2:
            return
        z = torch.stack([p[0] for p in self._buffer])                    # [N, d]
        i, j = torch.meshgrid(torch.arange(N), torch.arange(N), indexing="ij")
        off = i != j
        i, j = i[off], j[off]
        dz = z[j] - z[i]
        if self._sigma_z is None:
            self._sigma_z = dz.norm(dim=1).max().clamp_min(1e-30)
        with torch.no_grad():
            h = self._G[1](self._G[0](dz / self._sigma_z))               # random features [pairs, hidden]
            mu = self.ridge * float(h.pow(2).sum(1).mean())
            L = torch.linalg.cholesky(h.T @ h + mu * torch.eye(self.hidden, dtype=h.dtype))
            c = torch.zeros(N, self.hidden, dtype=h.dtype).index_add_(0, j, h).index_add_(0, i, -h)   # [N, hidden]
            rhs = torch.zeros(self.hidden, self._buffer[0][1].numel(), dtype=h.dtype)
            for n, (_, J_n) in enumerate(self._buffer):
                rhs.addmm_(c[n][:, None], (J_n / self._S).reshape(1, -1))  # Σ_n c_n (J_n / S)ᵀ [hidden, M·P]
            self._G[2].weight.copy_(torch.cholesky_solve(rhs, L).T)      # W₂ [M·P, hidden]


class SeedsFinerLevels(JacobianSource):
    """The learned Jacobian of one pyramid level, whose finite-difference batches also seed the learned
    Jacobians of the finer levels: the base's perturbed renders (the problem's `last_batch`, a RenderedProblem)
    featurised by a finer level's extractor give that level's J' = ΔF' ΔΘᵀ (ΔΘ ΔΘᵀ)⁻¹ by the same least squares,
    with no render more, so a coarse-to-fine solve does not start every level with a finite-difference batch.

    learned: this level's source; finer: (extractor, learned source) of each finer level.
    """

    def __init__(self, learned: LearnedJacobian, finer: list[tuple[Features, LearnedJacobian]]):
        if not isinstance(learned, LearnedJacobian):
            raise ValueError(f"learned: expected a LearnedJacobian, got {type(learned).__name__}")
        self.learned, self.finer = learned, list(finer)

    def __call__(self, problem: LeastSquaresProblem, x: Any, f0: torch.Tensor) -> JacobianEstimate:
        est = self.learned(problem, x, f0)
        batch = getattr(problem, "last_batch", None)
        if est.renders and batch is not None and batch[0] is x:
            _, deltas, images = batch
            nominal = problem.nominal_image(x)
            dTheta_T = deltas.to(torch.float64)
            scale = dTheta_T.abs().amax(0)
            for extractor, target in self.finer:
                extractor.linearize(nominal[0])
                f0_fine = extractor(nominal)[0]
                dF_T = (extractor(images) - f0_fine).to(torch.float64)
                target.add_anchor(f0_fine, least_squares_jacobian(dTheta_T, dF_T, scale).to(f0_fine.dtype))
        return est

    def step_result(self, accepted: bool) -> None:
        self.learned.step_result(accepted)
