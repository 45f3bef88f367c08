"""Levenberg-Marquardt / Gauss-Newton on synthetic "rendered" problems: Gaussian blobs at the pinhole projections
of 3D points placed by a pose (pure torch, so the exact Jacobian is available from autograd)."""

import math

import pytest
import torch

import invrender as ir
from invrender.jacobian import (
    CentralDifferenceJacobian,
    LearnedJacobian,
    LeastSquaresJacobian,
    PerturbationDesign,
    pose_steps,
)
from invrender.optim import (
    LeastSquaresProblem,
    RenderedProblem,
    huber,
    levenberg_marquardt,
    mad_scale,
    pose_manifold,
    robust_loss,
    solve_coarse_to_fine,
    vector_manifold,
)
from invrender.scene.pose import so3_log

H = W = 32
FX, CX = 60.0, 16.0
POINTS = (torch.rand(10, 3, generator=torch.Generator().manual_seed(0)) - 0.5) * 0.6     # object frame, metres
TRUTH = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([0.2, -0.3, 0.1])), torch.tensor([0.05, -0.02, 2.0]))
STEPS = pose_steps(distance=2.0, translation_fraction=2e-4)          # balanced: radius 0.3 × 1e-3 rad / 2 m


pytestmark = pytest.mark.usefixtures("one_thread")


def blob_images(pose: ir.Pose, size: int = H, sigma: float = 2.0) -> torch.Tensor:
    """Features [B, size²]: Σ_n exp(−|u − π(R X_n + t)|² / 2σ²) at the pixel centres u (pinhole fx = fy = FX
    scaled to the image size, principal point at the centre)."""
    s = size / H
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    grid = torch.stack([xs, ys], -1).reshape(-1, 2)
    X = pose.apply(POINTS).reshape(-1, len(POINTS), 3)                       # [B, N, 3] camera frame
    uv = s * (FX * X[..., :2] / X[..., 2:] + CX)                             # [B, N, 2] pixels
    d2 = ((grid[:, None, :] - uv[..., None, :, :]) ** 2).sum(-1)             # [B, size², N]
    return torch.exp(-d2 / (2 * (s * sigma) ** 2)).sum(-1)


def pose_errors(x: ir.Pose, truth: ir.Pose = TRUTH) -> dict:
    """Rotation error in degrees (from the log map in float64, exact at small angles) and translation in m."""
    dR = truth.R.double().T @ x.R.double()
    return {"rot_deg": float(so3_log(dR).norm()) * 180 / math.pi,
            "trans_m": float((x.t.double() - truth.t.double()).norm())}


def blob_problem(truth: ir.Pose = TRUTH, f_ref: torch.Tensor | None = None, size: int = H,
                 sigma: float = 2.0) -> LeastSquaresProblem:
    f_ref = blob_images(truth, size, sigma)[0] if f_ref is None else f_ref
    return LeastSquaresProblem(lambda p: blob_images(p, size, sigma), pose_manifold(), f_ref,
                               error_fn=lambda x: pose_errors(x, truth))


def start_pose(truth: ir.Pose = TRUTH, seed: int = 1) -> ir.Pose:
    """truth rotated by 3° about a random axis and moved by 5 % of its distance in a random direction."""
    g = torch.Generator().manual_seed(seed)
    axis, d = torch.randn(3, generator=g), torch.randn(3, generator=g)
    return truth.retract(torch.cat([axis / axis.norm() * math.radians(3), d / d.norm() * 0.05 * truth.t.norm()]))


SOURCES = {
    "axes": lambda: LeastSquaresJacobian(PerturbationDesign(STEPS, "axes")),
    "symmetric": lambda: LeastSquaresJacobian(PerturbationDesign(STEPS, "symmetric")),
    "random": lambda: LeastSquaresJacobian(PerturbationDesign(STEPS, "random", num_random=12, seed=3)),
    "central": lambda: CentralDifferenceJacobian(STEPS),
    "learned": lambda: LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(STEPS))),
}


