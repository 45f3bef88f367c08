"""Tracking a sequence (`invrender track`, tasks.track) and the wide-basin multi-start search (tasks.multistart):
the constant-velocity prediction, a short synthetic approach tracked end to end with every output file, a dropped
and a corrupted frame flagged and the track re-acquired, a resumed run equal to an uninterrupted one, a learned
Jacobian living across frames, a pose recovered with no start and from a 90-degree error, and the input checks."""

import argparse
import json

import pytest
import torch

import invrender as ir
from invrender.backends.invrender_backend import InvrenderBackend
from invrender.imageio_utils import read_json_lines, write_npy
from invrender.models import satellite
from invrender.scene.pose import quaternion_to_matrix, rotation_error_deg, se3_exp
from invrender.tasks.demo import perturbed
from invrender.tasks.multistart import covering_angle_deg, multistart_pose, super_fibonacci_rotations
from invrender.tasks.pose import pose_errors
from invrender.tasks.track import FrameResult, Tracker, predict_pose
from invrender.tasks.track_cli import add_track_arguments, run_track

SIZE = 48
SUN = {"type": "directional", "direction": [-0.4, 0.5, 1.0], "irradiance": 3.0}
P0 = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1])), torch.tensor([0.3, -0.2, 13.0]))
XI = torch.tensor([0.0, 0.06, 0.02, 0.02, 0.01, -0.3])   # per frame: tumble (rad) and approach (m)
FRAMES = 7


pytestmark = pytest.mark.usefixtures("two_threads")


@pytest.fixture(scope="module")
def mesh():
    return satellite(0)


def camera(size=SIZE):
    return ir.Camera(2.2 * size, 2.2 * size, size / 2, size / 2, size, size)


def truth(k: int) -> ir.Pose:
    """The k-th pose of the approach: turned about the object's centre and moved towards the camera."""
    return P0.retract(XI * k)


def observe(mesh, pose, seed, size=SIZE):
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), pose)], [ir.DirectionalLight(SUN["direction"], 3.0)],
                     camera(size))
    return ir.render(scene, spp=32, seed=seed)


def backend(mesh, size=SIZE, spp=4):
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), P0)], [ir.DirectionalLight(SUN["direction"], 3.0)],
                     camera(size))
    return InvrenderBackend(scene, spp=spp)


@pytest.fixture(scope="module")
def sequence(mesh):
    return [(f"frame_{k:03d}.npy", observe(mesh, truth(k), 100 + k)) for k in range(FRAMES)]


def test_the_prediction_continues_a_constant_screw_motion():
    xi = torch.tensor([0.02, -0.05, 0.03, 0.1, -0.2, 0.3], dtype=torch.float64)
    T0 = P0.matrix.double()
    poses = [ir.Pose(ir.Rotation("matrix", T[:3, :3]), T[:3, 3])
             for T in (se3_exp(xi * k) @ T0 for k in range(6))]
    for good, k in (([(0, poses[0]), (1, poses[1])], 2), ([(1, poses[1]), (3, poses[3])], 5)):
        p = predict_pose(good, k)
        assert torch.allclose(p.matrix.double(), poses[k].matrix, atol=1e-9), k
    assert torch.equal(predict_pose([(3, poses[3])], 4).R, poses[3].R)            # one frame: no velocity
    assert torch.equal(predict_pose([(0, poses[0]), (1, poses[1])], 9).R, poses[1].R)  # a long gap drops it
    with pytest.raises(ValueError, match="good"):
        predict_pose([], 0)


