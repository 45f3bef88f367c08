"""`ir.tasks.reconstruct.reconstruct` and `invrender reconstruct`: a small ellipsoid recovered from a sphere in
seconds, resume equal to an uninterrupted run (across a stage's remeshing), a SIGKILLed run resumed; the
remeshing, the Chamfer distance and the starting sphere on their own."""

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
import trimesh

import invrender as ir
from invrender.cli import main as cli_main
from invrender.diagnostics.chamfer import chamfer_distance
from invrender.models.primitives import icosphere_part
from invrender.optim.remesh import isotropic_remesh, mean_edge_length, subdivide
from invrender.tasks.reconstruct import ReconstructInterrupted, ReconstructSettings, initial_sphere, reconstruct

LIGHTS = [ir.DirectionalLight((-0.4, -0.6, -0.7), 3.0), ir.EnvironmentLight(0.15)]


def _ellipsoid():
    V, F = icosphere_part(3, 1.0)
    return torch.tensor(V * np.array([1.0, 0.7, 0.5]), dtype=torch.float32), torch.tensor(F)


def _cameras(n: int, size: int) -> list:
    golden = math.pi * (3 - math.sqrt(5))
    out = []
    for i in range(n):  # a Fibonacci spiral of directions around the object
        y = 1 - 2 * (i + 0.5) / n
        r = math.sqrt(1 - y * y)
        d = np.array((r * math.cos(golden * i), y, r * math.sin(golden * i)))
        out.append(ir.Camera.look_at(eye=tuple(3.5 * d), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=40, width=size,
                                     height=size))
    return out


def _targets(cameras, albedo=(0.7, 0.6, 0.5)):
    V, F = _ellipsoid()
    scene = ir.Scene([ir.Object(ir.Mesh(V, F, shading="smooth"), ir.Diffuse(albedo))], LIGHTS, cameras)
    with torch.no_grad():
        return ir.render(scene, spp=16, seed=100)


