"""Pose estimation end to end on the procedural satellite: the invrender backend, estimate_pose, the `invrender
pose` command's files and its input checks, divergence handling, the autodiff Jacobian and the demo."""

import argparse
import json
import math

import pytest
import torch
import trimesh

import invrender as ir
from invrender.backends.invrender_backend import InvrenderBackend
from invrender.features import make_features
from invrender.imageio_utils import read_image, write_png
from invrender.jacobian import CentralDifferenceJacobian
from invrender.jacobian import autodiff as autodiff_module
from invrender.models import satellite
from invrender.optim import RenderedProblem, pose_manifold
from invrender.tasks.demo import add_demo_arguments, perturbed, run_demo
from invrender.tasks.pose import estimate_pose, pixel_steps, pose_errors
from invrender.tasks.pose_cli import add_pose_arguments, run_pose

SIZE = 64
TRUTH = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1])), torch.tensor([0.0, 0.0, 12.0]))
SUN = {"type": "directional", "direction": [-0.4, 0.5, 1.0], "irradiance": 3.0}


pytestmark = pytest.mark.usefixtures("two_threads")


@pytest.fixture(scope="module")
def mesh():
    return satellite(0)


def make_scene(mesh, size=SIZE, pose=TRUTH):
    camera = ir.Camera(2.2 * size, 2.2 * size, size / 2, size / 2, size, size)
    return ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), pose)], [ir.DirectionalLight(SUN["direction"], 3.0)], camera)


def start(rot_deg=2.0, frac=0.02, seed=1):
    return perturbed(TRUTH, rot_deg, frac, seed)


def test_backend_renders_a_batch_in_one_call_with_common_random_numbers(mesh):
    backend = InvrenderBackend(make_scene(mesh, 32), spp=2, seed=3)
    poses = [TRUTH, start()]
    batch = backend.render(poses)
    assert batch.shape == (2, 32, 32, 3) and batch.dtype == torch.float32
    assert torch.equal(backend.render(poses), batch)                          # same seed: the same images
    assert torch.equal(backend.render(poses[0])[0], batch[0])
    assert not torch.equal(batch[0], batch[1])
    assert (backend.width, backend.height) == (32, 32)
    with pytest.raises(ValueError, match="object_index"):
        InvrenderBackend(make_scene(mesh, 32), object_index=2)


def test_backend_keeps_the_forward_pass_of_its_last_single_pose_render(mesh):
    backend = InvrenderBackend(make_scene(mesh, 32), spp=2, seed=3)
    x = start()
    image = backend.render(x)
    record = backend.record_at(x)
    assert record is not None and torch.equal(record.image, image)
    assert backend.record_at(TRUTH) is None                                   # another pose
    backend.render([x, TRUTH])
    assert backend.record_at(x) is None                                       # a batch is not kept


def test_lm_with_lstsq_recovers_a_small_perturbation(mesh):
    """2° / 2 % of the range off -> below 0.2° and 1 % in at most 10 iterations; the target is an independent
    (other seed, more samples) render of the hidden pose."""
    scene = make_scene(mesh)
    target = ir.render(scene, spp=64, seed=7)
    init = start()
    e0 = pose_errors(init, TRUTH)
    assert e0["rot_deg"] == pytest.approx(2.0, rel=1e-3) and e0["trans_m"] == pytest.approx(0.24, rel=1e-3)
    res = estimate_pose(InvrenderBackend(scene, spp=32), "intensity", target, init, jacobian="lstsq",
                        max_iters=10, truth=TRUTH, progress=False)
    e = pose_errors(res.pose, TRUTH)
    assert res.iterations <= 10
    assert e["rot_deg"] < 0.2 and e["trans_m"] < 0.01 * 12.0, e
    h = res.history
    assert h[0]["rot_deg"] == pytest.approx(e0["rot_deg"]) and h[-1]["cost"] < 0.01 * h[0]["cost"]
    assert all(b["cost"] <= a["cost"] for a, b in zip(h, h[1:]))
    assert res.renders >= 7 and res.seconds > 0


def test_divergence_returns_the_best_pose_not_converged(mesh):
    """A renderer that fails after a few calls ends the solve with converged=False and the last good pose."""

    class Failing(InvrenderBackend):
        calls = 0

        def render(self, poses):
            Failing.calls += 1
            if Failing.calls > 3:
                raise RuntimeError("renderer crashed")
            return super().render(poses)

    scene = make_scene(mesh, 32)
    init = start()
    res = estimate_pose(Failing(scene, spp=2), "intensity", ir.render(scene, spp=4), init, max_iters=5,
                        progress=False)
    assert res.converged is False and "renderer crashed" in res.message
    assert isinstance(res.pose, ir.Pose) and torch.isfinite(res.pose.R).all()