@pytest.mark.parametrize("name", SOURCES)
def test_lm_converges_on_blob_pose_with_each_source(name):
    x0 = start_pose()
    e0 = pose_errors(x0)
    assert e0["rot_deg"] == pytest.approx(3.0, rel=1e-3) and e0["trans_m"] == pytest.approx(0.1, rel=1e-3)
    res = levenberg_marquardt(blob_problem(), x0, SOURCES[name](), max_iters=15)
    e = pose_errors(res.x)
    assert res.converged, res.message
    assert res.iterations <= 15
    assert e["rot_deg"] < 1e-3 * e0["rot_deg"] and e["trans_m"] < 1e-3 * e0["trans_m"], e
    h = res.history
    assert [r["iteration"] for r in h] == list(range(res.iterations + 1))
    assert h[-1]["cost"] < 1e-6 * h[0]["cost"]
    assert all(b["cost"] <= a["cost"] for a, b in zip(h, h[1:]))                    # LM never goes uphill
    assert h[-1]["renders"] <= res.renders                 # + the Jacobian at the last x, whose step was < eps
    assert h[-1]["trans_m"] == pytest.approx(e["trans_m"], abs=1e-9)


def test_gauss_newton_converges_on_blob_pose():
    res = levenberg_marquardt(blob_problem(), start_pose(), SOURCES["axes"](), method="gauss_newton")
    e = pose_errors(res.x)
    assert res.converged and res.iterations <= 15 and e["rot_deg"] < 3e-3 and e["trans_m"] < 1e-4, e
    assert all(r["lambda"] == 0.0 for r in res.history)


def test_least_squares_jacobian_matches_autograd_on_blobs():
    x0, problem = start_pose(), blob_problem()
    f0 = problem.features_at(x0, torch.zeros(1, 6))[0]
    J_exact = torch.autograd.functional.jacobian(lambda d: blob_images(x0.retract(d[None]))[0], torch.zeros(6))
    for name in ("axes", "symmetric", "random", "central"):
        est = SOURCES[name]()(problem, x0, f0)
        col_err = (est.J - J_exact).norm(dim=0) / J_exact.norm(dim=0)
        assert col_err.max() < {"axes": 0.01, "random": 0.05}.get(name, 0.002), (name, col_err)
    # the Gibbs retraction's rotation columns are twice the exponential map's: R(g) = I + 2[g]x + O(g²)
    gibbs = LeastSquaresProblem(blob_images, pose_manifold(gibbs=True), problem.f_ref())
    J_g = CentralDifferenceJacobian(STEPS)(gibbs, x0, f0).J
    torch.testing.assert_close(J_g[:, :3], 2 * J_exact[:, :3], rtol=0, atol=3e-3 * float(J_exact.abs().max()))


def test_learned_jacobian_saves_renders_at_equal_accuracy():
    fd_renders = learned_renders = 0
    learned = LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(STEPS)))
    for k in range(3):                                    # a short tracking sequence: the target moves each frame
        truth = TRUTH.retract(torch.tensor([0.02, -0.01, 0.015, 0.02, 0.01, -0.03]) * k)
        x0 = start_pose(truth, seed=10 + k)
        fd = levenberg_marquardt(blob_problem(truth), x0, SOURCES["axes"](), max_iters=30)
        ln = levenberg_marquardt(blob_problem(truth), x0, learned, max_iters=30)
        for res in (fd, ln):
            e = pose_errors(res.x, truth)
            assert res.converged and e["rot_deg"] < 3e-3 and e["trans_m"] < 1e-4, (k, e, res.message)
        if k == 0:
            assert ln.renders < fd.renders                # already within the first solve
        fd_renders += fd.renders
        learned_renders += ln.renders
    assert learned.predictions > 0 and learned.base_calls < 12
    assert learned_renders < 0.75 * fd_renders, (learned_renders, fd_renders)


def tanh_problem() -> LeastSquaresProblem:
    """r = 0 − tanh(x): from x = 2 the Gauss-Newton step −tanh(2)/sech²(2) ≈ −13.6 overshoots to a higher cost."""
    return LeastSquaresProblem(lambda x: torch.tanh(x), vector_manifold(1), torch.zeros(1))


