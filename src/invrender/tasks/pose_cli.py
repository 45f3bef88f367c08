"""`invrender pose`: estimate an object's pose in an image from a mesh, a camera, a light and a starting pose.

    invrender pose --mesh M --image I --camera cam.json --init pose.json --light light.json --albedo A --out DIR
                   [--features intensity] [--jacobian lstsq|central|learned|autodiff] [--backend invrender|mitsuba]
                   [--max-iters N] [--spp S] [--truth pose.json] [--estimate-light]

writes into DIR: result.json ({"pose": {"R", "t"}, "iterations", "converged", "history": [...]}, plus renders,
seconds, message, and with --estimate-light the fitted sun as light JSON under "light" and its "exposure"),
target.png (the input image), initial.png and final.png (renders at the initial and final poses), difference.png
(|final − target| in false colour) and convergence.png (cost and errors per iteration).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

from ..backends.invrender_backend import InvrenderBackend
from ..features import NAMES as FEATURE_NAMES
from ..imageio_utils import check_out_dir, read_image, save_figure, srgb_to_linear, write_json, write_png
from ..scene.camera import Camera
from ..scene.checks import check_render_memory, one_line, read_json
from ..scene.light import parse_light
from ..scene.material import Diffuse
from ..scene.mesh import Mesh, load_mesh
from ..scene.pose import Pose
from ..scene.scene import Object, Scene
from .pose import DESIGNS, JACOBIANS, PoseResult, estimate_pose, render_pose

BACKENDS = ("invrender", "mitsuba")


# ---- input files --------------------------------------------------------------------------------------------

_read_json = read_json  # the name cli.py imports
def parse_albedo(text: str) -> tuple[float, ...]:
    """"0.7" or "0.7,0.6,0.5" -> (0.7,) or (0.7, 0.6, 0.5), each in [0, 1]."""
    try:
        values = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        raise ValueError(f"albedo: expected a number or three comma-separated numbers, got {text!r}") from None
    if len(values) not in (1, 3) or not all(0 <= v <= 1 for v in values):
        raise ValueError(f"albedo: expected one or three reflectances in [0, 1], got {text!r}")
    return values


def load_mesh_and_camera(args: argparse.Namespace) -> tuple[Mesh, Camera]:
    """--mesh and --camera (a file of one camera); problems raise ValueError naming the option."""
    try:
        mesh = load_mesh(args.mesh)
    except ValueError as exc:
        raise ValueError(f"mesh: {exc}") from None
    camera = Camera.load(args.camera)
    if isinstance(camera, list):
        if len(camera) != 1:
            raise ValueError(f"camera: expected one camera, the file {args.camera!r} holds {len(camera)}")
        camera = camera[0]
    return mesh, camera


def load_inputs(args: argparse.Namespace) -> tuple[Mesh, torch.Tensor, Camera, Pose, list, tuple, Pose | None]:
    """Read and check the command's inputs; every problem raises ValueError naming the option."""
    mesh, camera = load_mesh_and_camera(args)
    try:
        image = read_image(args.image)
    except ValueError as exc:
        raise ValueError(f"image: {exc}") from None
    if tuple(image.shape[:2]) != (camera.height, camera.width):
        raise ValueError(f"image: {args.image!r} is {image.shape[1]}x{image.shape[0]} pixels but the camera is "
                         f"{camera.width}x{camera.height}")
    init = Pose.from_json(_read_json(args.init, "init"), "init")
    truth = Pose.from_json(_read_json(args.truth, "truth"), "truth") if args.truth else None
    lights = parse_light(_read_json(args.light, "light"), folder=Path(args.light).parent)
    return mesh, image, camera, init, lights, parse_albedo(args.albedo), truth


def make_backend(kind: str, scene: Scene, spp: int, seed: int = 0, ray: str | None = None, workers: int = 2):
    """The renderer of the object's poses: "invrender" (InvrenderBackend) or "mitsuba" (MitsubaPoseBackend);
    with `ray` (a cluster address, or "auto"), the same renderer on `workers` Ray workers (RayBackend)."""
    if ray is not None:
        from ..backends.ray_backend import RayBackend

        return RayBackend(functools.partial(make_backend, kind, scene, spp, seed), workers=workers, address=ray)
    if kind == "invrender":
        return InvrenderBackend(scene, 0, spp, seed)
    if kind == "mitsuba":
        from ..backends.mitsuba import MitsubaPoseBackend, MitsubaUnavailable

        try:
            return MitsubaPoseBackend(scene, "object_0", spp=spp, seed=seed)
        except MitsubaUnavailable as exc:
            raise ValueError(f"backend: {exc}") from None
    raise ValueError(f"backend: expected one of {BACKENDS}, got {kind!r}")