def test_bad_arguments_of_estimate_pose(mesh):
    scene = make_scene(mesh, 32)
    backend = InvrenderBackend(scene, spp=1)
    target = ir.render(scene, spp=1)
    with pytest.raises(ValueError, match="reference_image"):
        estimate_pose(backend, "intensity", torch.zeros(40, 32, 3), TRUTH, progress=False)
    behind = ir.Pose(TRUTH.rotation, torch.tensor([0.0, 0.0, -12.0]))
    with pytest.raises(ValueError, match="init"):
        estimate_pose(backend, "intensity", target, behind, progress=False)
    aside = ir.Pose(TRUTH.rotation, torch.tensor([40.0, 0.0, 12.0]))
    with pytest.raises(ValueError, match="init: .*out of view"):
        estimate_pose(backend, "intensity", target, aside, progress=False)
    with pytest.raises(ValueError, match="jacobian"):
        estimate_pose(backend, "intensity", target, TRUTH, jacobian="newton", progress=False)
    with pytest.raises(ValueError, match="design"):
        estimate_pose(backend, "intensity", target, TRUTH, design="diagonal", progress=False)
    with pytest.raises(ValueError, match="total_iters"):
        estimate_pose(backend, "intensity", target, TRUTH, pyramid=(1, 0), total_iters=1, progress=False)


# ---- the command line -----------------------------------------------------------------------------------------

@pytest.fixture
def cli_files(tmp_path, mesh):
    size = 48
    tm = trimesh.Trimesh(mesh.vertices.numpy(), mesh.faces.numpy(), process=False)
    tm.export(tmp_path / "sat.obj")
    scene = make_scene(mesh, size)
    write_png(tmp_path / "target.png", ir.render(scene, spp=16, seed=5))
    cam = scene.camera.to_json()
    del cam["extrinsics"]
    files = {"camera": cam, "init": start().to_json(), "truth": TRUTH.to_json(), "light": SUN}
    for name, data in files.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(data))
    return tmp_path


def pose_args(d, **over):
    argv = ["--mesh", str(d / "sat.obj"), "--image", str(d / "target.png"), "--camera", str(d / "camera.json"),
            "--init", str(d / "init.json"), "--light", str(d / "light.json"), "--albedo", "0.7",
            "--out", str(d / "out"), "--max-iters", "3", "--spp", "4", "--quiet"]
    args = add_pose_arguments(argparse.ArgumentParser()).parse_args(argv)
    for k, v in over.items():
        setattr(args, k, v)
    return args


def test_cli_writes_every_file_with_the_result_schema(cli_files):
    d = cli_files
    assert run_pose(pose_args(d, truth=str(d / "truth.json"))) == 0
    out = d / "out"
    for name in ("result.json", "target.png", "initial.png", "final.png", "difference.png", "convergence.png"):
        assert (out / name).is_file(), name
    result = json.loads((out / "result.json").read_text())
    assert set(result) >= {"pose", "iterations", "converged", "history"}
    R, t = torch.tensor(result["pose"]["R"]), torch.tensor(result["pose"]["t"])
    assert R.shape == (3, 3) and t.shape == (3,)
    assert torch.allclose(R.T @ R, torch.eye(3), atol=1e-5)
    assert isinstance(result["iterations"], int) and isinstance(result["converged"], bool)
    assert len(result["history"]) == result["iterations"] + 1
    assert {"cost", "lambda", "step_norm", "rot_deg", "trans_m"} <= set(result["history"][0])
    assert result["history"][-1]["cost"] < result["history"][0]["cost"]
    assert read_image(out / "final.png").shape == (48, 48, 3)


def test_cli_iteration_budget_over_the_pyramid(cli_files):
    d = cli_files
    args = pose_args(d, pyramid="1,0", total_iters=3, design="axes", max_iters=10)
    assert run_pose(args) == 0
    result = json.loads((d / "out" / "result.json").read_text())
    assert 1 <= result["iterations"] <= 3
    assert {h["level"] for h in result["history"]} == {0, 1}          # the budget leaves steps to the fine level


