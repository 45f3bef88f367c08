"""`invrender track`: the pose of an object in every image of a sequence, each frame from the previous frames'
constant-velocity prediction, failed frames flagged and the track re-acquired.

    invrender track --mesh M --images DIR --camera cam.json [--init pose.json] --light light.json --out OUT
                    [--albedo A] [--features intensity] [--jacobian lstsq|central|learned|autodiff]
                    [--backend invrender|mitsuba] [--pyramid 1,0] [--max-iters N] [--spp S]
                    [--reacquire previous|multistart|none] [--estimate-light] [--truth poses.json] [--resume]
                    [--ray auto|HOST:PORT --ray-workers W]

reads the images of DIR (PNG, JPEG, EXR, NPY) in name order and writes into OUT: track.jsonl (one JSON object per
frame, appended as it is solved: {"frame", "pose": {"R", "t"}, "iterations", "converged", "stopped", "light", "seconds",
"residual", "flagged", "reason", ...}), summary.json (frames, flagged, re-acquired, time, renders; errors against
--truth), track.png (pose and residual over the frames) and overlay.gif (each image with the fitted model's
outline in red). Without --init the first frame is found by the multi-start search. --resume continues the
track.jsonl of an earlier run in OUT (a run cut short loses at most the frame it was solving).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

from ..features import NAMES as FEATURE_NAMES
from ..features.base import luminance
from ..imageio_utils import (
    append_json_line,
    read_json_lines,
    save_figure,
    write_gif,
    write_json,
)
from ..scene.camera import Camera
from ..scene.checks import check_render_memory, read_json
from ..scene.light import light_to_json, parse_light
from ..scene.material import Diffuse
from ..scene.mesh import Mesh
from ..scene.pose import Pose, so3_log
from ..scene.scene import Object, Scene
from .fit_cli import list_images, read_view
from .multistart import camera_to_world, reference_depth
from .pose import JACOBIANS, render_pose
from .pose_cli import (
    BACKENDS,
    _pyramid,
    add_ray_arguments,
    command_main,
    load_mesh_and_camera,
    make_backend,
    parse_albedo,
)
from .track import REACQUIRE, FrameResult, Tracker

GIF_FRAMES = 120  # overlay.gif shows every k-th frame of a longer sequence


def read_truths(path: str, count: int) -> list[Pose]:
    """--truth: a JSON list of poses {"R", "t"}, one per image."""
    data = read_json(path, "truth")
    if not isinstance(data, list) or len(data) != count:
        got = f"a list of {len(data)}" if isinstance(data, list) else type(data).__name__
        raise ValueError(f"truth: expected a JSON list of {count} poses (one per image), got {got}")
    return [Pose.from_json(d, f"truth[{i}]") for i, d in enumerate(data)]


def _frames(files: list[Path], camera: Camera):
    for f in files:
        yield f.name, read_view(f, camera)


def resume_frames(path: Path, names: list[str]) -> list[FrameResult]:
    """The frames of an earlier run's track.jsonl, checked against the images' names in order."""
    done = []
    for i, data in enumerate(read_json_lines(path, repair=True)):
        try:
            done.append(FrameResult.from_json(data))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"resume: line {i + 1} of {path} is not a frame of `invrender track` "
                             f"({type(exc).__name__}: {exc})") from None
    for i, f in enumerate(done):
        if i >= len(names) or f.frame != names[i]:
            expected = names[i] if i < len(names) else "no more images"
            raise ValueError(f"resume: {path} holds frame {f.frame!r} at position {i}, the images give "
                             f"{expected!r}; not the same sequence")
    return done


def in_front(camera: Camera, mesh: Mesh) -> Pose:
    """A placeholder pose for the scene when no --init is given: the object on the optical axis, spanning about
    half the image (the backend renders the solver's poses, never this one)."""
    d = reference_depth(camera, float(mesh.vertices.detach().double().norm(dim=1).max()))
    pose = camera_to_world(camera, torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, d], dtype=torch.float64))
    return Pose(pose.R.to(mesh.vertices.dtype), pose.translation.to(mesh.vertices.dtype))


# ---- outputs ------------------------------------------------------------------------------------------------

