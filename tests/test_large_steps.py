"""ir.optim.LaplacianParametrization: v = (I + lambda L)^-1 u, its gradient, and the smooth steps it gives."""

from __future__ import annotations

import pytest
import torch

import invrender as ir
from invrender.losses.regularizers import mesh_edges
from invrender.models import icosphere


def test_round_trip_and_the_matrix_by_hand():
    # a single triangle: every vertex has degree 2, L = [[2, -1, -1], [-1, 2, -1], [-1, -1, 2]]
    P = ir.optim.LaplacianParametrization(torch.tensor([[0, 1, 2]]), 3, lam=0.5)
    assert torch.allclose(torch.tensor(P.M.toarray()), torch.tensor([[2.0, -0.5, -0.5], [-0.5, 2.0, -0.5],
                                                                     [-0.5, -0.5, 2.0]], dtype=torch.float64))
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    assert torch.allclose(P.to_v(P.to_u(v)), v)


def test_gradient_against_central_differences():
    mesh = icosphere(1)
    P = ir.optim.LaplacianParametrization(mesh.faces, mesh.vertices.shape[0], lam=5.0)
    u = P.to_u(mesh.vertices.double()).requires_grad_(True)
    w = torch.randn(u.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: (P.to_v(x) * w).sum() + (P.to_v(x) ** 2).sum(), (u,), eps=1e-6,
                                    atol=1e-7)


def test_a_step_on_u_moves_the_vertices_smoothly():
    """A gradient that pulls one vertex moves its neighbours with it when the step is taken on u: the spike
    spreads out, and the step's uniform Laplacian energy (at the same step length in v) is far below a plain
    step's."""
    mesh = icosphere(2)
    V, F = mesh.vertices.double(), mesh.faces
    P = ir.optim.LaplacianParametrization(F, V.shape[0], lam=10.0)
    pull = torch.zeros_like(V)
    pull[0] = V[0]  # dE/dv: outward at vertex 0 only
    u = P.to_u(V).requires_grad_(True)
    (P.to_v(u) * pull).sum().backward()
    step = P.to_v(u.detach() + u.grad) - V
    step, plain = step / step.norm(), pull / pull.norm()
    edges = mesh_edges(F, V.shape[0])[0]
    neighbours = edges[(edges == 0).any(1)].flatten().unique()
    assert float(step[neighbours[neighbours != 0]].norm(dim=-1).min()) > 0.5 * float(step[0].norm())
    assert float(plain[neighbours[neighbours != 0]].norm(dim=-1).max()) == 0.0
    assert float(ir.losses.uniform_laplacian(step, F)) < 0.01 * float(ir.losses.uniform_laplacian(plain, F))


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="lam: expected a finite smoothing weight > 0"):
        ir.optim.LaplacianParametrization(torch.tensor([[0, 1, 2]]), 3, lam=0.0)
    with pytest.raises(ValueError, match="faces: expected a non-empty integer tensor"):
        ir.optim.LaplacianParametrization(torch.tensor([[0, 1, 3]]), 3)
    P = ir.optim.LaplacianParametrization(torch.tensor([[0, 1, 2]]), 3)
    with pytest.raises(ValueError, match=r"u: expected \[3, 3\]"):
        P.to_v(torch.zeros(4, 3))


def test_uniform_adam_scales_every_coordinate_by_the_largest_second_moment():
    from invrender.optim import UniformAdam

    x = torch.zeros(2, requires_grad=True)
    opt = UniformAdam([x], lr=0.1)
    x.grad = torch.tensor([1.0, 0.01])
    opt.step()
    # Adam would step (-0.1, -0.1): each coordinate by its own scale; the uniform step keeps the ratio
    assert torch.allclose(x.detach(), torch.tensor([-0.1, -0.001]), rtol=1e-5)
    y = torch.tensor([3.0, -2.0], requires_grad=True)
    opt = UniformAdam([y], lr=0.05)
    for _ in range(300):  # a quadratic bowl: it converges
        opt.zero_grad()
        (y * y).sum().backward()
        opt.step()
    assert float(y.detach().abs().max()) < 0.05
    with pytest.raises(ValueError, match="lr: expected"):
        UniformAdam([y], lr=0.0)
