"""Laplacian-preconditioned mesh updates (Nicolet, Jacobson, Jakob 2021, "Large Steps in Inverse Rendering of
Geometry"): optimise u = (I + lambda L) v instead of the vertex positions v [V, 3], and map back with

    v = (I + lambda L)^-1 u,

L = D - A the combinatorial Laplacian of the mesh's edge graph (D the vertex degrees, A the adjacency). A gradient
step on u moves v by (I + lambda L)^-1 (I + lambda L)^-1 dE/dv: the step's high frequencies are damped by up to
(1 + lambda 4 max deg)^-2, so a large step deforms the surface smoothly instead of crumpling it. M = I + lambda L is
symmetric positive definite and sparse; it is factorised once (scipy's sparse LU; the package `largesteps` uses a
Cholesky factorisation through `cholespy`, one more compiled dependency for the same solves) and each map back is a
pair of triangular solves, with the same solve in the backward pass (M is symmetric).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from ..losses.regularizers import mesh_edges


class _Solve(torch.autograd.Function):
    """x = M^-1 u, with dL/du = M^-1 dL/dx (M symmetric)."""

    @staticmethod
    def forward(ctx, u: torch.Tensor, factor) -> torch.Tensor:
        ctx.factor = factor
        return torch.from_numpy(factor.solve(u.detach().double().numpy())).to(u.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return torch.from_numpy(ctx.factor.solve(grad.detach().double().numpy())).to(grad.dtype), None


class LaplacianParametrization:
    """The map between vertices v [V, 3] and the optimised variable u = (I + lambda L) v of a mesh (faces [F, 3]).

    lam > 0: the smoothing weight, larger for smoother steps (tune it with the mesh's resolution). `to_u(v)` gives
    the variable to hand the optimiser (make it a leaf that requires gradients), `to_v(u)` the vertices to render,
    differentiable in u.
    """

    def __init__(self, faces: torch.Tensor, num_vertices: int, lam: float = 19.0):
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not math.isfinite(lam) or lam <= 0:
            raise ValueError(f"lam: expected a finite smoothing weight > 0, got {lam!r}")
        if not isinstance(num_vertices, int) or num_vertices < 3:
            raise ValueError(f"num_vertices: expected an integer >= 3, got {num_vertices!r}")
        if (not isinstance(faces, torch.Tensor) or faces.dim() != 2 or faces.shape[1] != 3 or faces.shape[0] == 0
                or faces.is_floating_point() or int(faces.min()) < 0 or int(faces.max()) >= num_vertices):
            raise ValueError(f"faces: expected a non-empty integer tensor [F, 3] of indices below {num_vertices}")
        edges = mesh_edges(faces.long(), num_vertices)[0].numpy()
        i, j = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
        A = scipy.sparse.coo_matrix((np.ones(i.shape[0]), (i, j)), shape=(num_vertices, num_vertices)).tocsc()
        degree = np.asarray(A.sum(axis=1)).ravel()
        L = scipy.sparse.diags(degree) - A
        self.lam = float(lam)
        self.M = (scipy.sparse.identity(num_vertices) + self.lam * L).tocsc()
        self._factor = scipy.sparse.linalg.splu(self.M)

    def to_u(self, vertices: torch.Tensor) -> torch.Tensor:
        """u = (I + lambda L) v [V, 3], detached: the leaf to optimise."""
        v = vertices.detach()
        if v.dim() != 2 or v.shape != (self.M.shape[0], 3):
            raise ValueError(f"vertices: expected [{self.M.shape[0]}, 3], got {list(v.shape)}")
        return torch.from_numpy(self.M @ v.double().numpy()).to(v.dtype)

    def to_v(self, u: torch.Tensor) -> torch.Tensor:
        """v = (I + lambda L)^-1 u [V, 3], differentiable in u."""
        if not isinstance(u, torch.Tensor) or u.shape != (self.M.shape[0], 3):
            got = list(u.shape) if isinstance(u, torch.Tensor) else type(u).__name__
            raise ValueError(f"u: expected [{self.M.shape[0]}, 3], got {got}")
        return _Solve.apply(u, self._factor)


class UniformAdam(torch.optim.Optimizer):
    """Adam with one second-moment scale per tensor (Nicolet et al. 2021, section 5): the update of u is

        m <- b1 m + (1 - b1) g,   s <- b2 s + (1 - b2) g^2,   u <- u - lr m_hat / (sqrt(max s_hat) + eps),

    the hats Adam's bias corrections. Plain Adam divides each coordinate by its own sqrt(s), which makes every
    vertex of the parametrisation step about lr whatever its gradient, and so re-injects the high frequencies
    (and the Monte Carlo noise of weakly observed vertices) that u = (I + lambda L) v exists to damp; dividing
    by the largest keeps the step a smooth field over the surface."""

    def __init__(self, params, lr: float = 1e-2, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if not lr > 0:
            raise ValueError(f"lr: expected a learning rate > 0, got {lr!r}")
        if not (0 <= betas[0] < 1 and 0 <= betas[1] < 1):
            raise ValueError(f"betas: expected two values in [0, 1), got {betas!r}")
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):
        loss = None if closure is None else closure()
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros(())
                    state["m"] = torch.zeros_like(p)
                    state["s"] = torch.zeros_like(p)
                state["step"] += 1
                k = float(state["step"])
                state["m"].mul_(b1).add_(p.grad, alpha=1 - b1)
                state["s"].mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                m_hat = state["m"] / (1 - b1 ** k)
                s_max = float(state["s"].max()) / (1 - b2 ** k)
                p.sub_(group["lr"] * m_hat / (math.sqrt(s_max) + group["eps"]))
        return loss
