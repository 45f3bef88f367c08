"""Sources of the feature Jacobian J = ∂f/∂δ [M, P]: finite differences over perturbed renders and a learned
regressor trained online on them, behind one interface."""

from ..optim.jacobian_source import JacobianEstimate, JacobianSource
from .finite_diff import CentralDifferenceJacobian, LeastSquaresJacobian, PerturbationDesign, pose_steps
from .learned import LearnedJacobian

__all__ = ["CentralDifferenceJacobian", "JacobianEstimate", "JacobianSource", "LeastSquaresJacobian",
           "LearnedJacobian", "PerturbationDesign", "pose_steps"]
