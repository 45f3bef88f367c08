"""Gauss-Newton / Levenberg-Marquardt on manifolds for f_ref ≈ f(x), with any renderer and Jacobian source."""

from .levels import solve_coarse_to_fine
from .lm import SolveResult, levenberg_marquardt
from .manifold import Manifold, pose_manifold, vector_manifold
from .problem import LeastSquaresProblem, RenderedProblem
from .robust import cauchy, huber, mad_scale, robust_loss

__all__ = ["LeastSquaresProblem", "Manifold", "RenderedProblem", "SolveResult", "cauchy", "huber",
           "levenberg_marquardt", "mad_scale", "pose_manifold", "robust_loss", "solve_coarse_to_fine",
           "vector_manifold"]
