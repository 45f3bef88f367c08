"""Linear least squares for an unknown the image is linear in: a diffuse albedo A, one colour or a texture.

At fixed random numbers (one seed) the direct integrator's image is affine in A, R(A) = M A + b, with b what A
does not scale (the sky seen past the object). `fit(..., FitSettings(solver="linear"))` minimises

    L(A) = (1/N) |M A + b - I|^2 + lambda TV_eps(A),                                                    (1)
    TV_eps(A) = mean_v rho(A[i+1, j] - A[i, j]) + mean_h rho(A[i, j+1] - A[i, j]),
    rho(d) = eps^2 (sqrt(1 + d^2 / eps^2) - 1)

(N the pixels x channels of the targets I, lambda = `smoothness`; rho is quadratic, d^2 / 2, for differences
well under eps = CHARBONNIER_EPS and grows like eps |d| beyond, so the edges of a painted pattern stay sharp)
by iteratively reweighted least squares. Round r renders with seed + r, fixes the weights w = rho'(d) / d =
1 / sqrt(1 + d^2 / eps^2) at the current A (w = 1 in round 0: the quadratic smoothness), and takes ROUND_STEPS
conjugate-gradient steps on the normal equations of the quadratic surrogate,

    H A = c,   H = (2/N) M^T M + lambda (D_v^T W_v D_v / N_v + D_h^T W_h D_h / N_h),   c = (2/N) M^T (I - b),  (2)

from the previous round's A, preconditioned by the diagonal (2/N) M^T M 1 (the row sums of a nonnegative matrix,
which bound its diagonal block, as in SIRT) plus the regulariser's diagonal. A step's product H p is one render of
the direction p and its backward (the gradient of (1/N) |R(p) - b|^2 is (2/N) M^T M p). Each round's solution is
clipped to [0, 1], the physical range; the result is the mean of the last half of the rounds' solutions, which
averages out the Monte Carlo noise of each round's fixed operator M (a fit at one seed fits that noise too).

`iterations` counts conjugate-gradient steps; a round also renders b, the preconditioner with c (one forward, two
backwards) and the residual at its start, so a round of 12 steps costs about 15 renders with their backwards.
A checkpoint after every round holds the rounds' solutions; a resumed run repeats only the round it was in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..render.render import render
from ..scene.scene import Scene
from .checkpoints import load_checkpoint, save_checkpoint

ROUND_STEPS = 12  # conjugate-gradient steps per round (per seed and per reweighting)
CHARBONNIER_EPS = 0.05  # reflectance differences well under this are smoothed, larger ones are edges


@dataclass
class LinearRun:
    """What `solve_linear` did: the solution A (clipped), the loss history (one record per round, at its start, and
    one of the result: iteration, round, total, terms l2 and smoothness, weights), the CG steps done, whether it was
    interrupted."""

    A: torch.Tensor
    history: list[dict] = field(default_factory=list)
    iterations: int = 0
    interrupted: bool = False


def _differences(A: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """D_v A and D_h A of a texture [T, T, C] (empty for a single colour [3])."""
    if A.dim() < 3:
        return A.new_zeros(0), A.new_zeros(0)
    return A[1:] - A[:-1], A[:, 1:] - A[:, :-1]


def charbonnier_tv(A: torch.Tensor, eps: float = CHARBONNIER_EPS) -> torch.Tensor:
    """TV_eps(A) of eq. (1): mean_v rho(D_v A) + mean_h rho(D_h A) (0 for a single colour)."""
    dv, dh = _differences(A)
    if dv.numel() == 0:
        return A.new_zeros(())
    rho = lambda d: eps * eps * (torch.sqrt(1 + (d / eps) ** 2) - 1)  # noqa: E731
    return rho(dv).mean() + rho(dh).mean()


class _Regulariser:
    """lambda (D_v^T W_v D_v / N_v + D_h^T W_h D_h / N_h) of eq. (2), weights w = 1 / sqrt(1 + d^2 / eps^2) at A
    (w = 1: quadratic), its product with a direction and its diagonal."""

    def __init__(self, A: torch.Tensor, lam: float, reweight: bool):
        dv, dh = _differences(A)
        self.lam = lam if dv.numel() else 0.0
        w = (lambda d: 1 / torch.sqrt(1 + (d / CHARBONNIER_EPS) ** 2)) if reweight else torch.ones_like
        self.wv = w(dv) / max(dv.numel(), 1)
        self.wh = w(dh) / max(dh.numel(), 1)

    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        if self.lam == 0:
            return torch.zeros_like(p)
        g = torch.zeros_like(p)
        dv, dh = _differences(p)
        g[1:] += self.wv * dv
        g[:-1] -= self.wv * dv
        g[:, 1:] += self.wh * dh
        g[:, :-1] -= self.wh * dh
        return self.lam * g

    def diagonal(self, like: torch.Tensor) -> torch.Tensor:
        g = torch.zeros_like(like)
        if self.lam == 0:
            return g
        g[1:] += self.wv
        g[:-1] += self.wv
        g[:, 1:] += self.wh
        g[:, :-1] += self.wh
        return self.lam * g


class _Operator:
    """R(A) = M A + b at one seed, summed over view groups: the products of eq. (2) by autograd."""

    def __init__(self, groups: list[tuple[Scene, torch.Tensor]], set_value: Callable[[torch.Tensor], None],
                 spp: int, seed: int, like: torch.Tensor):
        self.groups, self.set_value, self.spp, self.seed = groups, set_value, spp, seed
        self.N = sum(t.numel() for _, t in groups)
        with torch.no_grad():
            self.b = [self._render(scene, torch.zeros_like(like)) for scene, _ in groups]

    def _render(self, scene: Scene, A: torch.Tensor) -> torch.Tensor:
        self.set_value(A)
        return render(scene, spp=self.spp, seed=self.seed)

    def apply(self, p: torch.Tensor, right_side: bool = False) -> tuple[torch.Tensor, torch.Tensor | None, float]:
        """From one render of p and its backward: (2/N) M^T M p (the gradient of (1/N) |R(p) - b|^2), with
        `right_side` also c = (2/N) M^T (I - b) (a second backward of the same render), and (1/N) |R(p) - I|^2."""
        normal, c, loss = torch.zeros_like(p), torch.zeros_like(p) if right_side else None, 0.0
        for (scene, target), b in zip(self.groups, self.b):
            leaf = p.detach().clone().requires_grad_(True)
            img = self._render(scene, leaf)
            loss += float((img.detach() - target).square().sum()) / self.N
            normal += torch.autograd.grad((img - b).square().sum() / self.N, leaf, retain_graph=right_side)[0]
            if right_side:
                c += torch.autograd.grad(2 * ((target - b) * img).sum() / self.N, leaf)[0]
        return normal, c, loss


def _record(k: int, r: int, l2: float, A: torch.Tensor, lam: float) -> dict:
    """A history record as `Objective` writes them (terms unweighted, their weights), with the round."""
    tv = float(charbonnier_tv(A))
    return {"iteration": k, "round": r, "total": l2 + lam * tv, "terms": {"l2": l2, "smoothness": tv},
            "weights": {"l2": 1.0, "smoothness": lam}}


def solve_linear(groups: list[tuple[Scene, torch.Tensor]], A0: torch.Tensor,
                 set_value: Callable[[torch.Tensor], None], iterations: int, spp: int, seed: int, smoothness: float,
                 checkpoint: Path | None = None, run_digest: str = "", resume: bool = False,
                 step: Callable[[float], None] | None = None,
                 on_round: Callable[[int, torch.Tensor], None] | None = None) -> LinearRun:
    """Minimise eq. (1) over A (initial value A0 [3] or [T, T, 3]) by the rounds of the module docstring; groups: the
    views as (scene, targets) pairs, rendered one group at a time and summed (to bound memory); set_value(A)
    writes a value (a leaf, possibly requiring grad) into the scene's material. checkpoint: the file written
    after every round (None: none); resume: continue from it. step(residual) is called after each CG step with
    the relative residual |r| / |c|, on_round(k, A) after each round with the CG steps done and the round's
    solution. Ctrl-C ends the run at once: the result is then the mean of the rounds done (A0 when none) and
    `interrupted` is set."""
    rounds: list[torch.Tensor] = []
    history: list[dict] = []
    k = 0
    if resume and checkpoint is not None and checkpoint.is_file():
        state = load_checkpoint(checkpoint, run_digest, "fit")
        if state.get("solver") != "linear":
            raise ValueError(f"resume: the checkpoint {str(checkpoint)!r} was written by another solver")
        rounds, history, k = list(state["rounds"]), list(state["history"]), int(state["iteration"])
    A = rounds[-1].clone() if rounds else A0.detach().clone()

    def keep_rounds() -> None:
        if checkpoint is not None:
            save_checkpoint(checkpoint, {"solver": "linear", "iteration": k, "rounds": rounds, "history": history},
                            run_digest)

    try:
        while k < iterations:
            r = len(rounds)
            op = _Operator(groups, set_value, spp, seed + r, A)
            reg = _Regulariser(A, smoothness, reweight=r > 0)
            d, c, _ = op.apply(torch.ones_like(A), right_side=True)   # the preconditioner M^T M 1, and c
            diag = d + reg.diagonal(A)
            inverse = torch.where(diag > 0, 1 / diag.clamp_min(1e-30), torch.zeros_like(diag))
            HA, _, l2 = op.apply(A)
            x, res = A.clone(), c - HA - reg(A)
            z = inverse * res
            p, rz, scale = z.clone(), float((res * z).sum()), float(c.norm()) or 1.0
            steps = min(ROUND_STEPS, iterations - k)
            for _ in range(steps):
                Hp = op.apply(p)[0] + reg(p)
                curvature = float((p * Hp).sum())
                if curvature > 0:  # else p = 0: converged
                    alpha = rz / curvature
                    x, res = x + alpha * p, res - alpha * Hp
                    z = inverse * res
                    rz, rz_old = float((res * z).sum()), rz
                    p = z + (rz / rz_old) * p
                if step is not None:
                    step(float(res.norm()) / scale)
            history.append(_record(k, r, l2, A, smoothness))  # the loss at the round's start
            A = x.clamp(0, 1)
            rounds.append(A.clone())
            k += steps
            keep_rounds()
            if on_round is not None:
                on_round(k, A)
    except KeyboardInterrupt:
        keep_rounds()
        return LinearRun(_mean_of_last_half(rounds, A0), history, k, True)
    A = _mean_of_last_half(rounds, A0)
    history.append(_record(k, len(rounds), _loss(groups, set_value, A, spp, seed + len(rounds)), A, smoothness))
    return LinearRun(A, history, k)


@torch.no_grad()
def _loss(groups: list[tuple[Scene, torch.Tensor]], set_value: Callable[[torch.Tensor], None], A: torch.Tensor,
          spp: int, seed: int) -> float:
    """(1/N) |R(A) - I|^2 at `seed`."""
    set_value(A)
    return sum(float((render(sc, spp=spp, seed=seed) - t).square().sum()) for sc, t in groups) / sum(
        t.numel() for _, t in groups)


def _mean_of_last_half(rounds: list[torch.Tensor], A0: torch.Tensor) -> torch.Tensor:
    if not rounds:
        return A0.detach().clone()
    return torch.stack(rounds[len(rounds) // 2:]).mean(0)