def test_rejected_step_grows_lambda():
    res = levenberg_marquardt(tanh_problem(), torch.tensor([2.0], dtype=torch.float64),
                              CentralDifferenceJacobian(torch.tensor([1e-6])), lambda0=1e-6, max_iters=40, eps=1e-10)
    h = res.history
    assert h[1]["accepted"] is False and h[1]["trial_cost"] > h[0]["cost"] and h[1]["gain_ratio"] < 0
    assert h[2]["lambda"] == pytest.approx(2 * h[1]["lambda"])                     # λ ← λν, ν = 2
    assert h[1]["cost"] == h[0]["cost"]                                            # x kept
    assert res.converged and abs(float(res.x[0])) < 1e-6


def test_accepted_step_shrinks_lambda_by_gain_ratio():
    A = torch.tensor([[2.0, 0.5], [0.0, 1.0], [1.0, -1.0]], dtype=torch.float64)
    problem = LeastSquaresProblem(lambda x: x @ A.T, vector_manifold(2), torch.tensor([1.0, 2.0, -0.5],
                                                                                        dtype=torch.float64))
    res = levenberg_marquardt(problem, torch.zeros(2, dtype=torch.float64),
                              CentralDifferenceJacobian(torch.tensor([1e-3, 1e-3])), lambda0=1.0)
    h1, h2 = res.history[1], res.history[2]
    assert h1["accepted"] and h1["gain_ratio"] == pytest.approx(1.0, abs=1e-6)   # a linear f: the model is exact
    assert h2["lambda"] == pytest.approx(h1["lambda"] / 3)                         # max(1/3, 1 − (2ϱ − 1)³)
    x_ls = torch.linalg.lstsq(A, problem.f_ref()).solution
    assert res.converged and torch.allclose(res.x, x_ls, atol=1e-6)


def test_nan_features_stop_without_raising():
    x0 = start_pose()
    problem = LeastSquaresProblem(lambda p: blob_images(p) * math.nan, pose_manifold(), blob_images(TRUTH)[0])
    res = levenberg_marquardt(problem, x0, SOURCES["axes"]())
    assert not res.converged and res.x is x0 and "diverged" in res.message


def test_failing_renderer_returns_best_pose_so_far():
    calls = {"n": 0}

    def flaky(p):
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("renderer crashed")
        return blob_images(p)

    x0 = start_pose()
    problem = LeastSquaresProblem(flaky, pose_manifold(), blob_images(TRUTH)[0], error_fn=pose_errors)
    res = levenberg_marquardt(problem, x0, SOURCES["axes"]())
    assert not res.converged and "renderer crashed" in res.message
    assert res.history[-1]["accepted"] and res.x is not x0
    assert pose_errors(res.x)["trans_m"] < pose_errors(x0)["trans_m"]


def test_trial_steps_into_nan_are_rejected():
    """f = tanh x is NaN beyond |x| > 3: the first step from −1.5 (≈ +9.2) is rejected like an uphill one, and LM
    still converges."""
    problem = LeastSquaresProblem(lambda x: torch.where(x.abs() > 3, math.nan, torch.tanh(x)), vector_manifold(1),
                                  torch.tensor([math.tanh(1.0)], dtype=torch.float64))
    res = levenberg_marquardt(problem, torch.tensor([-1.5], dtype=torch.float64),
                              CentralDifferenceJacobian(torch.tensor([1e-6])), lambda0=1e-6, eps=1e-10, max_iters=40)
    assert not res.history[1]["accepted"] and math.isnan(res.history[1]["trial_cost"]) and res.converged
    assert float(res.x[0]) == pytest.approx(1.0, abs=1e-7)