def test_a_sequence_with_a_dropped_and_a_corrupted_frame(mesh, sequence):
    """Frame 3 is black (a dropout), frame 5 shows the object 100 degrees away (a glitch): both flagged, their
    poses the track's prediction, the frames after them re-acquired; every good frame within 1 deg and 1 % of
    the range."""
    frames = list(sequence)
    frames[3] = (frames[3][0], torch.zeros_like(frames[3][1]))
    frames[5] = (frames[5][0], observe(mesh, perturbed(truth(5), 100.0, 0.0, 3), 7))
    tracker = Tracker(backend(mesh), camera(), mesh, pyramid=(1, 0), max_iters=10)
    results = list(tracker.track(frames, perturbed(P0, 3.0, 0.02, 1), [truth(k) for k in range(FRAMES)]))
    assert [f.flagged for f in results] == [False, False, False, True, False, True, False]
    assert "black" in results[3].reason and results[3].renders == 0
    assert "residual" in results[5].reason and results[5].attempts == 2            # prediction, then previous
    assert [f.reacquired for f in results] == [False] * 4 + [True, False, True]
    for f in results:
        limit = (1.0, 0.01 * 13) if not f.flagged else (3.0, 0.05 * 13)            # flagged: the prediction
        assert f.errors["rot_deg"] < limit[0] and f.errors["trans_m"] < limit[1], (f.frame, f.errors)
    good = [f.residual for f in results if not f.flagged]
    assert max(good) < 0.05 and results[5].residual > 4 * sorted(good)[len(good) // 2]


def test_a_learned_jacobian_lives_across_the_frames(mesh, sequence):
    tracker = Tracker(backend(mesh), camera(), mesh, jacobian="learned", pyramid=(1, 0), max_iters=10)
    results = list(tracker.track(sequence[:5], perturbed(P0, 3.0, 0.02, 1), [truth(k) for k in range(5)]))
    assert len(tracker.learned) == 2                                            # one regressor per level
    assert sum(source.predictions for source in tracker.learned) > 0
    assert not any(f.flagged for f in results)
    assert all(f.errors["rot_deg"] < 1.0 and f.errors["trans_m"] < 0.13 for f in results), \
        [f.errors for f in results]


def test_the_super_fibonacci_rotations_cover_so3():
    R = super_fibonacci_rotations(256)
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(256, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(256, dtype=torch.float64))
    probes = ir.Rotation.from_axis_angle(torch.randn(400, 3, generator=torch.Generator().manual_seed(0),
                                                     dtype=torch.float64)).matrix
    nearest = rotation_error_deg(probes[:, None], R[None]).amin(1)
    random = quaternion_to_matrix(torch.randn(256, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    nearest_random = rotation_error_deg(probes[:, None], random[None]).amin(1)
    theta = covering_angle_deg(256)
    assert 20 < theta < 30 and theta < float(nearest.max()) < 1.5 * theta
    assert float(nearest.max()) < 0.8 * float(nearest_random.max())
    assert float(nearest.mean()) < 0.95 * float(nearest_random.mean())


def test_multistart_finds_the_pose_with_no_start(mesh):
    size = 64
    x = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([2.0, 1.0, -0.5])), torch.tensor([0.3, -0.2, 12.0]))
    image = observe(mesh, x, 7, size)
    res = multistart_pose(backend(mesh, size), image, camera(size), mesh, progress=False, truth=x)
    e = pose_errors(res.pose, x)
    assert e["rot_deg"] < 1.5 and e["trans_m"] < 0.1, e
    assert res.residual < 0.02 and res.candidates == 512 and len(res.ranked) == 2
    with pytest.raises(ValueError, match="not in view"):
        multistart_pose(backend(mesh, size), torch.zeros(size, size, 3), camera(size), mesh, progress=False)
    with pytest.raises(ValueError, match="keep"):
        multistart_pose(backend(mesh, size), image, camera(size), mesh, keep=0, progress=False)


# ---- the command ----------------------------------------------------------------------------------------------

@pytest.fixture
def files(tmp_path, sequence):
    images = tmp_path / "images"
    images.mkdir()
    for name, image in sequence:
        write_npy(images / name, image)
    cam = camera().to_json()
    del cam["extrinsics"]
    data = {"camera": cam, "init": perturbed(P0, 3.0, 0.02, 1).to_json(), "light": SUN,
            "truth": [truth(k).to_json() for k in range(FRAMES)]}
    for name, value in data.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(value))
    satellite_obj = tmp_path / "sat.obj"
    import trimesh

    m = satellite(0)
    trimesh.Trimesh(m.vertices.numpy(), m.faces.numpy(), process=False).export(satellite_obj)
    return tmp_path


def track_args(d, out="out", **over):
    argv = ["--mesh", str(d / "sat.obj"), "--images", str(d / "images"), "--camera", str(d / "camera.json"),
            "--init", str(d / "init.json"), "--light", str(d / "light.json"), "--out", str(d / out),
            "--truth", str(d / "truth.json"), "--quiet"]
    args = add_track_arguments(argparse.ArgumentParser()).parse_args(argv)
    for k, v in over.items():
        setattr(args, k, v)
    return args


