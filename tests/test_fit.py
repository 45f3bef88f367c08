"""`ir.tasks.fit.fit` and `invrender fit`: materials, textures and lights recovered from renders of known
values; checkpoints that resume to the uninterrupted result; inputs refused with the option named."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import invrender as ir
from invrender.cli import main as cli_main
from invrender.models.primitives import icosphere, rectangle
from invrender.tasks.fit import FitInterrupted, FitSettings, fit

SUN = (-0.5, -0.4, -1.0)


def _cameras(views: int, size: int, radius: float = 3.0) -> list:
    return [ir.Camera.look_at(eye=(radius * math.sin(a), 0.5, radius * math.cos(a)), target=(0, 0, 0), up=(0, 1, 0),
                              fov_y_deg=40, width=size, height=size) for a in np.linspace(0, 1.2, views)]


def _sphere_scene(material, lights, views: int = 2, size: int = 32) -> ir.Scene:
    cams = _cameras(views, size)
    return ir.Scene([ir.Object(icosphere(3), material)], lights, cams if views > 1 else cams[0])


def _targets(scene: ir.Scene, spp: int = 64) -> torch.Tensor:
    with torch.no_grad():
        return ir.render(scene, spp=spp, seed=1000)


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    c = float(torch.dot(a / a.norm(), b / b.norm()).clamp(-1, 1))
    return math.degrees(math.acos(c))


def test_albedo_and_a_sun_twenty_degrees_off_recovered(one_thread):
    truth = _sphere_scene(ir.Diffuse((0.8, 0.4, 0.2)), [ir.DirectionalLight(SUN, 3.0)])
    start_sun = torch.tensor([0.0, -0.4, -1.0])
    assert _angle_deg(start_sun, torch.tensor(SUN)) > 20
    scene = _sphere_scene(ir.Diffuse(0.5), [ir.DirectionalLight(start_sun, 3.0)])
    res = fit(scene, _targets(truth), ["albedo", "sun"], FitSettings(iterations=60, spp=4))
    albedo = scene.objects[0].material.albedo
    assert torch.allclose(albedo, torch.tensor([0.8, 0.4, 0.2]), atol=0.03), albedo
    assert _angle_deg(scene.lights[0].unit_direction, torch.tensor(SUN)) < 2.0
    assert res.history[-1]["total"] < 0.02 * res.history[0]["total"]
    assert any("albedo x irradiance" in n for n in res.notes)  # the irradiance gauge is said, not hidden
    assert not albedo.requires_grad  # the fitted values are written back detached


def test_sun_irradiance_fitted_when_the_albedo_is_known(one_thread):
    truth = _sphere_scene(ir.Diffuse(0.6), [ir.DirectionalLight(SUN, 5.0)], views=1)
    scene = _sphere_scene(ir.Diffuse(0.6), [ir.DirectionalLight(SUN, 2.0)], views=1)
    fit(scene, _targets(truth), ["sun"], FitSettings(iterations=50, spp=4))
    assert torch.allclose(scene.lights[0].irradiance, torch.tensor(5.0), rtol=0.05), scene.lights[0].irradiance


def test_roughness_of_a_microfacet_sphere(one_thread):
    light = [ir.PointLight((1.5, 1.5, 3.0), 20.0)]
    truth = _sphere_scene(ir.Microfacet(0.5, roughness=0.25), light, views=1, size=40)
    scene = _sphere_scene(ir.Microfacet(0.5, roughness=0.6), light, views=1, size=40)
    fit(scene, _targets(truth), ["albedo", "roughness"], FitSettings(iterations=80, spp=8))
    mat = scene.objects[0].material
    assert isinstance(mat, ir.Microfacet)
    assert abs(float(mat.roughness) - 0.25) < 0.03, float(mat.roughness)
    assert torch.allclose(mat.base_color, torch.tensor(0.5), atol=0.03), mat.base_color


def test_albedo_texture_of_a_lit_rectangle(one_thread):
    cam = ir.Camera.look_at(eye=(0, 0, 2.6), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=45, width=40, height=40)
    yy, xx = torch.meshgrid(torch.arange(8), torch.arange(8), indexing="ij")
    checker = torch.where(((yy // 4 + xx // 4) % 2 == 0)[..., None], torch.tensor([0.8, 0.3, 0.2]),
                          torch.tensor([0.2, 0.5, 0.7]))
    light = [ir.DirectionalLight((0.0, 0.0, -1.0), 3.0)]
    truth = ir.Scene([ir.Object(rectangle(), ir.Diffuse(checker))], light, cam)
    scene = ir.Scene([ir.Object(rectangle(), ir.Diffuse(0.5))], light, cam)
    res = fit(scene, _targets(truth), ["albedo_texture"], FitSettings(iterations=60, spp=4, texture_size=8))
    tex = scene.objects[0].material.albedo
    assert tex.shape == (8, 8, 3)
    inner = (slice(1, 7), slice(1, 7))  # the border texels are seen blended with their wrapped neighbours
    assert float((tex[inner] - checker[inner]).abs().mean()) < 0.05
    assert res.history[-1]["total"] < 0.05 * res.history[0]["total"]


def test_environment_map_of_a_sphere(one_thread):
    sky = torch.full((4, 8, 3), 0.2)
    sky[:2] = torch.tensor([1.5, 1.2, 0.9])  # a bright upper half
    truth = _sphere_scene(ir.Diffuse(0.7), [ir.EnvironmentLight(sky)], views=2, size=24)
    scene = _sphere_scene(ir.Diffuse(0.7), [ir.EnvironmentLight(0.5)], views=2, size=24)
    res = fit(scene, _targets(truth), ["environment"], FitSettings(iterations=60, spp=8, environment_size=(4, 8)))
    L = scene.lights[0].radiance
    assert L.shape == (4, 8, 3)
    assert float(L[:2].mean()) > 2 * float(L[2:].mean())  # the bright half found where it is
    assert res.history[-1]["total"] < 0.1 * res.history[0]["total"]


def _small_fit(out, iterations, interrupt_at=None, spp=2, control_variate=False):
    truth = _sphere_scene(ir.Diffuse((0.7, 0.5, 0.3)), [ir.DirectionalLight(SUN, 3.0)], views=1, size=16)
    scene = _sphere_scene(ir.Diffuse(0.5), [ir.DirectionalLight((0.0, -0.4, -1.0), 3.0)], views=1, size=16)

    def stop(k, sc):
        if k == interrupt_at:
            raise KeyboardInterrupt

    return scene, fit(scene, _targets(truth, 16), ["albedo", "sun"], FitSettings(iterations=iterations, spp=spp,
                                                                                   checkpoint_every=2,
                                                                                   control_variate=control_variate),
                      out=out, resume=out is not None and interrupt_at is None, on_checkpoint=stop)


@pytest.mark.parametrize("control_variate", [False, True], ids=["plain", "control_variate"])
def test_a_resumed_fit_ends_where_the_uninterrupted_one_does(tmp_path, one_thread, control_variate):
    whole, _ = _small_fit(None, 6, control_variate=control_variate)
    with pytest.raises(FitInterrupted) as stop:
        _small_fit(tmp_path, 6, interrupt_at=4, control_variate=control_variate)
    assert stop.value.result.iterations == 4 and stop.value.result.interrupted
    assert (tmp_path / "checkpoint.pt").is_file()
    resumed, res = _small_fit(tmp_path, 6, control_variate=control_variate)
    assert res.iterations == 6 and len(res.history) == 6
    assert [h["iteration"] for h in res.history] == list(range(6))
    a, b = whole.objects[0].material.albedo, resumed.objects[0].material.albedo
    assert torch.allclose(a, b, rtol=1e-5, atol=1e-6), (a, b)
    assert torch.allclose(whole.lights[0].direction, resumed.lights[0].direction, rtol=1e-5, atol=1e-6)


def test_a_checkpoint_of_other_settings_is_refused(tmp_path, one_thread):
    _small_fit(tmp_path, 2, interrupt_at=-1)
    with pytest.raises(ValueError, match="resume: the checkpoint .* other inputs or settings"):
        truth = _sphere_scene(ir.Diffuse(0.7), [ir.DirectionalLight(SUN, 3.0)], views=1, size=16)
        fit(truth, _targets(truth, 16), ["albedo", "sun"], FitSettings(iterations=4, spp=3, checkpoint_every=2),
            out=tmp_path, resume=True)


@pytest.mark.parametrize("unknowns, match", [
    (["albedo", "albedo_texture"], "not both"),
    (["glossiness"], "expected a non-empty subset"),
    (["albedo_texture"], "needs a mesh with uv coordinates"),
])
def test_unknowns_refused_with_the_reason(unknowns, match):
    scene = _sphere_scene(ir.Diffuse(0.5), [ir.DirectionalLight(SUN, 3.0)], views=1, size=16)
    with pytest.raises(ValueError, match=match):
        fit(scene, torch.zeros(16, 16, 3), unknowns, FitSettings(iterations=1))


def test_sun_without_a_directional_light_and_targets_of_the_wrong_size():
    scene = _sphere_scene(ir.Diffuse(0.5), [ir.PointLight((1, 1, 3), 10.0)], views=1, size=16)
    with pytest.raises(ValueError, match="'sun' needs a directional light"):
        fit(scene, torch.zeros(16, 16, 3), ["sun"], FitSettings(iterations=1))
    with pytest.raises(ValueError, match=r"targets: expected images \[16, 16, 3\]"):
        fit(scene, torch.zeros(8, 16, 3), ["albedo"], FitSettings(iterations=1))


# ---- the command ---------------------------------------------------------------------------------------------

def _inputs(folder, views=2, size=16):
    """images/, cameras.json and light.json of a sphere of albedo (0.7, 0.5, 0.3) under a sun."""
    truth = _sphere_scene(ir.Diffuse((0.7, 0.5, 0.3)), [ir.DirectionalLight(SUN, 3.0)], views=views, size=size)
    images = folder / "images"
    images.mkdir()
    targets = _targets(truth, 16)
    for v, img in enumerate(targets if targets.dim() == 4 else targets[None]):
        np.save(images / f"view_{v}.npy", img.numpy())
    import trimesh  # the mesh goes through a file, as a user's does

    sphere = icosphere(3)
    trimesh.Trimesh(sphere.vertices.numpy(), sphere.faces.numpy()).export(folder / "sphere.ply")
    (folder / "cameras.json").write_text(json.dumps([c.to_json() for c in truth.cameras]))
    (folder / "light.json").write_text(json.dumps({"type": "directional", "direction": [0.0, -0.4, -1.0],
                                                   "irradiance": 3.0}))
    return ["--mesh", str(folder / "sphere.ply"), "--images", str(images), "--cameras", str(folder / "cameras.json"),
            "--light", str(folder / "light.json"), "--spp", "2", "--quiet"]


def test_fit_command_writes_its_results_and_resumes(tmp_path, one_thread):
    args = _inputs(tmp_path)
    out = tmp_path / "out"
    assert cli_main(["fit", *args, "--fit", "albedo,sun", "--iterations", "4", "--checkpoint-every", "2",
                     "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["iterations"] == 4 and not result["interrupted"] and len(result["history"]) == 4
    assert result["material"]["type"] == "diffuse" and len(result["material"]["albedo"]) == 3
    assert result["light"][0]["type"] == "directional" and result["loss"]["final"] < result["loss"]["initial"]
    for name in ("compare.png", "loss.png", "final_000.png", "final_001.png", "progress/00000.png",
                 "progress/00004.png"):
        assert (out / name).is_file(), name
    light = ir.scene.light.parse_light(result["light"])  # the fitted light reads back as light JSON
    assert isinstance(light[0], ir.DirectionalLight)
    # a second run into the same folder without --resume is refused and overwrites nothing
    before = (out / "result.json").read_bytes()
    assert cli_main(["fit", *args, "--fit", "albedo,sun", "--iterations", "4", "--out", str(out)]) == 2
    assert (out / "result.json").read_bytes() == before
    assert cli_main(["fit", *args, "--fit", "albedo,sun", "--iterations", "6", "--checkpoint-every", "2",
                     "--out", str(out), "--resume"]) == 0
    assert json.loads((out / "result.json").read_text())["iterations"] == 6


def test_fit_command_with_the_linear_solver(tmp_path, one_thread, capsys):
    args = _inputs(tmp_path)
    out = tmp_path / "out"
    assert cli_main(["fit", *args, "--fit", "albedo", "--solver", "linear", "--iterations", "4",
                     "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["iterations"] == 4 and [h["round"] for h in result["history"]] == [0, 1]
    assert result["loss"]["final"] < 0.6 * result["loss"]["initial"]  # the sun of light.json is off: not 0
    assert (out / "loss.png").is_file() and (out / "checkpoint.pt").is_file()
    assert cli_main(["fit", *args, "--fit", "albedo,sun", "--solver", "linear", "--out", str(tmp_path / "o2")]) == 2
    assert "solver 'linear' fits one of" in capsys.readouterr().err


def test_fit_command_refuses_bad_input(tmp_path, capsys):
    args = _inputs(tmp_path)
    out = str(tmp_path / "out")
    assert cli_main(["fit", *args, "--fit", "shininess", "--out", out]) == 2
    assert "fit: expected comma-separated unknowns" in capsys.readouterr().err
    (tmp_path / "images" / "view_9.npy").write_bytes((tmp_path / "images" / "view_0.npy").read_bytes())
    assert cli_main(["fit", *args, "--fit", "albedo", "--out", out]) == 2
    assert "3 images" in capsys.readouterr().err


def test_sigterm_leaves_a_checkpoint_and_a_partial_result(tmp_path):
    args = _inputs(tmp_path, views=1)
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "invrender.cli", "fit", *args, "--fit", "albedo",
                             "--iterations", "100000", "--checkpoint-every", "1", "--out", str(out)], env=env,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "checkpoint.pt").is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert (out / "checkpoint.pt").is_file(), proc.stderr.read() if proc.poll() is not None else "no checkpoint"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 130
    result = json.loads((out / "result.json").read_text())
    assert result["interrupted"] and result["iterations"] >= 1
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == result["iterations"]
