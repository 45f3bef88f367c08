"""Recursive control variates for Monte Carlo gradients along an optimisation (after Nicolet et al. 2023,
"Recursive Control Variates for Inverse Rendering").

At iteration k the renderer gives F_k = grad L(theta_k; xi_k), unbiased but noisy. With the same random numbers
xi_k it also gives H_k = grad L(theta_{k-1}; xi_k), and F_k - H_k is nearly noise-free where theta moved little:
the two estimates share their samples. So G_{k-1} + F_k - H_k, the previous combined estimate carried forward by
that difference, is a second unbiased estimate of grad L(theta_k), independent of F_k's noise but for D_k =
F_k - H_k. Their inverse-variance blend, one weight per parameter tensor,

    G_k = w_k F_k + (1 - w_k) (G_{k-1} + F_k - H_k) = F_k - (1 - w_k) (H_k - G_{k-1}),
    w_k = sum Var(B) / sum (Var(F) + Var(B)),  Var(B) = Var(G_{k-1}) + Var(D)  (sums over the elements),
    Var(G_k) = w_k^2 Var(F) + (1 - w_k)^2 Var(B)  (per element),

is unbiased where w_k does not depend on G_{k-1}'s noise: it is taken from earlier iterations only, and summed
over a tensor's elements it hardly depends on any one of them (tests/test_control_variates.py). Var(D) is an
exponential moving average (decay BETA, bias-corrected) of D's spread; Var(F) that of (H_k - G_{k-1})^2 less
Var(G_{k-1}) (H_k and G_{k-1} estimate the same gradient, independently). Each iteration costs two gradient
evaluations: at equal time the plain estimate may use twice the samples (benchmarks/bench_control_variate.py
measures the trade).
"""

from __future__ import annotations

import copy

import torch

BETA = 0.9  # decay of the moving averages of the variance estimates
WARMUP = 2  # iterations with w = 1 (the fresh estimate alone) while the variance estimates form


class RecursiveControlVariate:
    """The estimator of the module docstring for a list of parameter tensors. Call `combine(F, H)` once per
    iteration with the fresh gradients F (at the current parameters) and H (at `previous`, the parameters of the
    last call, with the same random numbers; None on the first call) -> the combined gradients G; then
    `remember(params)` the parameters F was taken at. `state_dict` / `load_state_dict` carry it over a resume."""

    def __init__(self) -> None:
        self.previous: list[torch.Tensor] | None = None
        self.G: list[torch.Tensor] | None = None
        self.var_G: list[torch.Tensor] | None = None
        self.stats: list[dict[str, torch.Tensor]] = []
        self.steps = 0

    def combine(self, F: list[torch.Tensor], H: list[torch.Tensor] | None) -> list[torch.Tensor]:
        """G_k [shapes of F] from F_k and H_k (see the module docstring)."""
        if (H is None) != (self.G is None) or (H is not None and len(H) != len(F)):
            raise ValueError("H: expected the gradients at the previous parameters for every one of F, from the "
                             "second call on, and None on the first")
        if H is None:
            self.G = [f.detach().clone() for f in F]
            self.var_G = [torch.full_like(f, float("inf")) for f in F]
            self.stats = [{"D": torch.zeros_like(f), "D2": torch.zeros_like(f), "E2": torch.zeros_like(f)} for f in F]
            self.steps = 0
            return [g.clone() for g in self.G]
        out = []
        warm = self.steps >= WARMUP
        correction = 1 - BETA ** max(self.steps, 1)
        for i, (f, h) in enumerate(zip(F, H)):
            f, h, st, G_prev, var_prev = f.detach(), h.detach(), self.stats[i], self.G[i], self.var_G[i]
            w = torch.ones((), dtype=f.dtype)
            if warm:  # from the iterations before this one only, summed over the tensor's elements
                var_D = (st["D2"] / correction - (st["D"] / correction) ** 2).clamp_min(0)
                var_F = (st["E2"] / correction - var_prev).clamp_min(0)
                var_B = var_prev + var_D
                total = float((var_F + var_B).sum())
                w = torch.tensor(float(var_B.sum()) / total if total > 0 else 1.0, dtype=f.dtype)
            G = f - (1 - w) * (h - G_prev)
            D, E = f - h, h - G_prev
            for name, x in (("D", D), ("D2", D * D), ("E2", E * E)):
                st[name] = BETA * st[name] + (1 - BETA) * x
            if warm:
                var_now = w * w * var_F + (1 - w) ** 2 * var_B
            else:  # G_prev a fresh estimate too: E^2 averages Var(H) + Var(G_prev)
                var_now = st["E2"] / (1 - BETA ** (self.steps + 1)) / 2
            self.G[i], self.var_G[i] = G, var_now
            out.append(G.clone())
        self.steps += 1
        return out

    def remember(self, params: list[torch.Tensor]) -> None:
        """The parameters at which the F of the last `combine` was taken: where the next H is to be evaluated."""
        self.previous = [p.detach().clone() for p in params]

    def state_dict(self) -> dict:
        """A copy of the state (tensors cloned), for a checkpoint."""
        return copy.deepcopy({"previous": self.previous, "G": self.G, "var_G": self.var_G, "stats": self.stats,
                              "steps": self.steps})

    def load_state_dict(self, state: dict) -> None:
        state = copy.deepcopy(state)
        self.previous, self.G, self.var_G = state["previous"], state["G"], state["var_G"]
        self.stats, self.steps = state["stats"], int(state["steps"])
