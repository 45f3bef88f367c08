"""Jacobian sources on synthetic feature maps without a renderer: least squares over perturbation designs,
central differences, the learned regressor's trust policy and its render accounting."""

import pytest
import torch

from invrender.jacobian import (
    CentralDifferenceJacobian,
    JacobianEstimate,
    LearnedJacobian,
    LeastSquaresJacobian,
    PerturbationDesign,
    pose_steps,
)
from invrender.optim import LeastSquaresProblem, vector_manifold

P, M = 4, 30
A = torch.randn(M, P, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
X0 = torch.tensor([0.3, -1.0, 2.0, 0.5], dtype=torch.float64)
MAGNITUDES = torch.tensor([1e-3, 2e-3, 1e-2, 5e-4])


pytestmark = pytest.mark.usefixtures("one_thread")


def linear_problem(matrix: torch.Tensor = A) -> LeastSquaresProblem:
    """f(x) = A x + b over R^P: J = A exactly."""
    b = torch.linspace(-1, 1, matrix.shape[0], dtype=torch.float64)
    return LeastSquaresProblem(lambda x: x @ matrix.T + b, vector_manifold(matrix.shape[1]),
                               torch.zeros(matrix.shape[0], dtype=torch.float64))


def f0_of(problem, x):
    return problem.features_at(x, torch.zeros(1, problem.num_params))[0]


@pytest.mark.parametrize("kind,n_s", [("axes", P), ("symmetric", 2 * P), ("random", 7)])
def test_least_squares_recovers_linear_map(kind, n_s):
    problem = linear_problem()
    f0 = f0_of(problem, X0)
    source = LeastSquaresJacobian(PerturbationDesign(MAGNITUDES, kind, num_random=7, seed=1))
    est = source(problem, X0, f0)
    assert isinstance(est, JacobianEstimate) and est.J.shape == (M, P) and not est.predicted
    torch.testing.assert_close(est.J, A, rtol=0, atol=1e-5)
    assert est.renders == n_s and problem.renders == 1 + n_s                     # one batch of N_s views


def test_custom_design_and_central_differences_recover_linear_map():
    problem = linear_problem()
    f0 = f0_of(problem, X0)
    D = torch.tensor([[1, 0, 0, 0], [1, 1, 0, 0], [0, 1, 1, 0], [0, 0, 1, 1], [1, 1, 1, 1]], dtype=torch.float64)
    est = LeastSquaresJacobian(PerturbationDesign.from_deltas(1e-3 * D))(problem, X0, f0)
    torch.testing.assert_close(est.J, A, rtol=0, atol=1e-5)
    est = CentralDifferenceJacobian(MAGNITUDES)(problem, X0, f0)
    torch.testing.assert_close(est.J, A, rtol=0, atol=1e-5)
    assert est.renders == 2 * P


def test_symmetric_design_equals_central_differences_on_a_nonlinear_map():
    """Regressing ±h e_k on f_i − f_0 gives (f(+h) − f(−h)) / 2h exactly; forward differences are O(h) off."""
    W = torch.randn(M, P, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    problem = LeastSquaresProblem(lambda x: torch.sin(x @ W.T) + (x @ W.T) ** 2, vector_manifold(P),
                                  torch.zeros(M, dtype=torch.float64))
    f0 = f0_of(problem, X0)
    J_exact = torch.autograd.functional.jacobian(lambda x: torch.sin(W @ x) + (W @ x) ** 2, X0)
    J_sym = LeastSquaresJacobian(PerturbationDesign(MAGNITUDES, "symmetric"))(problem, X0, f0).J
    J_cen = CentralDifferenceJacobian(MAGNITUDES)(problem, X0, f0).J
    J_fwd = LeastSquaresJacobian(PerturbationDesign(MAGNITUDES, "axes"))(problem, X0, f0).J
    torch.testing.assert_close(J_sym, J_cen, rtol=0, atol=1e-9)
    err_sym, err_fwd = (J_sym - J_exact).norm(), (J_fwd - J_exact).norm()
    assert err_sym < 1e-3 * J_exact.norm() and err_sym < 0.05 * err_fwd


def test_rank_deficient_designs_raise():
    D = torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0]])   # misses DoF 3
    with pytest.raises(ValueError, match="design"):
        LeastSquaresJacobian(PerturbationDesign.from_deltas(1e-3 * D))
    with pytest.raises(ValueError, match="design"):
        LeastSquaresJacobian(PerturbationDesign.from_deltas(torch.tensor([[1e-3, 1e-3, 1e-3, 1e-3]] * 6)))
    with pytest.raises(ValueError, match="num_random"):
        PerturbationDesign(MAGNITUDES, "random", num_random=P - 1)
    with pytest.raises(ValueError, match="magnitudes"):
        PerturbationDesign(torch.tensor([1e-3, 0.0, 1e-3, 1e-3]))
    with pytest.raises(ValueError, match="kind"):
        PerturbationDesign(MAGNITUDES, "sobol")
    with pytest.raises(ValueError, match="steps"):
        CentralDifferenceJacobian(torch.tensor([1e-3, -1e-3]))
    with pytest.raises(ValueError, match="design"):
        LeastSquaresJacobian(PerturbationDesign(MAGNITUDES[:3]))(linear_problem(), X0, f0_of(linear_problem(), X0))