# ---- outputs ------------------------------------------------------------------------------------------------

def false_colour(diff: torch.Tensor, vmax: float | None = None) -> torch.Tensor:
    """|difference| [H, W, C] -> linear RGB [H, W, 3]: matplotlib's "inferno" colour map of the channel mean of
    |diff| over [0, vmax] (default: its maximum), converted to linear so that write_png stores the map's colours."""
    import matplotlib

    a = diff.abs().mean(-1).detach().cpu().numpy()
    vmax = float(a.max()) if vmax is None else vmax
    rgb = matplotlib.colormaps["inferno"](np.clip(a / max(vmax, 1e-12), 0, 1))[..., :3]
    return srgb_to_linear(torch.from_numpy(rgb.astype(np.float32)))


def plot_convergence(path: str | Path, history: list[dict], title: str = "") -> Path:
    """convergence.png: the cost per iteration (log scale) and, when the history has them, the rotation
    (deg) and translation errors against the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [h["iteration"] for h in history]
    has_err = bool(history) and "rot_deg" in history[0]
    fig, axes = plt.subplots(1, 3 if has_err else 1, figsize=(12 if has_err else 5, 3.6), squeeze=False)
    axes = axes[0]
    axes[0].semilogy(it, [max(h["cost"], 1e-30) for h in history], "o-")
    axes[0].set(xlabel="iteration", ylabel="cost ½Σ w r²", title="cost")
    if has_err:
        axes[1].semilogy(it, [max(h["rot_deg"], 1e-9) for h in history], "o-", color="C1")
        axes[1].set(xlabel="iteration", ylabel="degrees", title="rotation error")
        axes[2].semilogy(it, [max(h["trans_m"], 1e-12) for h in history], "o-", color="C2")
        axes[2].set(xlabel="iteration", ylabel="scene units (m)", title="translation error")
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(path, fig)


def write_report(out: str | Path, result: PoseResult, target: torch.Tensor, initial: torch.Tensor,
                 final: torch.Tensor, title: str = "", extra: dict | None = None) -> Path:
    """Write result.json, target.png, initial.png, final.png, difference.png and convergence.png into `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "result.json", {**result.to_json(), **(extra or {})})
    write_png(out / "target.png", target)
    write_png(out / "initial.png", initial)
    write_png(out / "final.png", final)
    write_png(out / "difference.png", false_colour(final - target, float(target.abs().max())))
    plot_convergence(out / "convergence.png", result.history, title)
    return out


# ---- the command ----------------------------------------------------------------------------------------------

def add_pose_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of `invrender pose`."""
    parser.add_argument("--mesh", required=True, help="the object's mesh (OBJ, PLY, STL, GLB/glTF)")
    parser.add_argument("--image", required=True, help="the observed image (8-bit sRGB PNG, or linear EXR/NPY)")
    parser.add_argument("--camera", required=True, help="camera JSON {fx, fy, cx, cy, width, height[, extrinsics]}")
    parser.add_argument("--init", required=True, help="initial pose JSON {R: 3x3, t: 3} (object-to-camera)")
    parser.add_argument("--light", required=True, help="light JSON (directional, point, environment, or a list)")
    parser.add_argument("--albedo", default="0.7", help="diffuse albedo: a number or r,g,b (default 0.7)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--features", default="intensity", choices=FEATURE_NAMES, help="feature extractor")
    parser.add_argument("--jacobian", default="lstsq", choices=JACOBIANS, help="Jacobian source")
    parser.add_argument("--backend", default="invrender", choices=BACKENDS, help="renderer")
    parser.add_argument("--method", default="lm", choices=("lm", "gauss_newton"))
    parser.add_argument("--max-iters", type=int, default=20, help="LM trial steps per pyramid level")
    parser.add_argument("--total-iters", type=int, default=None,
                        help="LM trial steps over all pyramid levels (default: no budget beyond --max-iters)")
    parser.add_argument("--design", default="symmetric", choices=DESIGNS,
                        help="perturbation design of the lstsq / learned Jacobians")
    parser.add_argument("--spp", type=int, default=16, help="samples per pixel of the renders")
    parser.add_argument("--seed", type=int, default=0, help="render seed (common random numbers)")
    parser.add_argument("--pyramid", default="0", help="feature pyramid levels, coarse first, e.g. 1,0")
    parser.add_argument("--robust", default=None, choices=("huber", "cauchy"), help="robust loss (default none)")
    parser.add_argument("--truth", default=None, help="true pose JSON, to record the errors per iteration")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--estimate-light", action="store_true",
                        help="solve for the sun direction and an exposure / albedo scale with the pose")
    add_ray_arguments(parser)
    parser.add_argument("--normalize", action="store_true",
                        help="standardise dense features (robust to an unknown albedo or exposure)")
    return parser


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    """--ray and --ray-workers (the optional Ray scale-out of the renders)."""
    parser.add_argument("--ray", default=None, metavar="auto|HOST:PORT",
                        help="render on a Ray cluster (pip install 'invrender[ray]'): 'auto' or its head's address")
    parser.add_argument("--ray-workers", type=int, default=2, help="Ray workers rendering the batches (default 2)")


def _pyramid(text: str) -> tuple[int, ...]:
    try:
        levels = tuple(int(v) for v in str(text).split(","))
    except ValueError:
        raise ValueError(f"pyramid: expected comma-separated levels like 1,0, got {text!r}") from None
    if any(lv < 0 for lv in levels):
        raise ValueError(f"pyramid: levels must be >= 0, got {text!r}")
    return levels


def run_pose(args: argparse.Namespace) -> int:
    """Run `invrender pose` with parsed `args`; returns 0 (whether or not the solver converged, see
    result.json). Bad inputs raise ValueError naming the option."""
    if not isinstance(args.spp, int) or args.spp < 1:
        raise ValueError(f"spp: expected a positive integer, got {args.spp!r}")
    if not isinstance(args.max_iters, int) or args.max_iters < 0:
        raise ValueError(f"max_iters: expected an integer >= 0, got {args.max_iters!r}")
    if args.total_iters is not None and args.total_iters < 0:
        raise ValueError(f"total_iters: expected an integer >= 0, got {args.total_iters!r}")
    if not isinstance(args.seed, int) or args.seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {args.seed!r}")
    pyramid = _pyramid(args.pyramid)
    mesh, image, camera, init, lights, albedo, truth = load_inputs(args)
    scene = Scene([Object(mesh, Diffuse(albedo), init)], lights, camera)
    check_render_memory(scene, args.spp)  # one view: a lower bound of what the solver's batches need
    backend = make_backend(args.backend, scene, args.spp, args.seed, getattr(args, "ray", None),
                           getattr(args, "ray_workers", 2))
    result = estimate_pose(backend, args.features, image, init, jacobian=args.jacobian, method=args.method,
                           max_iters=args.max_iters, total_iters=args.total_iters,
                           design=args.design, pyramid=pyramid,
                           robust=args.robust,
                           truth=truth, progress=not args.quiet, camera=camera, mesh=mesh,
                           feature_options={"normalize": True} if getattr(args, "normalize", False) else None,
                           estimate_light=getattr(args, "estimate_light", False))
    final = render_pose(backend, result.pose, result.light, result.exposure)
    write_report(args.out, result, image, render_pose(backend, init), final,
                 title=f"{Path(args.mesh).name}: {args.features} features, {args.jacobian} Jacobian")
    if not args.quiet:
        state = "converged" if result.converged else "not converged"
        print(f"{state} after {result.iterations} iterations, {result.renders} renders, {result.seconds:.1f} s "
              f"({result.message}); results in {args.out}")
    return 0


def command_main(prog: str, add_arguments, run, argv: list[str] | None, doc: str | None) -> int:
    """The entry point of one command run as a module: parse `argv` with `add_arguments`, check --out, call
    run(args); bad input is reported as one line "prog: error: ..." (exit code 2), warnings one line each."""
    parser = add_arguments(argparse.ArgumentParser(prog=prog, description=(doc or "").split("\n")[0]))
    args = parser.parse_args(argv)
    with warnings_on_one_line(prog):
        try:
            check_out_dir(args.out, "--out")
            return run(args)
        except ValueError as exc:
            print(f"{prog}: error: {one_line(exc, 2000)}", file=sys.stderr)
            return 2


def main(argv: list[str] | None = None) -> int:
    """`python -m invrender.tasks.pose_cli ...`: run_pose, with bad input reported as an error (exit code 2)."""
    return command_main("invrender pose", add_pose_arguments, run_pose, argv, __doc__)


@contextlib.contextmanager
def warnings_on_one_line(prog: str):
    """Within: each warning shown goes to stderr as one line "prog: warning: message" (not Python's two lines
    with the source file and the code that warned); the warning filters are left as they are."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {one_line(message, 2000)}", file=sys.stderr if file is None else file)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


if __name__ == "__main__":
    sys.exit(main())