def test_cli_rejects_bad_inputs_naming_the_argument(cli_files):
    d = cli_files
    write_png(d / "small.png", torch.zeros(40, 48, 3))
    with pytest.raises(ValueError, match="image: .*40 pixels but the camera is 48x48"):
        run_pose(pose_args(d, image=str(d / "small.png")))
    pose = json.loads((d / "init.json").read_text())
    (d / "nan.json").write_text(json.dumps({"R": pose["R"], "t": [0.0, math.nan, 12.0]}))
    with pytest.raises(ValueError, match="init.t: contains NaN"):
        run_pose(pose_args(d, init=str(d / "nan.json")))
    (d / "skew.json").write_text(json.dumps({"R": [[1, 0.2, 0], [0, 1, 0], [0, 0, 1]], "t": pose["t"]}))
    with pytest.raises(ValueError, match="init.R: .*not a rotation"):
        run_pose(pose_args(d, init=str(d / "skew.json")))
    (d / "far.json").write_text(json.dumps({"R": pose["R"], "t": [0.0, 50.0, 12.0]}))
    with pytest.raises(ValueError, match="init: .*out of view"):
        run_pose(pose_args(d, init=str(d / "far.json")))
    (d / "broken.obj").write_text("v 0 0\nf 1 2 x\n")
    with pytest.raises(ValueError, match="mesh: "):
        run_pose(pose_args(d, mesh=str(d / "broken.obj")))
    with pytest.raises(ValueError, match="mesh: "):
        run_pose(pose_args(d, mesh=str(d / "missing.glb")))
    (d / "lamp.json").write_text(json.dumps({"type": "spot", "position": [0, 0, 0]}))
    with pytest.raises(ValueError, match="light.type"):
        run_pose(pose_args(d, light=str(d / "lamp.json")))


# ---- the autodiff Jacobian ----------------------------------------------------------------------------------

def autodiff_vs_central(mesh):
    scene = make_scene(mesh, 32)
    features = make_features("intensity", blur_sigma=2.0)
    features.set_reference(ir.render(scene, spp=16, seed=7))
    backend = InvrenderBackend(scene, spp=64)
    problem = RenderedProblem(backend.render, features, pose_manifold())
    x = start()
    f0 = problem.features_at(x, torch.zeros(1, 6))[0]
    J = autodiff_module.AutodiffJacobian(scene, features, spp=64)(problem, x, f0).J
    steps = pixel_steps(x, scene.camera, mesh.vertices.double(), 1.0)
    J_c = CentralDifferenceJacobian(steps)(problem, x, f0).J
    return J, J_c


def test_autodiff_jacobian_matches_central_differences(mesh):
    """Exact feature Jacobian (render_derivatives, boundary terms included) against central differences of 1-pixel
    steps: same directions (cos > 0.95, measured 0.978-0.999) and magnitudes (measured ratios 1.00-1.12; the
    difference quotient over a pixel's motion blurs the silhouettes a little)."""
    J, J_c = autodiff_vs_central(mesh)
    cos = (J * J_c).sum(0) / (J.norm(dim=0) * J_c.norm(dim=0))
    ratio = J.norm(dim=0) / J_c.norm(dim=0)
    assert bool((cos > 0.95).all()) and bool(((ratio > 0.85) & (ratio < 1.2)).all()), (cos, ratio)


def test_autodiff_needs_differentiable_features(mesh):
    with pytest.raises(ValueError, match="features"):
        autodiff_module.AutodiffJacobian(make_scene(mesh, 32), make_features("orb"))


# ---- the demo -------------------------------------------------------------------------------------------------

def test_demo_quick_writes_the_report(tmp_path):
    args = add_demo_arguments(argparse.ArgumentParser()).parse_args(
        ["--out", str(tmp_path), "--quick", "--scenarios", "satellite", "--methods", "lstsq,learned"])
    assert run_demo(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [r["method"] for r in summary["rows"]] == ["lstsq", "learned"]
    assert (tmp_path / "summary.png").is_file()
    for m in ("lstsq", "learned"):
        for name in ("result.json", "target.png", "initial.png", "final.png", "difference.png", "convergence.png"):
            assert (tmp_path / "satellite" / m / name).is_file()
        row = summary["rows"][0]
        assert row["rot_deg"] < row["initial_rot_deg"]
    assert {r["stopped"] for r in summary["rows"]} <= {"step < eps", "noise floor", "max iters", "diverged"}


def test_the_demo_table_says_why_each_solve_stopped():
    from invrender.tasks.demo import stop_reason

    assert stop_reason("converged: |Δθ| = 1.2e-06 < eps = 1.0e-05") == "step < eps"
    assert stop_reason("converged at the noise floor: 2 steps in a row each predicted a decrease below 0.05 of "
                       "the cost") == "noise floor"
    assert stop_reason("reached max_iters = 10") == "max iters"
    assert stop_reason("diverged: 8 rejected steps in a row") == "diverged"