def test_random_design_is_reproducible_and_scaled_per_dof():
    d1 = PerturbationDesign(MAGNITUDES, "random", num_random=4000, seed=3).deltas()
    d2 = PerturbationDesign(MAGNITUDES, "random", num_random=4000, seed=3).deltas()
    assert torch.equal(d1, d2)
    rms = d1.pow(2).mean(0).sqrt()
    torch.testing.assert_close(rms, MAGNITUDES.double(), rtol=0.05, atol=0)     # each DoF moves by m_k (RMS)
    steps = pose_steps(distance=4.0)
    assert steps[:3].eq(1e-3).all() and torch.allclose(steps[3:], torch.full((3,), 4e-3, dtype=torch.float64))


def test_learned_jacobian_trust_policy():
    problem = linear_problem()
    f0 = f0_of(problem, X0)
    learned = LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(MAGNITUDES)), check_every=2,
                              optimistic=False)
    est = learned(problem, X0, f0)                       # nothing learnt yet: the base renders
    assert est.renders == P and not est.predicted
    learned.step_result(True)
    x1 = X0 + 0.1
    est = learned(problem, x1, f0_of(problem, x1))      # no validation yet: the base again, validating J_pred
    assert est.renders == P and learned.validation_errors[-1] < 1e-6
    learned.step_result(True)
    for _ in range(2):                                   # validated and the last step decreased the cost: trusted
        x1 = x1 + 0.1
        est = learned(problem, x1, f0_of(problem, x1))
        assert est.renders == 0 and est.predicted
        torch.testing.assert_close(est.J, A, rtol=0, atol=1e-5)
        learned.step_result(True)
    est = learned(problem, x1, f0_of(problem, x1))      # check_every = 2 predictions: forced check
    assert est.renders == P
    learned.step_result(True)
    assert learned(problem, x1, f0_of(problem, x1)).predicted
    learned.step_result(False)                           # a failed step with a prediction: back to the base
    assert learned(problem, x1, f0_of(problem, x1)).renders == P
    assert (learned.base_calls, learned.predictions) == (4, 3)


def test_optimistic_learned_jacobian_trusts_its_first_anchor():
    problem = linear_problem()
    learned = LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(MAGNITUDES)), check_every=2)
    assert learned(problem, X0, f0_of(problem, X0)).renders == P             # nothing learnt yet
    learned.step_result(True)
    x1 = X0 + 0.1
    est = learned(problem, x1, f0_of(problem, x1))                        # no validation yet, but trusted
    assert est.predicted and est.renders == 0
    torch.testing.assert_close(est.J, A, rtol=0, atol=1e-5)
    learned.step_result(False)                                            # the guess failed: back to the base
    assert learned(problem, x1, f0_of(problem, x1)).renders == P and learned.validation_errors[-1] < 1e-6