def summarise(frames: list[FrameResult]) -> dict:
    """summary.json: counts, time, renders and (with a truth) error statistics of the good frames."""
    good = [f for f in frames if not f.flagged]
    out = {"frames": len(frames), "flagged": [f.frame for f in frames if f.flagged],
           "reacquired": [f.frame for f in frames if f.reacquired],
           "converged": sum(f.converged for f in frames), "seconds": sum(f.seconds for f in frames),
           "renders": sum(f.renders for f in frames), "perturbed_renders": sum(f.perturbed_renders for f in frames),
           "median_residual": statistics.median([f.residual for f in good]) if good else None}
    for key in ("rot_deg", "trans_m"):
        values = [f.errors[key] for f in good if key in f.errors]
        if values:
            out[key] = {"median": statistics.median(values), "max": max(values)}
    return out


def plot_track(path: Path, frames: list[FrameResult]) -> Path:
    """track.png: translation components, rotation angle from the first frame, and the relative residual per
    frame (flagged frames marked), plus the errors against the truth when known."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = np.array([f.index for f in frames])
    t = np.array([f.pose.translation.detach().double().tolist() for f in frames])
    R0 = frames[0].pose.R.detach().double()
    angle = np.array([math.degrees(float(so3_log(R0.T @ f.pose.R.detach().double()).norm())) for f in frames])
    rho = np.array([f.residual if math.isfinite(f.residual) else np.nan for f in frames])
    bad = np.array([f.flagged for f in frames])
    has_err = "rot_deg" in frames[0].errors
    fig, axes = plt.subplots(1, 4 if has_err else 3, figsize=(16 if has_err else 12, 3.4), squeeze=False)
    ax = axes[0]
    for i, c in enumerate("xyz"):
        ax[0].plot(k, t[:, i], ".-", label=f"t_{c}")
    ax[0].set(xlabel="frame", ylabel="scene units", title="translation")
    ax[0].legend()
    ax[1].plot(k, angle, ".-", color="C3")
    ax[1].set(xlabel="frame", ylabel="degrees", title="rotation from the first frame")
    ax[2].semilogy(k[~bad], rho[~bad], "o", color="C0", label="good")
    if bad.any():
        ax[2].semilogy(k[bad], np.where(np.isfinite(rho[bad]), rho[bad], np.nanmax(rho, initial=1.0)), "x",
                       color="C3", label="flagged")
    ax[2].set(xlabel="frame", ylabel="‖I(x) − I‖² / ‖I‖²", title="relative residual")
    ax[2].legend()
    if has_err:
        ax[3].semilogy(k, [max(f.errors["rot_deg"], 1e-6) for f in frames], ".-", label="rotation (deg)")
        ax[3].semilogy(k, [max(f.errors["trans_m"], 1e-9) for f in frames], ".-", label="translation")
        ax[3].set(xlabel="frame", title="error against the truth")
        ax[3].legend()
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return save_figure(path, fig)


def overlay(image: torch.Tensor, render: torch.Tensor) -> torch.Tensor:
    """The observed image [H, W, C] in grey with the outline of the render's lit pixels in red [H, W, 3]."""
    grey = luminance(image.clamp(0, 1))[..., None].expand(*image.shape[:2], 3).clone()
    lit = luminance(render) > 0.05 * float(luminance(render).max().clamp_min(1e-12))
    inner = lit.clone()
    inner[1:-1, 1:-1] = lit[1:-1, 1:-1] & lit[:-2, 1:-1] & lit[2:, 1:-1] & lit[1:-1, :-2] & lit[1:-1, 2:]
    edge = lit & ~inner
    grey[edge] = torch.tensor([1.0, 0.0, 0.0])
    return grey


# ---- the command ----------------------------------------------------------------------------------------------

