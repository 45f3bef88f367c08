"""Pose with illumination: the sun's direction and an exposure / albedo scale solved with the pose
(optim.lit_pose_manifold, estimate_pose(estimate_light=True), `--estimate-light` of pose and track): the manifold's
retraction, the exact Jacobian's light columns against central differences, a sun 20 degrees off recovered with
every Jacobian source, a sequence tracked with the light estimated, and the input checks."""

import argparse
import json
import math

import pytest
import torch

import invrender as ir
from invrender.backends.invrender_backend import InvrenderBackend
from invrender.features import make_features
from invrender.jacobian import CentralDifferenceJacobian
from invrender.jacobian.autodiff import AutodiffJacobian
from invrender.models import satellite
from invrender.optim import RenderedProblem
from invrender.optim.manifold import LitPose, lit_pose_manifold, tangent_basis
from invrender.tasks.demo import perturbed
from invrender.tasks.pose import estimate_pose, pose_errors, render_lit
from invrender.tasks.track import Tracker

SIZE = 64
SUN = torch.tensor([-0.4, 0.5, 1.0]) / torch.tensor([-0.4, 0.5, 1.0]).norm()
TRUTH = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1])), torch.tensor([0.3, -0.2, 12.0]))
EXPOSURE = 1.3   # the observed images are 1.3 times brighter than the model's albedo and irradiance make them


pytestmark = pytest.mark.usefixtures("two_threads")


@pytest.fixture(scope="module")
def mesh():
    return satellite(0)


def turned(d: torch.Tensor, deg: float) -> torch.Tensor:
    """d turned by `deg` degrees towards 0.6 e₁ + 0.8 e₂ of its tangent basis."""
    e1, e2 = tangent_basis(d.double())
    a = math.radians(deg)
    return (math.cos(a) * d.double() + math.sin(a) * (0.6 * e1 + 0.8 * e2)).float()


def camera():
    return ir.Camera(2.2 * SIZE, 2.2 * SIZE, SIZE / 2, SIZE / 2, SIZE, SIZE)


def observe(mesh, pose, seed=7):
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), pose)], [ir.DirectionalLight(SUN, 3.0)], camera())
    return ir.render(scene, spp=32, seed=seed) * EXPOSURE


def wrong_sun_backend(mesh, spp=8):
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), TRUTH)], [ir.DirectionalLight(turned(SUN, 20.0), 3.0)],
                     camera())
    return InvrenderBackend(scene, spp=spp)


def test_the_retraction_keeps_the_sun_a_unit_vector_and_turns_it_by_the_step():
    x = LitPose(TRUTH, SUN, torch.tensor(0.1))
    delta = torch.zeros(3, 9)
    delta[0, 6], delta[1, 7], delta[2, 8] = 0.3, -0.2, 0.5
    y = lit_pose_manifold().retract(x, delta)
    assert y.batch_size == 3 and torch.allclose(y.sun.norm(dim=1), torch.ones(3))
    angles = torch.rad2deg(torch.acos((y.sun @ SUN).clamp(-1, 1)))
    assert torch.allclose(angles, torch.tensor([math.degrees(0.3), math.degrees(0.2), 0.0]), atol=1e-3)
    assert torch.allclose(y.log_exposure, torch.tensor([0.1, 0.1, 0.6]))
    assert torch.allclose(y.pose.R, TRUTH.R.expand(3, 3, 3))
    e1, e2 = tangent_basis(SUN.double())
    assert abs(float(e1 @ SUN.double())) < 1e-12 and abs(float(e2 @ e1)) < 1e-12 and abs(float(e2.norm()) - 1) < 1e-6


def test_the_exact_jacobian_of_the_light_matches_central_differences(mesh):
    backend = wrong_sun_backend(mesh, spp=16)
    features = make_features("intensity", level=1, blur_sigma=1.0)
    features.set_reference(observe(mesh, TRUTH))
    problem = RenderedProblem(lambda x: render_lit(backend, x), features, lit_pose_manifold())
    x = LitPose(TRUTH, turned(SUN, 20.0), torch.tensor(math.log(1.2)))
    f0 = problem.features_at(x, torch.zeros(1, 9))[0]
    steps = torch.tensor([0.01] * 3 + [0.02] * 3 + [math.radians(2.0)] * 2 + [0.02], dtype=torch.float64)
    J_fd = CentralDifferenceJacobian(steps)(problem, x, f0).J.double()
    J_ad = AutodiffJacobian(backend.scene, features, spp=16)(problem, x, f0).J.double()
    cos = torch.nn.functional.cosine_similarity(J_ad, J_fd, dim=0)
    ratio = J_ad.norm(dim=0) / J_fd.norm(dim=0)
    assert bool((cos[6:] > 0.97).all()) and bool(((ratio[6:] - 1).abs() < 0.08).all()), (cos, ratio)
    assert bool((cos[:6] > 0.9).all()), cos


