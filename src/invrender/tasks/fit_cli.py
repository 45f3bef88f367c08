"""`invrender fit`: material, texture and light estimation for a known object from one or more images.

    invrender fit --mesh M --images DIR --cameras cameras.json --light light.json --fit albedo_texture,sun
                  --out OUT [--pose pose.json] [--albedo A] [--iterations N] [--spp S] [--loss l2] [--ssim W]
                  [--smoothness W] [--texture-size T] [--environment-size HxW] [--lr F] [--checkpoint-every N]
                  [--solver adam|linear] [--resume] [--quiet]

reads DIR's images (PNG sRGB, or linear EXR / NPY) in name order, one per camera of cameras.json, and writes into
OUT: result.json ({"light": [...], "material": {...}, "history": [...], "iterations", "interrupted", "notes",
"seconds", "loss"}), albedo.png (a fitted texture, sRGB, in the mesh's uv layout), environment.npy and .png (a
fitted sky), final_<view>.png and compare.png (target over initial and final renders), loss.png (every term
per iteration), progress/<iteration>.png (view 0 at each checkpoint) and checkpoint.pt. Ctrl-C or SIGTERM
stops after saving the checkpoint and a partial result; `--resume` continues from it. `--solver linear` solves
for an albedo or an albedo texture alone by reweighted least squares (tasks/linear_fit.py): far closer to the
optimum than Adam at the same cost for textures; `--iterations` then counts its conjugate-gradient steps.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..imageio_utils import read_image, save_figure, write_json, write_npy, write_png
from ..render.render import render
from ..scene.camera import Camera
from ..scene.checks import check_render_memory, read_json
from ..scene.light import EnvironmentLight, light_to_json, parse_light
from ..scene.material import Diffuse, Microfacet
from ..scene.mesh import load_mesh
from ..scene.pose import Pose
from ..scene.scene import Object, Scene
from .checkpoints import output_folder, sigterm_as_interrupt
from .fit import PHOTOMETRIC, SOLVERS, UNKNOWNS, FitInterrupted, FitResult, FitSettings, fit
from .pose_cli import parse_albedo

IMAGE_TYPES = (".png", ".jpg", ".jpeg", ".exr", ".npy")
EXIT_INTERRUPTED = 130


def add_fit_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of `invrender fit`."""
    parser.add_argument("--mesh", required=True, help="the object's mesh (OBJ, PLY, STL, GLB/glTF)")
    parser.add_argument("--images", required=True, help="folder of the images, one per camera, in name order")
    parser.add_argument("--cameras", required=True, help="camera JSON: one camera or a list, one per image")
    parser.add_argument("--light", required=True, help="light JSON (directional, point, environment, or a list)")
    parser.add_argument("--fit", required=True, help=f"comma-separated unknowns from {', '.join(UNKNOWNS)}")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--pose", default=None, help="the object's pose JSON {R, t} (default: identity)")
    parser.add_argument("--albedo", default="0.5", help="the albedo when it is not fitted (a number or r,g,b)")
    parser.add_argument("--iterations", type=int, default=200, help="Adam (or --solver linear: CG) steps in all")
    parser.add_argument("--spp", type=int, default=8, help="samples per pixel of each iteration's render")
    parser.add_argument("--seed", type=int, default=0, help="iteration k renders with seed + k")
    parser.add_argument("--loss", default="l2", choices=sorted(PHOTOMETRIC), help="photometric term (linear)")
    parser.add_argument("--ssim", type=float, default=0.0, help="weight of 1 - SSIM (default 0)")
    parser.add_argument("--smoothness", type=float, default=0.0,
                        help="weight of the total variation of fitted textures and skies (default 0)")
    parser.add_argument("--texture-size", type=int, default=128, help="texels a side of a fitted albedo texture")
    parser.add_argument("--environment-size", default="16x32", help="rows x columns of a fitted sky (16x32)")
    parser.add_argument("--lr", type=float, default=1.0, help="a factor on every learning rate (default 1)")
    parser.add_argument("--checkpoint-every", type=int, default=25, help="iterations between checkpoints")
    parser.add_argument("--views", type=int, default=0, help="views rendered per iteration (default 0: all)")
    parser.add_argument("--control-variate", action="store_true",
                        help="recursive control variate: the previous values also rendered with each iteration's "
                             "seed (two renders an iteration, a less noisy gradient late in the run)")
    parser.add_argument("--solver", default="adam", choices=SOLVERS,
                        help="adam (any unknowns) or linear (an albedo or albedo texture alone: least squares)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"environment-size: expected rows x columns like 16x32, got {text!r}") from None
    return h, w


def list_images(folder: str | Path) -> list[Path]:
    """The images of `folder` (PNG, JPEG, EXR, NPY) in name order; ValueError(images: ...) when there are none."""
    p = Path(folder)
    if not p.is_dir():
        raise ValueError(f"images: {str(p)!r} is not a folder of images")
    files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_TYPES and f.is_file())
    if not files:
        raise ValueError(f"images: no image ({', '.join(IMAGE_TYPES)}) in {str(p)!r}")
    return files


