"""ir.losses: each loss against a value computed by hand and its gradient against central differences; schedules
and the objective's weights and log."""

from __future__ import annotations

import math

import pytest
import torch

import invrender as ir
from invrender.losses.regularizers import _neighbour_mean, cotangent_weights
from invrender.models import icosphere

L = ir.losses
SQUARE_V = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=torch.float64)
SQUARE_F = torch.tensor([[0, 1, 2], [0, 2, 3]])


def _images(seed: int = 0, shape=(13, 14, 3)):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=g, dtype=torch.float64), torch.rand(shape, generator=g, dtype=torch.float64))


def test_photometric_values_by_hand_with_a_mask():
    R = torch.tensor([[[0.0], [0.5]], [[1.0], [0.2]]], dtype=torch.float64)  # [2, 2, 1]
    I = torch.tensor([[[0.1], [0.1]], [[0.4], [0.2]]], dtype=torch.float64)
    r = [0.1, 0.4, 0.6, 0.0]
    assert float(L.l1(R, I)) == pytest.approx(sum(r) / 4)
    assert float(L.l2(R, I)) == pytest.approx(sum(x * x for x in r) / 4)
    rho = [0.5 * x * x if x <= 0.3 else 0.3 * (x - 0.15) for x in r]
    assert float(L.huber(R, I, delta=0.3)) == pytest.approx(sum(rho) / 4)
    mask = torch.tensor([[True, False], [True, True]])
    assert float(L.l1(R, I, mask)) == pytest.approx((0.1 + 0.6 + 0.0) / 3)
    weights = torch.tensor([[1.0, 3.0], [0.0, 0.0]])
    assert float(L.l2(R, I, weights)) == pytest.approx((0.01 + 3 * 0.16) / 4)


def test_ssim_of_constant_images_and_of_an_image_with_itself():
    a, b = 0.3, 0.7
    R, I = torch.full((12, 12, 3), a, dtype=torch.float64), torch.full((12, 12, 3), b, dtype=torch.float64)
    C1 = 0.01 ** 2
    assert float(L.ssim(R, I)) == pytest.approx((2 * a * b + C1) / (a * a + b * b + C1))
    X, _ = _images()
    assert float(L.ssim(X, X)) == pytest.approx(1.0)
    assert float(L.ssim_loss(X, X)) == pytest.approx(0.0, abs=1e-12)
    assert L.ssim_map(X, X).shape == (3, 4, 3)  # valid 11 x 11 windows of a 13 x 14 image


MASK = torch.rand(12, 12, generator=torch.Generator().manual_seed(5)) > 0.3


@pytest.mark.parametrize("loss", [L.l1, L.l2, lambda r, i: L.huber(r, i, delta=0.2), L.ssim,
                                  lambda r, i: L.ssim(r, i, mask=MASK)])
def test_photometric_gradients_against_central_differences(loss):
    R, I = _images(1, shape=(12, 12, 1))
    R = (R + 1e-3 * torch.rand_like(R)).requires_grad_(True)  # away from the kinks of |r|
    assert torch.autograd.gradcheck(lambda x: loss(x, I), (R,), eps=1e-6, atol=1e-6, fast_mode=True)


def test_photometric_errors_name_the_argument():
    R, I = _images()
    with pytest.raises(ValueError, match="target: expected the rendered image's shape"):
        L.l1(R, I[:-1])
    with pytest.raises(ValueError, match="mask: expected a tensor of the image's pixel shape"):
        L.l2(R, I, torch.ones(13, 14, 3))
    with pytest.raises(ValueError, match="mask: selects no pixel"):
        L.l1(R, I, torch.zeros(13, 14, dtype=torch.bool))
    with pytest.raises(ValueError, match="delta: expected a finite threshold > 0"):
        L.huber(R, I, delta=0)
    with pytest.raises(ValueError, match="window"):
        L.ssim(R[:5, :5], I[:5, :5])


def test_regularizers_on_a_unit_square_by_hand():
    V, F = SQUARE_V, SQUARE_F
    # neighbours: 0 -> {1, 2, 3}, 1 -> {0, 2}, 2 -> {0, 1, 3}, 3 -> {0, 2}
    assert float(L.uniform_laplacian(V, F)) == pytest.approx((8 / 9 + 0.5 + 8 / 9 + 0.5) / 4)
    # cotangent weights: the diagonal faces two right angles (w = 0), each side one 45-degree angle (w = 1/2)
    assert float(L.cotangent_laplacian(V, F)) == pytest.approx(0.5)
    assert float(L.edge_length(V, F)) == pytest.approx((4 + 2) / 5)
    assert float(L.edge_length(V, F, target=1.0)) == pytest.approx((math.sqrt(2) - 1) ** 2 / 5)
    assert float(L.normal_consistency(V, F)) == pytest.approx(0.0, abs=1e-12)
    folded = V.clone()
    folded[3, 2] = 1.0  # face (0, 2, 3) turns to the normal (1, -1, 1) / sqrt 3
    assert float(L.normal_consistency(folded, F)) == pytest.approx(1 - 1 / math.sqrt(3))


