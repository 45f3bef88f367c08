"""The Ray scale-out (backends.ray_backend, `--ray` of pose and track): a local cluster started on loopback with two
workers (`ray start --head`), a batch of views and a pose solve rendered on it equal to a local run, and the
cluster torn down. Skipped where ray is not installed (the optional extra `invrender[ray]`)."""

import functools
import os
import secrets
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import invrender as ir
from invrender.backends.invrender_backend import InvrenderBackend
from invrender.models import satellite
from invrender.tasks.demo import perturbed
from invrender.tasks.pose import estimate_pose
from invrender.tasks.pose_cli import make_backend

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'invrender[ray]')")

SIZE = 48
TRUTH = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1])), torch.tensor([0.0, 0.0, 12.0]))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _raylet_running() -> bool:
    try:
        return subprocess.run(["pgrep", "-f", "raylet"], capture_output=True).returncode == 0
    except FileNotFoundError:
        return False


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """`ray start --head` on 127.0.0.1 with two CPUs (two workers), joined by this process; stopped after."""
    ray_bin = Path(sys.executable).parent / "ray"
    if os.environ.get("RAY_ADDRESS") or _raylet_running():
        pytest.skip("a Ray cluster already runs on this machine; the test's `ray stop` would end it")
    port = free_port()
    # Ray's local clusters require token authentication: a fresh token for this cluster, in this process too
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    saved = {k: os.environ.get(k) for k in auth}
    os.environ.update(auth)
    env = dict(os.environ)
    temp = tmp_path_factory.mktemp("ray")
    try:
        start = subprocess.run([str(ray_bin), "start", "--head", "--node-ip-address", "127.0.0.1", "--port",
                                str(port), "--num-cpus", "2", "--include-dashboard", "false", "--temp-dir",
                                str(temp), "--disable-usage-stats"], capture_output=True, text=True, env=env,
                               timeout=120)
        if start.returncode != 0:
            pytest.skip(f"ray could not start a local cluster here: {start.stderr.strip()[-500:]}")
        ray.init(address=f"127.0.0.1:{port}", include_dashboard=False, log_to_driver=False)
        yield f"127.0.0.1:{port}"
    finally:
        ray.shutdown()
        subprocess.run([str(ray_bin), "stop", "--force"], capture_output=True, env=env, timeout=120)
        shutil.rmtree(temp, ignore_errors=True)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def scene():
    camera = ir.Camera(2.2 * SIZE, 2.2 * SIZE, SIZE / 2, SIZE / 2, SIZE, SIZE)
    return ir.Scene([ir.Object(satellite(0), ir.Diffuse(0.7), TRUTH)],
                    [ir.DirectionalLight([-0.4, 0.5, 1.0], 3.0)], camera)


def test_renders_and_a_solve_on_a_ray_cluster_equal_a_local_run(cluster):
    from invrender.backends.ray_backend import RayBackend

    local = InvrenderBackend(scene(), spp=4)
    remote = make_backend("invrender", scene(), 4, 0, ray=cluster, workers=2)
    assert isinstance(remote, RayBackend) and (remote.width, remote.height) == (SIZE, SIZE)
    poses = [perturbed(TRUTH, 3.0 * k, 0.01 * k, k) for k in range(5)]
    assert torch.allclose(remote.render(poses), local.render(poses), atol=1e-6)       # order kept over the workers
    sun = torch.tensor([0.2, 0.3, 1.0])
    assert torch.allclose(remote.with_sun(sun).render(poses[:3]), local.with_sun(sun).render(poses[:3]), atol=1e-6)

    target = ir.render(scene(), spp=16, seed=5)
    init = perturbed(TRUTH, 2.0, 0.02, 1)
    a = estimate_pose(local, "intensity", target, init, max_iters=4, progress=False)
    b = estimate_pose(remote, "intensity", target, init, max_iters=4, progress=False)
    assert a.iterations == b.iterations and a.renders == b.renders
    assert torch.allclose(a.pose.R, b.pose.R, atol=1e-5) and torch.allclose(a.pose.t, b.pose.t, atol=1e-4)
    remote.close()


def test_a_ray_backend_needs_a_factory_and_workers(cluster):
    from invrender.backends.ray_backend import RayBackend

    with pytest.raises(ValueError, match="factory"):
        RayBackend(scene(), address=cluster)
    with pytest.raises(ValueError, match="workers"):
        RayBackend(functools.partial(InvrenderBackend, scene()), workers=0, address=cluster)
