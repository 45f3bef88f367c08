"""The nonlinear least-squares problem the pose / parameter solver works on, for any renderer (even a black box).

    minimise  F(x) = ½ Σ_i w_i r_i²,   r = f_ref − f(x),   x on a manifold (an ir.Pose or a vector in R^P),

with f(x) = F(R(x)) the features of the render at x. The solver only ever asks for features of batches of
local perturbations, f(x ⊕ δ_b) for δ [B, P], in one call, so a renderer can render the B views as one batch;
it never differentiates through the renderer. Monte Carlo renderers must render all views of one call (and
all calls at one x) with the same seed — common random numbers — so that f(x ⊕ δ) − f(x) is the change due to
δ and not noise (invrender's counter-based sampler does this when given one `seed`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from ..features.base import Features
from .manifold import Manifold


class LeastSquaresProblem:
    """Minimise ½ Σ w_i r_i², r = f_ref − f(x), over a manifold point x.

    features: f of a batch of points, (x_batch) -> [B, M], where x_batch = manifold.retract(x, δ [B, P]) (a
        batched ir.Pose, or vectors [B, P]). It must be deterministic (common random numbers, see the module).
    manifold: the retraction x ⊕ δ and the names of the P local coordinates (`pose_manifold`, `vector_manifold`).
    f_ref: the reference features [M], or a callable returning them (asked after every `relinearize`, so sparse
        features may change M between solver iterations; M stays fixed within one).
    relinearize: optional (x) -> None, called once per solver iteration at the current estimate before the
        features there are evaluated (sparse keypoints fix their match set at x).
    weights: optional (r [M]) -> w [M], w ≥ 0, per-residual weights (e.g. match confidences); default 1.
    error_fn: optional (x) -> {name: float}, errors against a ground truth (e.g. translation in m, rotation in
        deg), recorded in the solver's history.

    `renders` counts the views rendered through `features_at` (B per call), the solver's cost unit.
    """

    def __init__(self, features: Callable[[Any], torch.Tensor], manifold: Manifold,
                 f_ref: torch.Tensor | Callable[[], torch.Tensor], *,
                 relinearize: Callable[[Any], None] | None = None,
                 weights: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 error_fn: Callable[[Any], dict[str, float]] | None = None):
        if not callable(features):
            raise ValueError(f"features: expected a callable (x_batch) -> [B, M], got {type(features).__name__}")
        if not isinstance(manifold, Manifold):
            raise ValueError(f"manifold: expected an optim.Manifold, got {type(manifold).__name__}")
        if not callable(f_ref) and not (isinstance(f_ref, torch.Tensor) and f_ref.dim() == 1 and f_ref.numel() > 0):
            raise ValueError("f_ref: expected a non-empty tensor [M] or a callable, "
                             f"got {getattr(f_ref, 'shape', f_ref)}")
        self._features = features
        self.manifold = manifold
        self._f_ref = f_ref
        self._relinearize = relinearize
        self._weights = weights
        self._error_fn = error_fn
        self.renders = 0

    @property
    def num_params(self) -> int:
        """P, the number of local coordinates of δ."""
        return self.manifold.dim

    @property
    def param_names(self) -> tuple[str, ...]:
        return self.manifold.param_names

    @property
    def has_relinearize(self) -> bool:
        """True when `relinearize` may change the features (the solver then re-evaluates f after it)."""
        return self._relinearize is not None

    def retract(self, x: Any, delta: torch.Tensor) -> Any:
        """x ⊕ δ for δ [P] (or a batch [B, P])."""
        return self.manifold.retract(x, delta)

    def features_at(self, x: Any, deltas: torch.Tensor) -> torch.Tensor:
        """f(x ⊕ δ_b) for the B local perturbations δ [B, P], in one call; returns [B, M] (M = len(f_ref()))."""
        if not isinstance(deltas, torch.Tensor) or deltas.dim() != 2 or deltas.shape[1] != self.num_params \
                or deltas.shape[0] == 0:
            raise ValueError(f"deltas: expected a tensor [B, {self.num_params}] with B >= 1, "
                             f"got {getattr(deltas, 'shape', type(deltas).__name__)}")
        f = self._evaluate(x, deltas)
        if not isinstance(f, torch.Tensor) or f.dim() != 2 or f.shape[0] != deltas.shape[0]:
            raise ValueError(f"features: expected a tensor [{deltas.shape[0]}, M], "
                             f"got {getattr(f, 'shape', type(f).__name__)}")
        return f

    def _evaluate(self, x: Any, deltas: torch.Tensor) -> torch.Tensor:
        self.renders += deltas.shape[0]
        return self._features(self.retract(x, deltas))

    def f_ref(self) -> torch.Tensor:
        """The reference features f_ref [M]."""
        return self._f_ref() if callable(self._f_ref) else self._f_ref

    def relinearize(self, x: Any) -> None:
        """Fix the feature set at x for one solver iteration (a no-op without a `relinearize` callable)."""
        if self._relinearize is not None:
            self._relinearize(x)

    def weights(self, r: torch.Tensor) -> torch.Tensor:
        """Per-residual weights w [M] ≥ 0 for the residual r [M] at the current estimate (default 1)."""
        if self._weights is None:
            return torch.ones_like(r)
        return self._weights(r)

    def error_fn(self, x: Any) -> dict[str, float]:
        """Errors of x against the ground truth, {name: value} ({} without an `error_fn`)."""
        return {} if self._error_fn is None else {k: float(v) for k, v in self._error_fn(x).items()}


class RenderedProblem(LeastSquaresProblem):
    """f(x) = features(render(x)) for a renderer seen as a function of the point x and a feature extractor.

    render: (x_batch) -> images [B, H, W, C] (linear radiance), e.g. a `backends` renderer's `render(poses)`;
        it must use one seed for all views (common random numbers).
    features: an extractor of the `features.Features` protocol whose reference is already set
        (`set_reference`); `relinearize(x)` renders x and calls `features.linearize` on it once per iteration.
    Per-residual weights are the extractor's `weights` of the nominal render at x, when it gives them.

    The images of the last two single nominal views (δ = 0) are kept (the estimate and a rejected trial point),
    so evaluating f(x), relinearising at x and re-evaluating f(x) in the new linearisation render x once
    (`renders` counts real renders); so is the last batch of perturbed views, `last_batch` = (x, δ [B, P],
    images [B, H, W, C]), which other feature extractors can reuse (a learned Jacobian seeds the finer pyramid
    levels from it).
    """

    def __init__(self, render: Callable[[Any], torch.Tensor], features: Features, manifold: Manifold, *,
                 error_fn: Callable[[Any], dict[str, float]] | None = None):
        if not callable(render):
            raise ValueError(f"render: expected a callable (x_batch) -> [B, H, W, C], got {type(render).__name__}")
        if not isinstance(features, Features):
            raise ValueError(f"features: expected a features.Features extractor, got {type(features).__name__}")
        self.render = render
        self.extractor = features
        self._nominal: list[tuple[Any, torch.Tensor]] = []  # (x, image [1, H, W, C]) of the last two f(x ⊕ 0)
        self.last_batch: tuple[Any, torch.Tensor, torch.Tensor] | None = None
        self._batch_images: torch.Tensor | None = None  # the images behind the last _features_of_batch
        self._nominal_weights: torch.Tensor | None = None
        super().__init__(self._features_of_batch, manifold, features.reference, relinearize=self._linearize,
                         weights=self._weights_at_nominal, error_fn=error_fn)

    def _features_of_batch(self, x_batch: Any) -> torch.Tensor:
        self._batch_images = self.render(x_batch)
        return self.extractor(self._batch_images)

    def nominal_image(self, x: Any) -> torch.Tensor:
        """The render at x [1, H, W, C] (rendered once per x, of the last two)."""
        for x_k, image in self._nominal:
            if x_k is x:
                return image
        zero = torch.zeros(1, self.num_params)
        self.renders += 1
        self._nominal = [*self._nominal[-1:], (x, self.render(self.retract(x, zero)))]
        return self._nominal[-1][1]

    def _evaluate(self, x: Any, deltas: torch.Tensor) -> torch.Tensor:
        if deltas.shape[0] == 1 and not bool(deltas.any()):
            f = self.extractor(self.nominal_image(x))
            w = getattr(self.extractor, "weights", None)
            self._nominal_weights = None if w is None else w[0]
            return f
        f = super()._evaluate(x, deltas)
        self.last_batch = (x, deltas, self._batch_images)
        return f

    def _linearize(self, x: Any) -> None:
        self.extractor.linearize(self.nominal_image(x)[0])

    def _weights_at_nominal(self, r: torch.Tensor) -> torch.Tensor:
        w = self._nominal_weights
        return torch.ones_like(r) if w is None or w.shape != r.shape else w.to(r.dtype)
