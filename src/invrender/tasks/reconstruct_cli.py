"""`invrender reconstruct`: an object's surface and albedo from images taken by known cameras under known lights.

    invrender reconstruct --images DIR --cameras cameras.json --light light.json --out OUT [--init sphere|MESH]
                          [--reference MESH] [--iterations N] [--stages S] [--views N] [--spp S] [--albedo A]
                          [--loss l1] [--smoothness W] [--lr F] [--checkpoint-every N] [--resume] [--quiet]

reads DIR's images (PNG sRGB, or linear EXR / NPY) in name order, one per camera, and writes into OUT: mesh.ply
(the surface, world frame), result.json ({"albedo", "vertices", "faces", "history": [...], "iterations",
"interrupted", "chamfer" (with --reference), "notes", "seconds", "loss"}), compare.png (targets over final
renders), loss.png (every term per iteration, and the Chamfer distance), progress/<iteration>.png (view 0 at
each checkpoint: target | render) and checkpoint.pt. Ctrl-C or SIGTERM stops after saving the checkpoint and a
partial result; `--resume` continues from it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ..diagnostics.chamfer import chamfer_distance
from ..imageio_utils import write_json, write_ply, write_png
from ..render.render import render
from ..scene.checks import read_json
from ..scene.light import parse_light
from ..scene.material import Diffuse
from ..scene.mesh import load_mesh
from ..scene.scene import Object, Scene
from .checkpoints import output_folder, sigterm_as_interrupt
from .fit_cli import EXIT_INTERRUPTED, plot_losses, read_cameras, read_views
from .pose_cli import parse_albedo
from .reconstruct import (
    PHOTOMETRIC,
    REMESH,
    ReconstructInterrupted,
    ReconstructResult,
    ReconstructSettings,
    reconstruct,
)

PROGRESS_SPP = 8


def add_reconstruct_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of `invrender reconstruct`."""
    d = ReconstructSettings()
    parser.add_argument("--images", required=True, help="folder of the images, one per camera, in name order")
    parser.add_argument("--cameras", required=True, help="camera JSON: a list of cameras, one per image")
    parser.add_argument("--light", required=True, help="light JSON (directional, point, environment, or a list)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--init", default="sphere", help="'sphere' (sized from the cameras) or a starting mesh")
    parser.add_argument("--reference", default=None, help="the true mesh (world frame), for the Chamfer distance")
    parser.add_argument("--albedo", default=None, help="the albedo if known (a number or r,g,b; default: fitted)")
    parser.add_argument("--iterations", type=int, default=d.iterations, help="Adam steps over all stages")
    parser.add_argument("--stages", type=int, default=d.stages, help="coarse-to-fine stages")
    parser.add_argument("--subdivisions", type=int, default=d.subdivisions, help="the sphere's icosphere level")
    parser.add_argument("--views", type=int, default=d.views, help="views rendered per iteration (0: all)")
    parser.add_argument("--spp", type=int, default=d.spp, help="samples per pixel of each iteration's renders")
    parser.add_argument("--seed", type=int, default=d.seed, help="iteration k draws its views and samples from "
                        "seed + k")
    parser.add_argument("--loss", default=d.loss, choices=sorted(PHOTOMETRIC), help="photometric term (linear)")
    parser.add_argument("--smoothness", type=float, default=d.smoothness, help="weight of the Laplacian term")
    parser.add_argument("--lam", type=float, default=d.lam, help="the Large Steps smoothing weight lambda")
    parser.add_argument("--lr", type=float, default=d.lr, help="Adam's step, a fraction of the start's radius")
    parser.add_argument("--path-iterations", type=int, default=d.path_iterations, help="the last iterations, "
                        "rendered by the path tracer (interreflections) instead of the direct integrator")
    parser.add_argument("--path-depth", type=int, default=d.path_depth, help="the path tracer's max_depth there")
    parser.add_argument("--remesh", default=d.remesh, choices=REMESH, help="between stages: split every edge, or "
                        "remesh isotropically (edges near half the mean edge)")
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="iterations between "
                        "checkpoints")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def _mesh_arrays(path: str, name: str) -> tuple[torch.Tensor, torch.Tensor]:
    try:
        mesh = load_mesh(path)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    return mesh.vertices.detach().float(), mesh.faces.long()


