"""Gauss-Newton / Levenberg-Marquardt on manifolds for f_ref ≈ f(x), with any renderer and any Jacobian source
(the JacobianSource interface is defined here; the sources live in invrender.jacobian); Adam and SGD over named
scene parameters (scene_optimizer), and the Laplacian parametrisation of mesh vertices for them."""

from .gradient import scene_optimizer
from .jacobian_source import JacobianEstimate, JacobianSource
from .large_steps import LaplacianParametrization, UniformAdam
from .levels import solve_coarse_to_fine
from .lm import SolveResult, levenberg_marquardt
from .manifold import Manifold, pose_manifold, vector_manifold
from .problem import LeastSquaresProblem, RenderedProblem
from .robust import cauchy, huber, mad_scale, robust_loss

__all__ = ["JacobianEstimate", "JacobianSource", "LaplacianParametrization", "LeastSquaresProblem", "Manifold",
           "RenderedProblem", "SolveResult", "cauchy", "huber", "levenberg_marquardt", "mad_scale", "pose_manifold",
           "robust_loss", "scene_optimizer", "solve_coarse_to_fine", "UniformAdam", "vector_manifold"]
