"""The `invrender` command: demo, render, gradcheck, pose, track, fit, reconstruct, inspect; each writes into --out."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from . import __version__
from .diagnostics.gradcheck import gradcheck
from .diagnostics.inspect import add_inspect_arguments, run_inspect
from .imageio_utils import check_out_dir, write_exr, write_json, write_npy, write_png
from .models.scenes import satellite_on_backdrop, sphere_on_backdrop
from .render.render import AOVS, INTEGRATORS, render
from .scene.camera import Camera
from .scene.checks import check_render_memory, one_line
from .scene.light import parse_light
from .scene.material import Diffuse
from .scene.mesh import load_mesh
from .scene.pose import Pose
from .scene.scene import Object, Scene
from .scenefiles import load_scene
from .tasks.demo import add_demo_arguments, run_demo
from .tasks.fit_cli import add_fit_arguments, run_fit
from .tasks.pose_cli import _read_json, add_pose_arguments, parse_albedo, run_pose, warnings_on_one_line
from .tasks.reconstruct_cli import add_reconstruct_arguments, run_reconstruct
from .tasks.track_cli import add_track_arguments, run_track

BUILTIN = {"sphere": sphere_on_backdrop, "satellite": satellite_on_backdrop}


def _scene_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", default="satellite", help=f"a built-in scene {sorted(BUILTIN)} (default satellite), "
                   "used unless --mesh is given")
    p.add_argument("--size", type=int, default=128, help="image size of a built-in scene (pixels)")
    p.add_argument("--mesh", help="mesh file (OBJ, PLY, STL, GLB/glTF) instead of a built-in scene")
    p.add_argument("--camera", help="camera JSON (with --mesh)")
    p.add_argument("--light", help="light JSON (with --mesh)")
    p.add_argument("--pose", help="object pose JSON {R, t} (with --mesh; default identity)")
    p.add_argument("--albedo", default="0.7", help="diffuse albedo, a number or r,g,b (with --mesh)")
    p.add_argument("--spp", type=int, default=None, help="samples per pixel (default 16, or the scene file's)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0, or the scene file's)")
    p.add_argument("--out", required=True, help="output folder")


def _scene_file_arguments(p: argparse.ArgumentParser) -> None:
    """A scene file (positional) with its integrator options, and the built-in / --mesh scene options."""
    p.add_argument("scene_file", nargs="?", help="a scene file: invrender TOML / JSON, or Mitsuba 3 XML")
    _scene_arguments(p)
    p.add_argument("--integrator", choices=INTEGRATORS, default=None, help="default: direct, or the scene file's")
    p.add_argument("--max-depth", dest="max_depth", type=int, default=None, help="path length (segments), path")
    p.add_argument("--rr-depth", dest="rr_depth", type=int, default=None, help="Russian roulette from here, path")
    p.add_argument("--param", action="append", help="NAME=VALUE for a Mitsuba XML file's $NAME (repeatable)")
    p.add_argument("--allow-outside", action="store_true", help="let the scene file name files outside its folder")


def scene_from_args(args: argparse.Namespace) -> Scene:
    """A scene file (`render SCENE`), a built-in scene, or the one the --mesh/--camera/--light/--pose/--albedo
    files describe; bad input raises ValueError naming the option. Sets args.spp and args.seed where not given
    (the scene file's, else 16 and 0)."""
    settings = {"spp": 16, "seed": 0}
    scene = _scene_file(args) if getattr(args, "scene_file", None) else None
    if scene is not None:
        settings.update(scene.render_settings)
    args.spp = settings["spp"] if args.spp is None else args.spp
    args.seed = settings["seed"] if args.seed is None else args.seed
    if args.spp < 1:
        raise ValueError(f"spp: expected a positive integer, got {args.spp}")
    if args.seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {args.seed}")
    if scene is not None:
        return scene
    if args.mesh is None:
        if args.scene not in BUILTIN:
            raise ValueError(f"scene: expected one of {sorted(BUILTIN)}, got {args.scene!r}")
        if args.size < 1:
            raise ValueError(f"size: expected a positive number of pixels, got {args.size}")
        return BUILTIN[args.scene](args.size, args.size)
    if args.camera is None or args.light is None:
        raise ValueError("camera, light: --mesh needs --camera and --light JSON files")
    albedo = parse_albedo(args.albedo)
    camera = Camera.load(args.camera)
    lights = parse_light(_read_json(args.light, "light"), folder=Path(args.light).parent)
    pose = Pose.from_json(_read_json(args.pose, "pose")) if args.pose else Pose()
    try:
        mesh = load_mesh(args.mesh)
    except ValueError as exc:
        raise ValueError(f"mesh: {exc}") from None
    return Scene([Object(mesh, Diffuse(albedo), pose)], lights, camera)


def _scene_file(args: argparse.Namespace) -> Scene:
    """The scene file of `render SCENE` (invrender TOML / JSON, or Mitsuba XML), with $name values from --param."""
    params = {}
    for item in args.param or ():
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"param: expected NAME=VALUE, got {item!r}")
        params[name] = value
    return load_scene(args.scene_file, allow_outside=args.allow_outside, **params)


def _integrator_settings(args: argparse.Namespace, scene: Scene) -> dict:
    """integrator, max_depth, rr_depth: the options' where given, else the scene file's, else the defaults."""
    out = {"integrator": "direct", "max_depth": 6, "rr_depth": 5}
    out.update({k: v for k, v in getattr(scene, "render_settings", {}).items() if k in out})
    for key in out:
        if getattr(args, key, None) is not None:
            out[key] = getattr(args, key)
    return out