def _render(result: ReconstructResult, lights: list, cameras: list) -> torch.Tensor:
    scene = Scene([Object(result.mesh, Diffuse(result.albedo))], list(lights), cameras, check=False)
    with torch.no_grad():
        return render(scene, spp=PROGRESS_SPP, seed=0, clean=False)


def run_reconstruct(args: argparse.Namespace) -> int:
    """Run `invrender reconstruct` with parsed `args`: 0 when done, EXIT_INTERRUPTED after Ctrl-C or SIGTERM (the
    checkpoint and a partial result saved). Bad inputs raise ValueError naming the option."""
    out = output_folder(args.out, args.resume, "reconstruct")
    settings = ReconstructSettings(args.iterations, args.stages, args.subdivisions, args.views, args.spp, args.seed,
                                   args.loss, args.smoothness, args.lam, args.lr,
                                   checkpoint_every=args.checkpoint_every, path_iterations=args.path_iterations,
                                   path_depth=args.path_depth, remesh=args.remesh)
    settings.check()
    cameras = read_cameras(args.cameras)
    targets = read_views(args.images, cameras)
    lights = parse_light(read_json(args.light, "light"), folder=Path(args.light).parent)
    init = None if args.init == "sphere" else _mesh_arrays(args.init, "init")
    reference = _mesh_arrays(args.reference, "reference") if args.reference else None
    albedo = torch.tensor(parse_albedo(args.albedo)).expand(3) if args.albedo is not None else None

    def progress_image(k: int, r: ReconstructResult) -> None:
        img = _render(r, lights, cameras[:1])[0]
        write_png(out / "progress" / f"{k:05d}.png", torch.cat([targets[0], img], dim=1))

    interrupted = False
    with sigterm_as_interrupt():
        try:
            result = reconstruct(cameras, targets, lights, settings, init=init, albedo=albedo, reference=reference,
                                 out=out, resume=args.resume, progress=not args.quiet, on_checkpoint=progress_image)
        except ReconstructInterrupted as stop:
            result, interrupted = stop.result, True
    write_ply(out / "mesh.ply", result.vertices, result.faces)
    shown = cameras[:4]
    final = _render(result, lights, shown)
    write_png(out / "compare.png", torch.cat([torch.cat(list(targets[:len(shown)]), 1), torch.cat(list(final), 1)]))
    if result.history:
        plot_losses(out / "loss.png", result.history, "invrender reconstruct")
    history = result.history
    summary = {"albedo": result.albedo.tolist(), "vertices": int(result.vertices.shape[0]),
               "faces": int(result.faces.shape[0]), "history": history, "iterations": result.iterations,
               "interrupted": interrupted, "notes": result.notes, "seconds": result.seconds,
               "loss": {"initial": history[0]["total"] if history else None,
                        "final": history[-1]["total"] if history else None}}
    if reference is not None:
        lo, hi = reference[0].min(0).values, reference[0].max(0).values
        c = chamfer_distance(result.vertices, result.faces, *reference)
        summary["chamfer"] = {**c, "bbox_diagonal": float((hi - lo).norm()),
                              "relative": c["chamfer"] / float((hi - lo).norm())}
    write_json(out / "result.json", summary)
    if not args.quiet:
        loss = f"loss {history[-1]['total']:.4g}" if history else "no iteration"
        state = "interrupted (resume with --resume)" if interrupted else "done"
        extra = (f", Chamfer distance {summary['chamfer']['chamfer']:.4g} "
                 f"({100 * summary['chamfer']['relative']:.2f} % of the reference's diagonal)") if reference else ""
        print(f"{state} after {result.iterations} iterations, {loss}{extra}, {result.seconds:.1f} s; results in {out}")
        for note in result.notes:
            print(f"note: {note}")
    return EXIT_INTERRUPTED if interrupted else 0