def test_the_command_writes_the_track_and_resumes_it(files):
    d = files
    assert run_track(track_args(d)) == 0
    out = d / "out"
    for name in ("track.jsonl", "summary.json", "track.png", "overlay.gif"):
        assert (out / name).is_file(), name
    lines = read_json_lines(out / "track.jsonl")
    assert [x["frame"] for x in lines] == [f"frame_{k:03d}.npy" for k in range(FRAMES)]
    for x in lines:
        assert {"frame", "pose", "iterations", "converged", "stopped", "light", "seconds"} <= set(x)
        assert x["light"] == [{"type": "directional", "direction": pytest.approx(
            (torch.tensor(SUN["direction"]) / torch.tensor(SUN["direction"]).norm()).tolist()),
            "irradiance": 3.0}]
        assert not x["flagged"] and x["rot_deg"] < 1.0 and x["trans_m"] < 0.13, x
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == FRAMES and summary["flagged"] == [] and summary["rot_deg"]["max"] < 1.0

    with pytest.raises(ValueError, match="--resume"):                         # never overwrite a track
        run_track(track_args(d))
    text = (out / "track.jsonl").read_text().splitlines(keepends=True)
    (out / "track.jsonl").write_text("".join(text[:3]) + text[3][:40])         # killed while writing frame 3
    assert run_track(track_args(d, resume=True, no_gif=True)) == 0
    resumed = read_json_lines(out / "track.jsonl")
    assert len(resumed) == FRAMES and resumed[:3] == lines[:3]
    for a, b in zip(resumed[3:], lines[3:]):                                   # the same as the uninterrupted run
        assert torch.allclose(torch.tensor(a["pose"]["R"]), torch.tensor(b["pose"]["R"]), atol=1e-5)
        assert torch.allclose(torch.tensor(a["pose"]["t"]), torch.tensor(b["pose"]["t"]), atol=1e-4)
    assert FrameResult.from_json(resumed[4]).to_json(resumed[4]["light"]) == resumed[4]


def test_the_command_recovers_a_90_degree_error_by_the_multistart_search(files):
    d = files
    (d / "far.json").write_text(json.dumps(perturbed(P0, 90.0, 0.02, 2).to_json()))
    args = track_args(d, "far", init=str(d / "far.json"), reacquire="multistart", no_gif=True)
    (d / "images" / "frame_002.npy").unlink()
    for k in range(3, FRAMES):
        (d / "images" / f"frame_{k:03d}.npy").unlink()
    (d / "truth.json").write_text(json.dumps([truth(k).to_json() for k in range(2)]))
    assert run_track(args) == 0
    lines = read_json_lines(d / "far" / "track.jsonl")
    assert lines[0]["start"] == "multistart" and lines[0]["attempts"] == 2
    assert all(x["rot_deg"] < 1.5 and not x["flagged"] for x in lines), lines


def test_the_command_rejects_bad_inputs_naming_the_option(files):
    d = files
    (d / "empty").mkdir()
    with pytest.raises(ValueError, match="images: no image"):
        run_track(track_args(d, images=str(d / "empty")))
    (d / "two.json").write_text(json.dumps([truth(0).to_json()] * 2))
    with pytest.raises(ValueError, match="truth: expected a JSON list of 7 poses"):
        run_track(track_args(d, truth=str(d / "two.json")))
    write_npy(d / "images" / "frame_009.npy", torch.zeros(40, SIZE, 3))
    with pytest.raises(ValueError, match="images: frame_009.npy is 48x40 pixels"):
        run_track(track_args(d, truth=None))
    (d / "images" / "frame_009.npy").unlink()
    other = d / "other.jsonl"
    other.write_text(json.dumps({"frame": "elsewhere.png"}) + "\n")
    (d / "out2").mkdir()
    (d / "out2" / "track.jsonl").write_text(other.read_text())
    with pytest.raises(ValueError, match="resume: line 1 .* is not a frame"):
        run_track(track_args(d, out="out2", resume=True, truth=None))
    with pytest.raises(ValueError, match="max_iters"):
        run_track(track_args(d, max_iters=0))