def test_robust_losses_reject_outliers():
    f_ref = blob_images(TRUTH)[0].clone()
    g = torch.Generator().manual_seed(5)
    idx = torch.randperm(f_ref.numel(), generator=g)[: f_ref.numel() // 10]           # 10 % outliers
    f_ref[idx] = 2.0 * torch.rand(idx.numel(), generator=g)
    x0 = start_pose()
    plain = levenberg_marquardt(blob_problem(f_ref=f_ref), x0, SOURCES["axes"](), max_iters=30)
    assert pose_errors(plain.x)["trans_m"] > 1e-3                                     # least squares is biased
    for kind in ("huber", "cauchy"):
        res = levenberg_marquardt(blob_problem(f_ref=f_ref), x0, SOURCES["axes"](), robust=kind, max_iters=30)
        e = pose_errors(res.x)
        assert e["rot_deg"] < 0.01 and e["trans_m"] < 2e-4, (kind, e, res.message)


def test_robust_weights_and_scale():
    r = torch.tensor([0.1, -0.2, 0.05, 0.0, 10.0], dtype=torch.float64)
    sigma = mad_scale(r)
    assert float(sigma) == pytest.approx(1.4826 * 0.05)          # median |r − 0.05|
    rho, w = huber(r, 1.0)
    assert w[:4].eq(1).all() and float(w[4]) == pytest.approx(0.1) and float(rho[4]) == pytest.approx(9.5)
    rho_c, w_c = robust_loss("cauchy", r, scale=0.1)
    assert float(w_c[4]) < 1e-3 and float(w_c[3]) == 1.0
    with pytest.raises(ValueError, match="robust"):
        robust_loss("tukey", r)


def test_coarse_to_fine_chains_levels():
    coarse, fine = blob_problem(size=16, sigma=4.0), blob_problem()
    res = solve_coarse_to_fine([coarse, fine], start_pose(), SOURCES["axes"](), max_iters=15)
    levels = [r["level"] for r in res.history]
    assert levels[0] == 0 and levels[-1] == 1 and levels == sorted(levels)
    iters = [r["iteration"] for r in res.history if r["iteration"] > 0]
    assert iters == sorted(iters) and iters[-1] == res.iterations
    assert res.converged and pose_errors(res.x)["trans_m"] < 1e-4
    assert res.renders == coarse.renders + fine.renders
    assert res.jacobian_renders == res.renders - res.iterations - 2       # less the starts and the trial steps


def test_total_iteration_budget_spans_the_levels():
    coarse, fine = blob_problem(size=16, sigma=4.0), blob_problem()
    res = solve_coarse_to_fine([coarse, fine], start_pose(), SOURCES["axes"](), max_iters=15, total_iters=6,
                               eps=1e-12)
    per_level = [sum(1 for r in res.history if r["level"] == lv) - 1 for lv in (0, 1)]   # less each start record
    assert res.iterations == 6 and per_level == [4, 2]          # the coarse level leaves 2 for the fine one
    with pytest.raises(ValueError, match="total_iters"):
        solve_coarse_to_fine([coarse, fine], start_pose(), SOURCES["axes"](), total_iters=1)


def noisy_blob_problem(amplitude: float = 2e-3, realisation: int = 0) -> LeastSquaresProblem:
    """Blob features plus a fixed pseudo-random function of the pose (the common-random-number noise of a Monte
    Carlo renderer: it changes whenever the pose does, by `amplitude`). The noise is a hash of the pose rounded
    to 1e-7, so a last-bit difference in the float code (another CPU, another kernel path) gives another
    realisation: a test over this problem must hold for every `realisation`."""
    def f(p: ir.Pose) -> torch.Tensor:
        clean = blob_images(p)
        key = (p.t.double() * 1e7).round().sum(-1, keepdim=True) + (p.R.double().sum((-1, -2)) * 1e7).round()[:, None]
        phase = torch.arange(clean.shape[-1], dtype=torch.float64) * 12.9898 + (key + 1.37 * realisation) * 78.233
        return clean + amplitude * (torch.sin(phase) * 43758.5453).frac().to(clean.dtype)
    return LeastSquaresProblem(f, pose_manifold(), blob_images(TRUTH)[0], error_fn=pose_errors)


@pytest.mark.parametrize("realisation", [0, 1, 2])
def test_lm_stops_at_the_noise_floor(realisation):
    """At the noise floor the steps promise a tiny fraction of the cost and are accepted or rejected by the noise:
    with stall_steps the solver stops there (converged) as accurate as the solver that goes on until λ makes the
    step < eps. The finite-difference steps are 10x STEPS, so that the noise (2e-3 per pixel) moves the
    Jacobian's columns by a few percent; at STEPS it swamps them, and the stop then comes early, 0.003-0.03 m from
    the truth depending on the realisation. Over 200 realisations of the noise with these steps: the stalled
    solve took 6-7 steps, the plain one 13-40; errors at most 5.3e-4 m and 0.031° (plain: 3.6e-4 m, 0.031°)."""
    noisy = lambda: noisy_blob_problem(realisation=realisation)
    source = lambda: LeastSquaresJacobian(PerturbationDesign(10 * STEPS, "symmetric"))
    kw = dict(max_iters=40, eps=1e-12, max_rejections=40)
    plain = levenberg_marquardt(noisy(), start_pose(), source(), **kw)
    stalled = levenberg_marquardt(noisy(), start_pose(), source(), stall_steps=2, stall_fraction=0.2, **kw)
    assert "noise floor" not in plain.message and plain.iterations >= stalled.iterations + 5
    assert stalled.converged and "noise floor" in stalled.message and stalled.iterations <= 10
    before = [r["cost"] for r in stalled.history[-3:-1]]                   # F at each of the last two steps
    assert all(r["predicted_decrease"] < 0.2 * F for r, F in zip(stalled.history[-2:], before))
    e = pose_errors(stalled.x)                                               # from 3° and 0.1 m
    assert e["trans_m"] < 2e-3 and e["rot_deg"] < 0.1


def test_vector_curve_fit_with_progress_bar(capsys):
    t = torch.linspace(0, 4, 40, dtype=torch.float64)
    truth = torch.tensor([2.0, 0.7], dtype=torch.float64)
    model = lambda ab: ab[..., :1] * torch.exp(-ab[..., 1:] * t)                     # [B, 40]
    problem = LeastSquaresProblem(model, vector_manifold(2, ["a", "b"]), model(truth))
    seen = []
    res = levenberg_marquardt(problem, torch.tensor([0.5, 2.0], dtype=torch.float64),
                              LeastSquaresJacobian(PerturbationDesign(torch.tensor([1e-6, 1e-6]), "symmetric")),
                              callback=lambda rec, x: seen.append(rec["iteration"]), progress=True)
    assert res.converged and torch.allclose(res.x, truth, atol=1e-6)
    assert seen == [r["iteration"] for r in res.history]
    assert problem.param_names == ("a", "b")


class CountingRenderer:
    """Renders the blob image as a one-channel image [B, H, W, 1] and counts the views."""

    def __init__(self):
        self.views = 0

    def __call__(self, poses: ir.Pose) -> torch.Tensor:
        img = blob_images(poses)
        self.views += img.shape[0]
        return img.reshape(-1, H, W, 1)


class PixelFeatures:
    """Minimal extractor of the features.Features protocol: the pixel values, reference set once."""

    differentiable = True

    def __init__(self):
        self.linearized = 0

    def set_reference(self, image):
        self.ref = image.reshape(-1)

    def linearize(self, nominal):
        self.linearized += 1

    def __call__(self, images):
        return images.reshape(images.shape[0], -1)

    def reference(self):
        return self.ref


def test_rendered_problem_renders_each_iterate_once():
    render, features = CountingRenderer(), PixelFeatures()
    features.set_reference(blob_images(TRUTH).reshape(H, W, 1))
    problem = RenderedProblem(render, features, pose_manifold(), error_fn=pose_errors)
    res = levenberg_marquardt(problem, start_pose(), SOURCES["axes"]())
    assert res.converged and pose_errors(res.x)["trans_m"] < 1e-4
    assert render.views == res.renders == problem.renders
    # per iteration: 6 perturbed views + 1 trial view (relinearising at the accepted trial is free), and the
    # final Jacobian whose step was below eps
    assert all(r["accepted"] for r in res.history)
    assert res.renders == 1 + 7 * res.iterations + 6
    assert res.jacobian_renders == 6 * (res.iterations + 1)             # the perturbed views alone
    assert features.linearized == 1 + sum(r["accepted"] for r in res.history[1:])


def test_bad_arguments_raise():
    problem, x0, src = blob_problem(), start_pose(), SOURCES["axes"]()
    for kwargs, name in ((dict(method="newton"), "method"), (dict(robust="l1"), "robust"),
                         (dict(eps=0.0), "eps"), (dict(lambda0=-1.0), "lambda0"), (dict(max_iters=-1), "max_iters")):
        with pytest.raises(ValueError, match=name):
            levenberg_marquardt(problem, x0, src, **kwargs)
    with pytest.raises(ValueError, match="deltas"):
        problem.features_at(x0, torch.zeros(1, 5))
    with pytest.raises(ValueError, match="f_ref"):
        LeastSquaresProblem(blob_images, pose_manifold(), torch.zeros(0))