def add_track_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of `invrender track`."""
    parser.add_argument("--mesh", required=True, help="the object's mesh (OBJ, PLY, STL, GLB/glTF)")
    parser.add_argument("--images", required=True, help="folder of the sequence's images (PNG, EXR, NPY), name order")
    parser.add_argument("--camera", required=True, help="camera JSON {fx, fy, cx, cy, width, height[, extrinsics]}")
    parser.add_argument("--init", default=None,
                        help="pose JSON {R, t} of the first frame (default: the multi-start search)")
    parser.add_argument("--light", required=True, help="light JSON (directional, point, environment, or a list)")
    parser.add_argument("--albedo", default="0.7", help="diffuse albedo: a number or r,g,b (default 0.7)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--features", default="intensity", choices=FEATURE_NAMES, help="feature extractor")
    parser.add_argument("--jacobian", default="lstsq", choices=JACOBIANS,
                        help="Jacobian source (learned: one regressor trained over the whole sequence)")
    parser.add_argument("--backend", default="invrender", choices=BACKENDS, help="renderer")
    parser.add_argument("--pyramid", default="1,0", help="feature pyramid levels per frame, coarse first")
    parser.add_argument("--max-iters", type=int, default=10, help="LM trial steps per pyramid level and frame")
    parser.add_argument("--spp", type=int, default=8, help="samples per pixel of the renders")
    parser.add_argument("--seed", type=int, default=0, help="render seed (common random numbers)")
    parser.add_argument("--estimate-light", action="store_true",
                        help="solve for the sun direction and an exposure / albedo scale with the pose")
    add_ray_arguments(parser)
    parser.add_argument("--reacquire", default="previous", choices=REACQUIRE,
                        help="how a failed frame is retried: from the last good pose, then the multi-start search")
    parser.add_argument("--truth", default=None, help="JSON list of the true poses, one per image (errors)")
    parser.add_argument("--resume", action="store_true", help="continue OUT/track.jsonl of an earlier run")
    parser.add_argument("--no-gif", action="store_true", help="skip overlay.gif")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def run_track(args: argparse.Namespace) -> int:
    """Run `invrender track` with parsed `args`; returns 0. Bad inputs raise ValueError naming the option."""
    from tqdm.auto import tqdm

    if not isinstance(args.spp, int) or args.spp < 1:
        raise ValueError(f"spp: expected a positive integer, got {args.spp!r}")
    if not isinstance(args.max_iters, int) or args.max_iters < 1:
        raise ValueError(f"max_iters: expected an integer >= 1, got {args.max_iters!r}")
    pyramid = _pyramid(args.pyramid)
    files = list_images(args.images)
    mesh, camera = load_mesh_and_camera(args)
    init = Pose.from_json(read_json(args.init, "init"), "init") if args.init else None
    truths = read_truths(args.truth, len(files)) if args.truth else None
    lights = parse_light(read_json(args.light, "light"), folder=Path(args.light).parent)
    for _ in _frames(files, camera):                 # every image readable and of the camera's size, before the work
        pass
    out = Path(args.out)
    log = out / "track.jsonl"
    if log.exists() and not args.resume:
        raise ValueError(f"out: {log} exists from an earlier run; pass --resume to continue it or choose "
                         f"another --out")
    scene = Scene([Object(mesh, Diffuse(parse_albedo(args.albedo)), init or in_front(camera, mesh))], lights, camera)
    check_render_memory(scene, args.spp)
    backend = make_backend(args.backend, scene, args.spp, args.seed, args.ray, args.ray_workers)
    tracker = Tracker(backend, camera, mesh, reacquire=args.reacquire, features=args.features,
                      jacobian=args.jacobian, pyramid=pyramid, max_iters=args.max_iters,
                      estimate_light=args.estimate_light)
    if args.resume and log.exists():
        tracker.frames = resume_frames(log, [f.name for f in files])
    light = [light_to_json(x) for x in lights]
    bar = tqdm(total=len(files), initial=len(tracker.frames), desc="track", disable=args.quiet)
    for frame in tracker.track(_frames(files, camera), init, truths):
        append_json_line(log, frame.to_json(light))
        bar.update(1)
        bar.set_postfix(residual=f"{frame.residual:.3g}", flagged=sum(f.flagged for f in tracker.frames))
    bar.close()
    frames = tracker.frames
    write_json(out / "summary.json", summarise(frames))
    plot_track(out / "track.png", frames)
    if not args.no_gif:
        every = max(1, math.ceil(len(frames) / GIF_FRAMES))
        shown = [(image, f) for (_, image), f in zip(_frames(files, camera), frames)][::every]
        write_gif(out / "overlay.gif", [overlay(image, render_pose(backend, f.pose, f.light, f.exposure))
                                        for image, f in shown])
    if not args.quiet:
        flagged = sum(f.flagged for f in frames)
        print(f"{len(frames)} frames, {flagged} flagged, {sum(f.seconds for f in frames):.1f} s; results in {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m invrender.tasks.track_cli ...`: run_track, bad input reported as an error (exit code 2)."""
    return command_main("invrender track", add_track_arguments, run_track, argv, __doc__)


if __name__ == "__main__":
    sys.exit(main())