def test_learned_jacobian_learns_the_change_of_a_varying_jacobian():
    """f(x) = A x + ½ (xᵀ x) c: J(x) = A + c xᵀ varies linearly. After a few base calls along a path, G_w's
    prediction beats the nearest anchor alone."""
    c = torch.linspace(0.5, 2.0, M, dtype=torch.float64)
    problem = LeastSquaresProblem(lambda x: x @ A.T + 0.5 * (x * x).sum(-1, keepdim=True) * c, vector_manifold(P),
                                  torch.zeros(M, dtype=torch.float64))
    learned = LearnedJacobian(CentralDifferenceJacobian(torch.full((P,), 1e-4)), threshold=1e-9)
    path = [X0 + 0.05 * k * torch.tensor([1.0, -0.5, 0.3, 0.8], dtype=torch.float64) for k in range(6)]
    for x in path:
        learned(problem, x, f0_of(problem, x))
    x_new = X0 + 0.05 * 6.5 * torch.tensor([1.0, -0.5, 0.3, 0.8], dtype=torch.float64)
    J_true = A + c[:, None] * x_new[None, :]
    J_anchor = A + c[:, None] * path[-1][None, :]
    J_pred = learned.predict(f0_of(problem, x_new))
    assert (J_pred - J_true).norm() < 0.5 * (J_anchor - J_true).norm()
    assert learned.validation_errors[-1] < learned.validation_errors[0]


def test_learned_jacobian_resets_when_feature_length_changes():
    learned = LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(MAGNITUDES)))
    small = linear_problem(A[:10])
    for problem in (linear_problem(), small):
        est = learned(problem, X0, f0_of(problem, X0))
        assert est.renders == P and est.J.shape == (problem.f_ref().numel(), P)
        learned.step_result(True)
    with pytest.raises(ValueError, match="base"):
        LearnedJacobian(object())
    with pytest.raises(ValueError, match="threshold"):
        LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(MAGNITUDES)), threshold=0.0)


def test_an_added_anchor_is_trusted_at_once():
    problem = linear_problem()
    f0 = f0_of(problem, X0)
    learned = LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(MAGNITUDES)))
    learned.add_anchor(f0, A)
    est = learned(problem, X0, f0)
    assert est.predicted and est.renders == 0
    torch.testing.assert_close(est.J, A)
    with pytest.raises(ValueError, match="J: expected"):
        learned.add_anchor(f0, A[:5])


def _blob_images(x: torch.Tensor, size: int = 32) -> torch.Tensor:
    """A Gaussian blob at (x0, x1) px with radius x2 px [B, H, W, 1]: a smooth image of 3 parameters."""
    x = x.reshape(-1, 3)
    g = torch.arange(size, dtype=torch.float64) + 0.5
    v, u = g[None, :, None], g[None, None, :]
    r2 = (u - x[:, 0, None, None]) ** 2 + (v - x[:, 1, None, None]) ** 2
    return torch.exp(-r2 / (2 * x[:, 2, None, None] ** 2))[..., None]


def test_a_coarse_level_batch_seeds_the_finer_level():
    """SeedsFinerLevels: the coarse level's perturbed renders, featurised at the fine level, give the fine J by
    the same least squares, so the fine level's first Jacobian is a prediction costing no render."""
    from invrender.features import DenseFeatures
    from invrender.jacobian.learned import SeedsFinerLevels
    from invrender.optim import RenderedProblem

    x = torch.tensor([15.0, 17.0, 4.0], dtype=torch.float64)
    design = PerturbationDesign(torch.tensor([0.5, 0.5, 0.25]), "symmetric")
    extractors = [DenseFeatures("intensity", level=1), DenseFeatures("intensity", level=0)]
    for e in extractors:
        e.set_reference(_blob_images(torch.tensor([16.0, 16.0, 4.5], dtype=torch.float64))[0])
    coarse, fine = (RenderedProblem(_blob_images, e, vector_manifold(3)) for e in extractors)
    learned_fine = LearnedJacobian(LeastSquaresJacobian(design))
    source = SeedsFinerLevels(LearnedJacobian(LeastSquaresJacobian(design)), [(extractors[1], learned_fine)])
    assert source(coarse, x, f0_of(coarse, x)).renders == 6
    f0_fine = f0_of(fine, x)
    J_fine = LeastSquaresJacobian(design)(fine, x, f0_fine).J                    # measured at the fine level
    est = learned_fine(fine, x, f0_fine)
    assert est.predicted and est.renders == 0
    torch.testing.assert_close(est.J, J_fine, rtol=1e-6, atol=1e-9)
    assert float(J_fine.norm()) > 0.1                                            # the blob's image moves