def read_views(folder: str | Path, cameras: list[Camera]) -> torch.Tensor:
    """The images of `folder` in name order, one per camera, as linear radiance [B, H, W, 3]; a count or a size
    that does not match the cameras raises ValueError naming --images."""
    files = list_images(folder)
    if len(files) != len(cameras):
        raise ValueError(f"images: {len(files)} images in {str(folder)!r} but {len(cameras)} cameras; give one "
                         "image per camera (images are taken in name order)")
    return torch.stack([read_view(f, cam) for f, cam in zip(files, cameras)])


def read_view(path: Path, camera: Camera) -> torch.Tensor:
    """One image [H, W, 3] (linear radiance) of --images, checked against its camera's size."""
    try:
        img = read_image(path)
    except ValueError as exc:
        raise ValueError(f"images: {exc}") from None
    if tuple(img.shape[:2]) != (camera.height, camera.width):
        raise ValueError(f"images: {path.name} is {img.shape[1]}x{img.shape[0]} pixels but its camera is "
                         f"{camera.width}x{camera.height}")
    return img


def read_cameras(path: str | Path) -> list[Camera]:
    cameras = Camera.load(path)
    return cameras if isinstance(cameras, list) else [cameras]


def load_fit_inputs(args: argparse.Namespace) -> tuple[Scene, torch.Tensor, list[str], FitSettings]:
    """The scene (object at --pose with --albedo, the lights, the cameras), the target images [B, H, W, 3] or
    [H, W, 3], the unknowns and the settings; every problem raises ValueError naming the option."""
    unknowns = [u.strip() for u in str(args.fit).split(",") if u.strip()]
    bad = [u for u in unknowns if u not in UNKNOWNS]
    if not unknowns or bad:
        raise ValueError(f"fit: expected comma-separated unknowns from {', '.join(UNKNOWNS)}, got {args.fit!r}")
    settings = FitSettings(args.iterations, args.spp, args.seed, args.loss, args.ssim, args.smoothness,
                           args.texture_size, _size(args.environment_size), args.lr, args.checkpoint_every,
                           args.views, args.control_variate, args.solver)
    settings.check()
    try:
        mesh = load_mesh(args.mesh)
    except ValueError as exc:
        raise ValueError(f"mesh: {exc}") from None
    cameras = read_cameras(args.cameras)
    targets = read_views(args.images, cameras)
    pose = Pose.from_json(read_json(args.pose, "pose"), "pose") if args.pose else Pose()
    lights = parse_light(read_json(args.light, "light"), folder=Path(args.light).parent)
    obj = Object(mesh, Diffuse(parse_albedo(args.albedo)), pose)
    scene = Scene([obj], lights, cameras if len(cameras) > 1 else cameras[0])
    return scene, targets if len(cameras) > 1 else targets[0], unknowns, settings


def _views(img: torch.Tensor) -> torch.Tensor:
    return img if img.dim() == 4 else img[None]


def material_json(scene: Scene, texture_file: str | None) -> dict:
    """The fitted material of object 0 as JSON: its type and values (a texture by the file it was saved to)."""
    mat = scene.objects[0].material

    def value(t: torch.Tensor):
        if t.dim() == 3:
            return texture_file
        v = t.detach().double().reshape(-1).tolist()
        return v[0] if len(v) == 1 else v

    if isinstance(mat, Microfacet):
        return {"type": "microfacet", "base_color": value(mat.base_color), "roughness": value(mat.roughness),
                "metallic": value(mat.metallic), "specular": value(mat.specular)}
    return {"type": "diffuse", "albedo": value(mat.albedo)}