@pytest.mark.parametrize("jacobian", ["lstsq", "learned", "autodiff"])
def test_a_sun_20_degrees_off_is_recovered_with_the_pose(mesh, jacobian):
    backend = wrong_sun_backend(mesh)
    target = observe(mesh, TRUTH)
    init = perturbed(TRUTH, 2.0, 0.02, 1)
    res = estimate_pose(backend, "intensity", target, init, jacobian=jacobian, pyramid=(1, 0), max_iters=15,
                        truth=TRUTH, progress=False, estimate_light=True, truth_sun=SUN)
    e = pose_errors(res.pose, TRUTH)
    assert e["rot_deg"] < 0.4 and e["trans_m"] < 0.03, e
    assert res.history[-1]["sun_deg"] < 2.0 and abs(res.exposure / EXPOSURE - 1) < 0.03, res.history[-1]
    assert res.light["type"] == "directional" and res.light["irradiance"] == pytest.approx(3.0 * res.exposure)
    assert math.degrees(math.acos(min(1.0, float(torch.tensor(res.light["direction"]) @ SUN)))) < 2.0
    if jacobian == "lstsq":                          # the same solve with the sun held fixed is far off
        fixed = estimate_pose(backend, "intensity", target, init, pyramid=(1, 0), max_iters=15, progress=False)
        assert pose_errors(fixed.pose, TRUTH)["rot_deg"] > 5.0


def test_a_sequence_tracked_with_the_light_estimated(mesh):
    xi = torch.tensor([0.0, 0.05, 0.02, 0.02, 0.01, -0.3])
    truths = [TRUTH.retract(xi * k) for k in range(4)]
    frames = [(f"f{k}", observe(mesh, p, 100 + k)) for k, p in enumerate(truths)]
    tracker = Tracker(wrong_sun_backend(mesh), camera(), mesh, pyramid=(1, 0), max_iters=15, estimate_light=True,
                      truth_sun=SUN)
    results = list(tracker.track(frames, perturbed(TRUTH, 2.0, 0.02, 1), truths))
    assert not any(f.flagged for f in results)
    for f in results:
        assert f.errors["rot_deg"] < 1.0 and f.errors["sun_deg"] < 2.0, f.errors
        assert abs(f.exposure / EXPOSURE - 1) < 0.03
    line = results[-1].to_json([{"type": "directional"}])
    assert line["light"][0]["direction"] == results[-1].light["direction"] and line["exposure"] == results[-1].exposure
    json.dumps(line, allow_nan=False)


def test_light_estimation_refuses_what_it_cannot_move(mesh):
    image = observe(mesh, TRUTH)

    class Fixed:                                     # a black box that cannot change its light
        width = height = SIZE

        def render(self, poses):
            return wrong_sun_backend(mesh).render(poses)

    with pytest.raises(ValueError, match="estimate_light: the Fixed backend cannot move the light"):
        estimate_pose(Fixed(), "intensity", image, TRUTH, estimate_light=True, progress=False, camera=camera(),
                      mesh=mesh)
    point = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), TRUTH)], [ir.PointLight((0, 0, 0), 30.0)], camera())
    with pytest.raises(ValueError, match="lights: expected exactly one directional light"):
        estimate_pose(InvrenderBackend(point), "intensity", image, TRUTH, estimate_light=True, progress=False)
    with pytest.raises(ValueError, match="normalize"):
        estimate_pose(wrong_sun_backend(mesh), "intensity", image, TRUTH, estimate_light=True, progress=False,
                      feature_options={"normalize": True})
    with pytest.raises(ValueError, match="light_start"):
        estimate_pose(wrong_sun_backend(mesh), "intensity", image, TRUTH, estimate_light=True, progress=False,
                      light_start=(torch.zeros(3), 0.0))


def test_the_pose_command_writes_the_fitted_sun(mesh, tmp_path):
    import trimesh

    from invrender.imageio_utils import write_npy
    from invrender.tasks.pose_cli import add_pose_arguments, run_pose

    trimesh.Trimesh(mesh.vertices.numpy(), mesh.faces.numpy(), process=False).export(tmp_path / "sat.obj")
    write_npy(tmp_path / "target.npy", observe(mesh, TRUTH))
    cam = camera().to_json()
    del cam["extrinsics"]
    files = {"camera": cam, "init": perturbed(TRUTH, 2.0, 0.02, 1).to_json(),
             "light": {"type": "directional", "direction": turned(SUN, 20.0).tolist(), "irradiance": 3.0}}
    for name, value in files.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(value))
    argv = ["--mesh", str(tmp_path / "sat.obj"), "--image", str(tmp_path / "target.npy"),
            "--camera", str(tmp_path / "camera.json"), "--init", str(tmp_path / "init.json"),
            "--light", str(tmp_path / "light.json"), "--out", str(tmp_path / "out"), "--pyramid", "1,0",
            "--max-iters", "15", "--spp", "8", "--estimate-light", "--quiet"]
    assert run_pose(add_pose_arguments(argparse.ArgumentParser()).parse_args(argv)) == 0
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    sun = torch.tensor(result["light"]["direction"])
    assert math.degrees(math.acos(min(1.0, float(sun @ SUN)))) < 2.0 and abs(result["exposure"] / EXPOSURE - 1) < 0.03
