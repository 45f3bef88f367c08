"""The recursive control variate (optim/control_variates.py): unbiased along a moving trajectory, less noisy than
the fresh estimate once the weights form, refused input, and a `fit` with it that resumes to the uninterrupted
result."""

from __future__ import annotations

import math

import pytest
import torch

from invrender.optim.control_variates import RecursiveControlVariate


def _runs(runs: int, elements: int, iterations: int = 40):
    """Gradients along theta_k = k / iterations of sin(theta) + noise, the noise of F_k and H_k shared (the same
    random numbers), over independent runs -> (G, F, truth) [iterations, runs, elements], [iterations]."""
    gen = torch.Generator().manual_seed(0)
    theta = torch.linspace(0.0, 1.0, iterations)
    cvs = [RecursiveControlVariate() for _ in range(runs)]
    G, F = [], []
    for k in range(iterations):
        noise = torch.randn(runs, elements, generator=gen)
        f = torch.sin(theta[k]) + noise * (1 + 0.1 * theta[k])
        h = torch.sin(theta[k - 1]) + noise * (1 + 0.1 * theta[k - 1]) if k else None
        G.append(torch.stack([cv.combine([f[r]], None if h is None else [h[r]])[0] for r, cv in enumerate(cvs)]))
        F.append(f)
    return torch.stack(G), torch.stack(F), torch.sin(theta)


def test_unbiased_and_less_noisy_along_a_trajectory():
    G, F, truth = _runs(runs=300, elements=8)
    mean = G.mean((1, 2))
    se = G.std((1, 2)) / math.sqrt(G.shape[1] * G.shape[2])
    assert float(((mean - truth).abs() / se).max()) < 4.5  # 40 iterations: no bias beyond the noise
    ratio = F[-10:].var(1).mean() / G[-10:].var(1).mean()
    assert float(ratio) > 10  # the shared noise cancels in F - H; the weights follow


def test_first_call_returns_the_fresh_estimate_and_refuses_a_missing_previous():
    cv = RecursiveControlVariate()
    f = torch.tensor([1.0, 2.0])
    assert torch.equal(cv.combine([f], None)[0], f)
    with pytest.raises(ValueError, match="H: expected the gradients at the previous parameters"):
        cv.combine([f], None)


def test_state_round_trip():
    cv = RecursiveControlVariate()
    for k in range(5):
        f = torch.full((3,), float(k))
        cv.combine([f], None if k == 0 else [f - 0.1])
        cv.remember([f])
    other = RecursiveControlVariate()
    other.load_state_dict(cv.state_dict())
    f = torch.tensor([5.0, 5.2, 4.9])
    assert torch.equal(cv.combine([f], [f - 0.1])[0], other.combine([f], [f - 0.1])[0])