def plot_losses(path: Path, history: list[dict], title: str = "invrender fit") -> Path:
    """loss.png: every term of the objective (and the total) per iteration, log scale; the Chamfer distance of
    the records that have one on a second axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    it = [h["iteration"] for h in history]
    ax.semilogy(it, [max(h["total"], 1e-30) for h in history], label="total", lw=2)
    for name in (history[0]["terms"] if history else {}):
        ax.semilogy(it, [max(h["terms"][name], 1e-30) for h in history], label=name, lw=1)
    ax.set(xlabel="iteration", ylabel="loss", title=title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower left")
    marked = [h for h in history if "chamfer" in h]
    if marked:  # a reconstruction with a reference: its Chamfer distance on a second axis
        ax2 = ax.twinx()
        ax2.semilogy([h["iteration"] for h in marked], [h["chamfer"] for h in marked], "o-", color="C3",
                     label="Chamfer distance")
        ax2.set_ylabel("Chamfer distance (scene units)")
        ax2.legend(loc="upper right")
    fig.tight_layout()
    return save_figure(path, fig)


def write_outputs(out: Path, result: FitResult, targets: torch.Tensor, initial: torch.Tensor, spp: int,
                  unknowns: list[str]) -> None:
    """result.json and the images and plots of the module docstring."""
    scene = result.scene
    texture = "albedo.png" if "albedo_texture" in unknowns else None
    if texture:
        mat = scene.objects[0].material
        write_png(out / texture, mat.base_color if isinstance(mat, Microfacet) else mat.albedo)
    env = next((lt for lt in scene.lights if isinstance(lt, EnvironmentLight) and lt.radiance.dim() == 3), None)
    if env is not None and "environment" in unknowns:
        write_npy(out / "environment.npy", env.radiance)
        write_png(out / "environment.png", env.radiance / env.radiance.max().clamp_min(1e-12))
    with torch.no_grad():
        final = _views(render(scene, spp=spp, seed=0))
    target_views, initial = _views(targets), _views(initial)
    for v in range(final.shape[0]):
        write_png(out / f"final_{v:03d}.png", final[v])
    shown = slice(0, min(4, final.shape[0]))  # target / initial / final, up to four views side by side
    rows = [torch.cat(list(x[shown]), dim=1) for x in (target_views, initial, final)]
    write_png(out / "compare.png", torch.cat(rows, dim=0))
    if result.history:
        plot_losses(out / "loss.png", result.history)
    lights = [light_to_json(lt, "environment.npy" if lt is env else None) for lt in scene.lights]
    history = result.history
    write_json(out / "result.json", {
        "light": lights, "material": material_json(scene, texture), "history": history,
        "iterations": result.iterations, "interrupted": result.interrupted, "unknowns": unknowns,
        "notes": result.notes, "seconds": result.seconds,
        "loss": {"initial": history[0]["total"] if history else None,
                 "final": history[-1]["total"] if history else None}})


def run_fit(args: argparse.Namespace) -> int:
    """Run `invrender fit` with parsed `args`: 0 when done, EXIT_INTERRUPTED after Ctrl-C or SIGTERM (the
    checkpoint and a partial result saved). Bad inputs raise ValueError naming the option."""
    out = output_folder(args.out, args.resume, "fit")
    scene, targets, unknowns, settings = load_fit_inputs(args)
    check_render_memory(scene, settings.spp)
    renders: list[torch.Tensor] = []  # view 0..B-1 at the start of this run, then at each checkpoint

    def progress_image(k: int, sc: Scene) -> None:
        with torch.no_grad():
            img = _views(render(sc, spp=settings.spp, seed=0))
        renders[:] = renders[:1] + [img]
        write_png(out / "progress" / f"{k:05d}.png", torch.cat([_views(targets)[0], img[0]], dim=1))

    interrupted = False
    with sigterm_as_interrupt():
        try:
            result = fit(scene, targets, unknowns, settings, out=out, resume=args.resume, progress=not args.quiet,
                         on_checkpoint=progress_image)
        except FitInterrupted as stop:
            result, interrupted = stop.result, True
    write_outputs(out, result, targets, renders[0], settings.spp, unknowns)
    if not args.quiet:
        loss = f"loss {result.history[-1]['total']:.4g}" if result.history else "no iteration"
        state = "interrupted (resume with --resume)" if interrupted else "done"
        print(f"{state} after {result.iterations} iterations, {loss}, {result.seconds:.1f} s; results in {out}")
        for note in result.notes:
            print(f"note: {note}")
    return EXIT_INTERRUPTED if interrupted else 0