def cmd_render(args: argparse.Namespace) -> int:
    scene = scene_from_args(args)
    aovs = tuple(a for a in str(args.aovs).split(",") if a)
    check_render_memory(scene, args.spp, aovs or ("mask",))
    settings = _integrator_settings(args, scene)
    cam = scene.cameras[0]
    chunk = min(1 << 20, max(1 << 16, scene.batch_size * cam.width * cam.height * args.spp // 20))
    t0 = time.perf_counter()
    out = render(scene, spp=args.spp, seed=args.seed, aovs=aovs or ("mask",), progress=True, chunk_size=chunk,
                 **settings)
    seconds = time.perf_counter() - t0
    folder = Path(args.out)
    img = out["image"]
    if img.dim() == 3:
        img = img[None]
    for b in range(img.shape[0]):
        suffix = "" if img.shape[0] == 1 else f"_{b}"
        write_png(folder / f"image{suffix}.png", img[b])
        write_npy(folder / f"image{suffix}.npy", img[b])
        write_exr(folder / f"image{suffix}.exr", img[b])
        for k in aovs:
            a = out[k] if out[k].dim() == 4 else out[k][None]
            a = a[b].to(torch.float32)
            if k == "normal":
                a = a * 0.5 + 0.5
            elif k in ("depth", "triangle_id"):
                a = a / a.max().clamp_min(1e-12)
            write_png(folder / f"{k}{suffix}.png", a.clamp(0, 1).expand(*a.shape[:2], 3))
    write_json(folder / "render.json", {"seconds": seconds, "spp": args.spp, "seed": args.seed, **settings,
                                        "shape": list(out["image"].shape), "aovs": list(aovs)})
    print(f"rendered {list(out['image'].shape)} in {seconds:.3f} s -> {folder}")
    return 0


def cmd_gradcheck(args: argparse.Namespace) -> int:
    scene = scene_from_args(args)
    check_render_memory(scene, args.spp, grad=True)
    settings = _integrator_settings(args, scene)
    direct = settings["integrator"] == "direct"  # the derivative images are drawn in forward mode: direct only
    result = gradcheck(scene, args.parameter, spp=args.spp, seeds=args.seeds, step=args.step,
                       out=args.out if direct else None, **settings)
    if not direct:
        write_json(Path(args.out) / "gradcheck.json", result.to_json())
    print(result)
    print(f"report: {args.out}/gradcheck.json" + (f", {args.out}/gradcheck.png" if direct else ""))
    return 0 if result.passed else 1


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job: render the built-in satellite scene, check its gradients, then run the pose demo."""
    out = Path(args.out)
    scene = satellite_on_backdrop(64, 64)
    print("1/3 render: procedural satellite before a backdrop (64x64, 32 spp)")
    t0 = time.perf_counter()
    rendered = render(scene, spp=32, seed=0, aovs=("mask", "depth"))
    write_png(out / "render" / "image.png", rendered["image"])
    write_json(out / "render" / "render.json", {"seconds": time.perf_counter() - t0, "spp": 32})
    print("2/3 gradcheck: d(image)/d(translation), silhouettes + creases + shadow edges vs finite differences")
    result = gradcheck(scene, "objects.0.pose.translation", spp=16, seeds=4, step=0.05, out=out / "gradcheck")
    print(result)
    print("3/3 pose estimation with each Jacobian source")
    args.out = str(out / "pose")
    code = run_demo(args)
    print(f"demo report: {out}/render, {out}/gradcheck (gradcheck.json, gradcheck.png), {out}/pose")
    return code if result.passed else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="invrender", description=__doc__)
    parser.add_argument("--version", action="version", version=f"invrender {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="the main job on built-in procedural scenes (what `make demo` runs)")
    add_demo_arguments(p)
    p.set_defaults(func=cmd_demo)
    p = sub.add_parser("render", help="render a scene file or a built-in scene to EXR/NPY (linear) and PNG (sRGB)")
    _scene_file_arguments(p)
    p.add_argument("--aovs", default="", help=f"comma-separated AOVs from {AOVS}")
    p.set_defaults(func=cmd_render)
    p = sub.add_parser("gradcheck", help="autodiff vs finite differences for one scene parameter")
    _scene_file_arguments(p)
    p.add_argument("--parameter", default="objects.0.pose.translation", help="a name of Scene.parameters()")
    p.add_argument("--seeds", type=int, default=4, help="independent seeds for the standard errors")
    p.add_argument("--step", type=float, default=None, help="finite-difference step (parameter units)")
    p.set_defaults(func=cmd_gradcheck)
    p = sub.add_parser("pose", help="estimate an object's pose from one image (Gauss-Newton / LM)")
    add_pose_arguments(p)
    p.set_defaults(func=run_pose)
    p = sub.add_parser("track", help="the pose in every image of a sequence, each frame from the last ones' motion")
    add_track_arguments(p)
    p.set_defaults(func=run_track)
    p = sub.add_parser("fit", help="fit materials, textures and lights of a known object to images (Adam)")
    add_fit_arguments(p)
    p.set_defaults(func=run_fit)
    p = sub.add_parser("reconstruct", help="an object's surface and albedo from images by known cameras (Large Steps)")
    add_reconstruct_arguments(p)
    p.set_defaults(func=run_reconstruct)
    p = sub.add_parser("inspect", help="what a mesh holds (parts, open / closed, duplicate and coplanar faces, "
                       "self-intersections), what cleaning changes, and the edges that carry boundary terms")
    add_inspect_arguments(p)
    p.set_defaults(func=run_inspect)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with warnings_on_one_line(f"invrender {args.command}"):
        try:
            if getattr(args, "out", None) is not None:  # refuse an unwritable or full output folder before the work
                check_out_dir(args.out, "--out")
            return int(args.func(args))
        except ValueError as exc:  # bad input: one clear line, no traceback
            print(f"invrender {args.command}: error: {one_line(exc, 2000)}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    raise SystemExit(main())