def test_subdivide_keeps_a_closed_manifold_and_its_surface():
    V, F = (torch.tensor(a) for a in icosphere_part(1, 1.0))
    V2, F2 = subdivide(V.double(), F)
    assert F2.shape[0] == 4 * F.shape[0] and V2.shape[0] == V.shape[0] + 3 * F.shape[0] // 2
    assert torch.equal(V2[:V.shape[0]], V.double())
    mesh = trimesh.Trimesh(V2.numpy(), F2.numpy(), process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2
    assert mesh.area == pytest.approx(trimesh.Trimesh(V.numpy(), F.numpy(), process=False).area, rel=1e-12)
    assert mesh.volume > 0  # the winding kept outward


def test_isotropic_remeshing_evens_out_a_stretched_closed_surface():
    V, F = (torch.tensor(a) for a in icosphere_part(3, 1.0))
    V = V * torch.tensor([3.0, 1.0, 0.3], dtype=V.dtype)  # faces stretched 10 : 1
    h = 0.5 * mean_edge_length(V, F)
    V2, F2 = isotropic_remesh(V, F, h)
    mesh = trimesh.Trimesh(V2.double().numpy(), F2.numpy(), process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2 and mesh.volume > 0
    before = trimesh.Trimesh(V.double().numpy(), F.numpy(), process=False)
    assert mesh.volume == pytest.approx(before.volume, rel=0.03)  # projected onto the input surface
    e = (V2[F2[:, [1, 2, 0]]] - V2[F2]).norm(dim=-1)
    e0 = (V[F[:, [1, 2, 0]]] - V[F]).norm(dim=-1)
    assert float(e.max() / e.min()) < 0.25 * float(e0.max() / e0.min())
    assert abs(float(e.mean()) / h - 1) < 0.25
    open_mesh = F[:-1]  # a surface with a hole is not remeshed: the caller splits its edges
    assert isotropic_remesh(V, open_mesh, h) is None


def test_chamfer_distance_of_two_parallel_squares():
    V = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=torch.float64)
    F = torch.tensor([[0, 1, 2], [0, 2, 3]])
    d = chamfer_distance(V, F, V + torch.tensor([0, 0, 0.05]), F, points=20_000)
    assert d["chamfer"] == pytest.approx(0.05, rel=0.02)  # every nearest point straight across
    assert chamfer_distance(V, F, V, F, points=20_000)["chamfer"] < 0.01  # the sampling's own spacing


def test_initial_sphere_is_seen_whole_by_every_camera():
    cams = _cameras(6, 32)
    V, F = initial_sphere(cams, 2)
    assert V.mean(0).norm() < 1e-3  # the axes all pass through the origin
    for c in cams:
        uv, z = c.project(V)
        assert bool((z > 0).all()) and bool(((uv >= 0) & (uv <= 32)).all())
    with pytest.raises(ValueError, match="optical axes do not cross"):
        initial_sphere(cams[:1])


def test_an_ellipsoid_recovered_from_the_sphere_with_split_edges(one_thread):
    cams = _cameras(6, 32)
    V, F = _ellipsoid()
    V0, F0 = initial_sphere(cams, 2)
    start = chamfer_distance(V0, F0, V, F, 20_000)["chamfer"]
    settings = ReconstructSettings(iterations=60, stages=2, views=3, spp=2, lr=0.3, stage_lr=1.0, remesh="split")
    res = reconstruct(cams, _targets(cams), LIGHTS, settings)
    assert res.faces.shape[0] == 4 * F0.shape[0]  # every edge split between the two stages
    end = chamfer_distance(res.vertices, res.faces, V, F, 20_000)["chamfer"]
    assert end < 0.2 * start, (start, end)
    assert torch.allclose(res.albedo, torch.tensor([0.7, 0.6, 0.5]), atol=0.03), res.albedo
    assert trimesh.Trimesh(res.vertices.double().numpy(), res.faces.numpy(), process=False).is_watertight


def test_an_ellipsoid_recovered_with_isotropic_remeshing(one_thread):
    cams = _cameras(6, 32)
    V, F = _ellipsoid()
    V0, F0 = initial_sphere(cams, 2)
    start = chamfer_distance(V0, F0, V, F, 20_000)["chamfer"]
    settings = ReconstructSettings(iterations=60, stages=2, views=3, spp=2, lr=0.3, stage_lr=1.0)  # isotropic
    res = reconstruct(cams, _targets(cams), LIGHTS, settings)
    assert 2 * F0.shape[0] < res.faces.shape[0] < 8 * F0.shape[0] and not res.notes
    end = chamfer_distance(res.vertices, res.faces, V, F, 20_000)["chamfer"]
    assert end < 0.2 * start, (start, end)
    assert trimesh.Trimesh(res.vertices.double().numpy(), res.faces.numpy(), process=False).is_watertight


def test_a_resumed_reconstruction_ends_where_the_uninterrupted_one_does(tmp_path, one_thread):
    cams = _cameras(4, 32)
    targets = _targets(cams)
    s = ReconstructSettings(iterations=6, stages=2, subdivisions=1, views=2, spp=1, checkpoint_every=2)
    whole = reconstruct(cams, targets, LIGHTS, s)

    def stop(k, r):
        if k == 2:
            raise KeyboardInterrupt

    with pytest.raises(ReconstructInterrupted) as cut:
        reconstruct(cams, targets, LIGHTS, s, out=tmp_path, on_checkpoint=stop)
    assert cut.value.result.iterations == 2
    resumed = reconstruct(cams, targets, LIGHTS, s, out=tmp_path, resume=True)  # crosses the stage at 3
    assert resumed.iterations == 6 and [h["iteration"] for h in resumed.history] == list(range(6))
    assert torch.equal(whole.faces, resumed.faces)
    assert torch.allclose(whole.vertices, resumed.vertices, rtol=1e-5, atol=1e-6)
    assert torch.allclose(whole.albedo, resumed.albedo, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="other inputs or settings"):
        reconstruct(cams, targets, LIGHTS, ReconstructSettings(iterations=6, stages=2, subdivisions=1, views=2,
                                                               spp=2), out=tmp_path, resume=True)


def test_bad_input_is_refused_with_the_argument_named():
    cams = _cameras(2, 16)
    with pytest.raises(ValueError, match=r"targets: expected images \[2, 16, 16, 3\]"):
        reconstruct(cams, torch.zeros(1, 16, 16, 3), LIGHTS, ReconstructSettings(iterations=1))
    with pytest.raises(ValueError, match="stages: .* faces"):
        ReconstructSettings(stages=8).check()
    with pytest.raises(ValueError, match="lr: expected a value > 0"):
        ReconstructSettings(lr=0.0).check()
    with pytest.raises(ValueError, match="remesh: expected one of"):
        ReconstructSettings(remesh="loop").check()


def _inputs(folder, views=4, size=24):
    cams = _cameras(views, size)
    images = folder / "images"
    images.mkdir()
    for i, img in enumerate(_targets(cams)):
        np.save(images / f"{i:02d}.npy", img.numpy())
    V, F = _ellipsoid()
    trimesh.Trimesh(V.numpy(), F.numpy(), process=False).export(folder / "truth.ply")
    (folder / "cameras.json").write_text(json.dumps([c.to_json() for c in cams]))
    (folder / "light.json").write_text(json.dumps([{"type": "directional", "direction": [-0.4, -0.6, -0.7],
                                                    "irradiance": 3.0}, {"type": "environment", "radiance": 0.15}]))
    return ["--images", str(images), "--cameras", str(folder / "cameras.json"), "--light", str(folder / "light.json"),
            "--quiet", "--spp", "1", "--views", "2", "--stages", "2", "--subdivisions", "1"]


def test_reconstruct_command_writes_its_results(tmp_path, one_thread):
    args = _inputs(tmp_path)
    out = tmp_path / "out"
    assert cli_main(["reconstruct", *args, "--iterations", "4", "--checkpoint-every", "2", "--remesh", "split",
                     "--reference", str(tmp_path / "truth.ply"), "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["iterations"] == 4 and len(result["history"]) == 4 and result["faces"] == 320  # split: 4 x 80
    assert result["chamfer"]["chamfer"] > 0 and result["chamfer"]["bbox_diagonal"] == pytest.approx(2.64, rel=0.01)
    assert "chamfer" in result["history"][-1]
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) == 320 and mesh.is_watertight
    for name in ("compare.png", "loss.png", "progress/00000.png", "progress/00004.png", "checkpoint.pt"):
        assert (out / name).is_file(), name
    assert cli_main(["reconstruct", *args, "--iterations", "4", "--out", str(out)]) == 2  # refuses to overwrite


def test_a_killed_reconstruction_resumes(tmp_path):
    args = _inputs(tmp_path, views=2, size=16)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "invrender.cli", "reconstruct", *args, "--iterations", "60",
           "--checkpoint-every", "1", "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "checkpoint.pt").is_file() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert (out / "checkpoint.pt").is_file(), proc.stderr.read() if proc.poll() is not None else "no checkpoint"
    time.sleep(0.3)  # killed at any point, a checkpoint's write included
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    done = torch.load(out / "checkpoint.pt", weights_only=True)["iteration"]
    assert 1 <= done < 60
    assert cli_main([*cmd[3:], "--resume"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["iterations"] == 60 and [h["iteration"] for h in result["history"]] == list(range(60))


def test_the_hybrid_schedule_ends_with_the_path_tracer(one_thread):
    """path_iterations: the last iterations render by path tracing (their gradients through bounces included), the
    earlier ones by the direct integrator; the record says which, and the path stage moves the surface."""
    cams = _cameras(4, 24)
    V, F = _ellipsoid()
    targets = _targets(cams)
    base = dict(iterations=24, stages=1, views=2, spp=1, lr=0.3, checkpoint_every=0)
    direct = reconstruct(cams, targets, LIGHTS, ReconstructSettings(**base))
    hybrid = reconstruct(cams, targets, LIGHTS, ReconstructSettings(**base, path_iterations=6, path_depth=3))
    assert [h["integrator"] for h in hybrid.history] == ["direct"] * 18 + ["path"] * 6
    assert not torch.allclose(direct.vertices, hybrid.vertices)
    V0, F0 = initial_sphere(cams, 2)
    start = chamfer_distance(V0, F0, V, F, 20_000)["chamfer"]
    d_direct = chamfer_distance(direct.vertices, direct.faces, V, F, 20_000)["chamfer"]
    d_hybrid = chamfer_distance(hybrid.vertices, hybrid.faces, V, F, 20_000)["chamfer"]
    assert d_hybrid < 0.85 * start and d_hybrid < 1.1 * d_direct, (start, d_direct, d_hybrid)
    with pytest.raises(ValueError, match="path_iterations"):
        ReconstructSettings(iterations=10, path_iterations=11).check()