def test_regularizer_gradients_against_central_differences():
    mesh = icosphere(1)
    g = torch.Generator().manual_seed(3)
    V = (mesh.vertices.double() + 0.05 * torch.randn(mesh.vertices.shape, generator=g, dtype=torch.float64))
    V.requires_grad_(True)
    F = mesh.faces
    for loss in (L.uniform_laplacian, L.normal_consistency, lambda v, f: L.edge_length(v, f, 0.3)):
        assert torch.autograd.gradcheck(lambda v, loss=loss: loss(v, F), (V,), eps=1e-6, atol=1e-6)
    # the cotangent Laplacian holds its weights fixed: its gradient is that of the fixed-weight quadratic form
    edges, w = cotangent_weights(V, F)
    assert torch.autograd.gradcheck(lambda v: (_neighbour_mean(v, edges, w) ** 2).sum(-1).mean(), (V,), eps=1e-6,
                                    atol=1e-6)
    grad, = torch.autograd.grad(L.cotangent_laplacian(V, F), V)
    grad_fixed, = torch.autograd.grad((_neighbour_mean(V, edges, w) ** 2).sum(-1).mean(), V)
    assert torch.allclose(grad, grad_fixed)


def test_regularizer_errors_name_the_argument():
    with pytest.raises(ValueError, match=r"vertices: expected a tensor \[V, 3\]"):
        L.uniform_laplacian(SQUARE_V[:, :2], SQUARE_F)
    with pytest.raises(ValueError, match="faces: indices must lie in"):
        L.edge_length(SQUARE_V, SQUARE_F + 1)
    with pytest.raises(ValueError, match="target: expected an edge length >= 0"):
        L.edge_length(SQUARE_V, SQUARE_F, target=-1.0)


def test_sparsity_l1_and_l2_over_named_parameters():
    a = torch.tensor([1.0, -2.0], requires_grad=True)
    b = torch.tensor([[0.5]], requires_grad=True)
    assert L.sparsity({"a": a, "b": b}).item() == pytest.approx(3.5)
    assert L.sparsity([a, b], p=2).item() == pytest.approx(5.25)
    L.sparsity(a).backward()
    assert a.grad.tolist() == [1.0, -1.0]
    with pytest.raises(ValueError, match="p: expected 1"):
        L.sparsity(a, p=3)


def test_schedules():
    assert L.Constant(2.0)(0) == L.Constant(2.0)(10 ** 6) == 2.0
    ramp = L.Linear(1.0, 0.0, until=20, begin=10)
    assert [ramp(k) for k in (0, 10, 15, 20, 99)] == [1.0, 1.0, 0.5, 0.0, 0.0]
    step = L.Step(0.0, 3.0, at=5)
    assert (step(4), step(5)) == (0.0, 3.0)
    cos = L.Cosine(1.0, 0.1, until=10)
    assert cos(0) == pytest.approx(1.0) and cos(5) == pytest.approx(0.55) and cos(10) == cos(50) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="until: expected an iteration after begin"):
        L.Linear(1.0, 0.0, until=3, begin=3)
    with pytest.raises(ValueError, match="iteration: expected an integer >= 0"):
        ramp(-1)


def test_objective_weights_each_term_by_its_schedule_and_logs_all_terms():
    x = torch.tensor([0.5, -1.0], requires_grad=True)
    target = torch.zeros(2)
    objective = L.Objective({"data": (lambda v: ((v - target) ** 2).sum(), 1.0),
                             "sparse": (lambda v: L.sparsity(v), L.Step(0.0, 2.0, at=1))})
    total = objective(0, x)
    assert total.item() == pytest.approx(1.25)  # the sparsity weight is 0 at iteration 0
    total.backward()
    assert x.grad.tolist() == [1.0, -2.0]
    x.grad = None
    objective(1, x).backward()
    assert x.grad.tolist() == [1.0 + 2.0, -2.0 - 2.0]
    assert objective.history[0] == {"iteration": 0, "total": 1.25, "terms": {"data": 1.25, "sparse": 1.5},
                                    "weights": {"data": 1.0, "sparse": 0.0}}
    assert objective.history[1]["total"] == pytest.approx(1.25 + 3.0)
    with pytest.raises(ValueError, match=r"terms\['bad'\]: expected a pair"):
        L.Objective({"bad": lambda v: v})
    with pytest.raises(ValueError, match="not finite"):
        L.Objective({"nan": (lambda: torch.tensor(float("nan")), 1.0)})(0)


def test_perceptual_loss_vanishes_on_equal_images_and_its_gradient_matches_differences():
    try:
        loss = L.PerceptualLoss(layers=(1, 3), dtype=torch.float64)
    except ModuleNotFoundError as exc:
        pytest.skip(str(exc))
    g = torch.Generator().manual_seed(0)
    I = torch.rand(32, 32, 3, generator=g, dtype=torch.float64)
    R = (I + 0.2 * torch.rand(32, 32, 3, generator=g, dtype=torch.float64)).clamp(0.01, 0.99)  # off the kinks
    assert float(loss(I.clone(), I)) == pytest.approx(0.0, abs=1e-10)
    R.requires_grad_(True)
    value = loss(R, I)
    assert value.item() > 0
    grad, = torch.autograd.grad(value, R)
    direction = torch.zeros_like(R)
    direction[10:20, 10:20] = 1.0
    h = 1e-5
    with torch.no_grad():
        fd = (float(loss(R + h * direction, I)) - float(loss(R - h * direction, I))) / (2 * h)
    assert float((grad * direction).sum()) == pytest.approx(fd, rel=1e-4)
