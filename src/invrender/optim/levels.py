"""Coarse-to-fine solving: one least-squares problem per pyramid level, coarse first, each level starting from
the previous level's result."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from .jacobian_source import JacobianSource
from .lm import SolveResult, levenberg_marquardt
from .problem import LeastSquaresProblem


def solve_coarse_to_fine(problems: Sequence[LeastSquaresProblem], x0: Any,
                         jacobian: JacobianSource | Sequence[JacobianSource], total_iters: int | None = None,
                         **options: Any) -> SolveResult:
    """Run `levenberg_marquardt` on each of `problems` (coarse first) from the previous level's x.

    jacobian: one source for all levels, or one per level; options: passed to every level (max_iters, eps, ...).
    total_iters: a budget of trial steps over all levels (None: max_iters per level): a level may use what the
    levels before it left, less 2 for each finer level still to come (and never more than max_iters).
    Returns the last level's x and convergence, the summed iterations and renders (and Jacobian renders), and
    the histories
    concatenated, each record with its `level` and its iteration, renders and seconds counted from the start.
    A level that does not converge (or diverges) hands its best x on; its message is kept in the history.
    """
    if isinstance(problems, LeastSquaresProblem) or len(problems) == 0:
        raise ValueError("problems: expected a non-empty list of LeastSquaresProblem, coarse first")
    sources = [jacobian] * len(problems) if isinstance(jacobian, JacobianSource) else list(jacobian)
    if len(sources) != len(problems):
        raise ValueError(f"jacobian: expected one source or {len(problems)} (one per level), got {len(sources)}")
    if total_iters is not None and not (isinstance(total_iters, int) and total_iters >= len(problems)):
        raise ValueError(f"total_iters: expected None or an integer >= {len(problems)} (one per level), "
                         f"got {total_iters!r}")
    x, history, iterations, renders, jacobian_renders, seconds = x0, [], 0, 0, 0, 0.0
    result = None
    for level, (problem, source) in enumerate(zip(problems, sources)):
        level_options = dict(options)
        if total_iters is not None:
            finer = len(problems) - 1 - level
            budget = max(1, total_iters - iterations - 2 * finer)
            level_options["max_iters"] = min(options.get("max_iters", budget), budget)
        result = levenberg_marquardt(problem, x, source, **level_options)
        for entry in result.history:
            history.append({**entry, "level": level, "iteration": entry["iteration"] + iterations,
                             "renders": entry["renders"] + renders, "seconds": entry["seconds"] + seconds,
                             "message": result.message})
        x = result.x
        iterations += result.iterations
        renders += result.renders
        jacobian_renders += result.jacobian_renders
        seconds = history[-1]["seconds"] if history else seconds
    return SolveResult(x=x, converged=result.converged, iterations=iterations, renders=renders,
                       history=history, message=result.message, jacobian_renders=jacobian_renders)
