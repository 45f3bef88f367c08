"""Weights on a schedule, and the objective that combines named loss terms with them.

    L(k) = sum_t lambda_t(k) L_t,

k the iteration, lambda_t a Schedule (or a constant). Schedules:

    Constant(v)                       v
    Linear(start, end, until, begin)  start before `begin`, end from `until` on, linear in between
    Step(before, after, at)           before for k < at, after from `at` on
    Cosine(start, end, until)         end + (start - end) (1 + cos(pi min(k, until) / until)) / 2
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import torch


def _real(x, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {x!r}")
    return float(x)


def _iteration(k, name: str = "iteration") -> int:
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise ValueError(f"{name}: expected an integer >= 0, got {k!r}")
    return k


class Schedule:
    """A weight lambda(k) of the iteration k >= 0."""

    def __call__(self, k: int) -> float:
        raise NotImplementedError


class Constant(Schedule):
    def __init__(self, value: float):
        self.value = _real(value, "value")

    def __call__(self, k: int) -> float:
        _iteration(k)
        return self.value

    def __repr__(self) -> str:
        return f"Constant({self.value:g})"


class Linear(Schedule):
    """From `start` (up to iteration `begin`) to `end` (from `until` on), linear in between."""

    def __init__(self, start: float, end: float, until: int, begin: int = 0):
        self.start, self.end = _real(start, "start"), _real(end, "end")
        self.begin, self.until = _iteration(begin, "begin"), _iteration(until, "until")
        if self.until <= self.begin:
            raise ValueError(f"until: expected an iteration after begin = {begin}, got {until!r}")

    def __call__(self, k: int) -> float:
        a = min(max((_iteration(k) - self.begin) / (self.until - self.begin), 0.0), 1.0)
        return self.start + a * (self.end - self.start)

    def __repr__(self) -> str:
        return f"Linear({self.start:g} -> {self.end:g}, iterations {self.begin}..{self.until})"


class Step(Schedule):
    """`before` for iterations k < at, `after` from `at` on."""

    def __init__(self, before: float, after: float, at: int):
        self.before, self.after, self.at = _real(before, "before"), _real(after, "after"), _iteration(at, "at")

    def __call__(self, k: int) -> float:
        return self.before if _iteration(k) < self.at else self.after

    def __repr__(self) -> str:
        return f"Step({self.before:g} -> {self.after:g} at {self.at})"


class Cosine(Schedule):
    """Half a cosine from `start` (iteration 0) to `end` (iteration `until` and after)."""

    def __init__(self, start: float, end: float, until: int):
        self.start, self.end, self.until = _real(start, "start"), _real(end, "end"), _iteration(until, "until")
        if self.until == 0:
            raise ValueError("until: expected an iteration > 0")

    def __call__(self, k: int) -> float:
        a = min(_iteration(k), self.until) / self.until
        return self.end + (self.start - self.end) * 0.5 * (1 + math.cos(math.pi * a))

    def __repr__(self) -> str:
        return f"Cosine({self.start:g} -> {self.end:g} by {self.until})"


def as_schedule(weight: float | Schedule, name: str) -> Schedule:
    if isinstance(weight, Schedule):
        return weight
    try:
        return Constant(weight)
    except ValueError:
        raise ValueError(f"{name}: expected a number or an ir.losses Schedule, got {weight!r}") from None


class Objective:
    """L(k) = sum_t lambda_t(k) L_t(*args, **kwargs) over named terms.

    terms: {name: (loss, weight)}, loss a callable returning a scalar tensor, weight a number or a Schedule.
    Calling the objective with (k, *args, **kwargs) evaluates every term with the same arguments (a term whose
    weight is 0 at k is evaluated without a graph, for the log), returns L(k), and appends to `history` one
    record {"iteration": k, "total": L, "terms": {name: L_t}, "weights": {name: lambda_t}}.
    """

    def __init__(self, terms: Mapping[str, tuple[Callable[..., torch.Tensor], float | Schedule]]):
        if not isinstance(terms, Mapping) or not terms:
            raise ValueError("terms: expected a non-empty dict {name: (loss, weight)}")
        self.terms: dict[str, tuple[Callable[..., torch.Tensor], Schedule]] = {}
        for name, spec in terms.items():
            if not isinstance(spec, tuple) or len(spec) != 2 or not callable(spec[0]):
                raise ValueError(f"terms[{name!r}]: expected a pair (loss callable, weight or Schedule), got "
                                 f"{spec!r}")
            self.terms[str(name)] = (spec[0], as_schedule(spec[1], f"terms[{name!r}] weight"))
        self.history: list[dict] = []

    def weights(self, k: int) -> dict[str, float]:
        return {name: schedule(k) for name, (_, schedule) in self.terms.items()}

    def __call__(self, k: int, *args, **kwargs) -> torch.Tensor:
        total, values, lam = self._evaluate(k, *args, **kwargs)
        self.history.append({"iteration": k, "total": float(total.detach()), "terms": values, "weights": lam})
        return total

    def value(self, k: int, *args, **kwargs) -> torch.Tensor:
        """L(k) as a call gives it, without a record in `history` (a second evaluation in one iteration)."""
        return self._evaluate(k, *args, **kwargs)[0]

    def _evaluate(self, k: int, *args, **kwargs) -> tuple[torch.Tensor, dict[str, float], dict[str, float]]:
        lam = self.weights(_iteration(k))
        total, values = None, {}
        for name, (loss, _) in self.terms.items():
            if lam[name] == 0:
                with torch.no_grad():
                    values[name] = float(loss(*args, **kwargs))
                continue
            value = loss(*args, **kwargs)
            if not isinstance(value, torch.Tensor) or value.numel() != 1:
                raise ValueError(f"terms[{name!r}]: the loss must return a scalar tensor, got {value!r}")
            if not bool(torch.isfinite(value.detach()).all()):
                raise ValueError(f"terms[{name!r}]: the loss is not finite ({float(value)}) at iteration {k}")
            values[name] = float(value.detach())
            total = lam[name] * value if total is None else total + lam[name] * value
        if total is None:
            raise ValueError(f"every weight is 0 at iteration {k}: nothing to minimise")
        return total, values, lam
