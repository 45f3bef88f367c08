"""Inverse rendering on Spot: reconstruction from 16 views, its albedo texture, a sun direction, and an ablation.

The target images are rendered by Mitsuba 3 (`direct` integrator, --ref-spp samples per pixel) at --size px from 16
cameras on a Fibonacci sphere around Spot (`../shared/data/objects/spot.obj`, smooth vertex normals), lit by a sun
and a faint constant sky. Then, with invrender:

  reconstruct  the surface and constant albedo from the default sphere (ir.tasks.reconstruct), timed; the Chamfer
               distance (mean of both directions, 1M points a side) to Spot as a fraction of Spot's bounding-box
               diagonal;
  texture      Spot's albedo texture (its own spot_texture.png, downsampled to --texture-size) with the geometry
               known (ir.tasks.fit, unknown albedo_texture), by the linear solver (reweighted least squares,
               --texture-rounds rounds of conjugate gradients at --texture-spp) and, for contrast, by Adam
               (--texture-iterations steps, 4 views and 4 spp each): PSNR of the fitted texels against the truth
               over the visible texels (those covering at least half a pixel of the views: d(sum of the images
               under a unit sky) / d(texel) >= 0.5), on the linear reflectance;
  sun          the sun's direction and irradiance with geometry and albedo known, from a start 20 degrees off;
  ablation     the reconstruction again with one change each: no boundary terms, the other remeshing between
               stages (--remesh), one stage (no coarse to fine), a Laplacian term, L2 instead of L1, at
               --ablation-iterations each (Chamfer distances over 200k points a side).

    .venv/bin/python benchmarks/bench_inverse.py [--size 256] [--iterations 600] [--ablation-iterations 300]
        [--only reconstruct,texture,sun,ablation] [--out benchmarks/results]

Each light is rendered by Mitsuba on its own and the images summed (render_mitsuba per_light): with the sun and
the sky in one render Mitsuba's one-emitter-per-sample choice leaves about 9 % noise in sunlit pixels at 128 spp.

A run of some tasks (--only) keeps the other tasks' results of the earlier run in the files, each row dated; each
task's result is written as soon as it is done.
Writes bench_inverse.json and .md (and the reconstruction's mesh.ply, loss plot and comparison images) to --out.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

import invrender as ir
from bench_gradients_cad import git_state, machine
from invrender.diagnostics.chamfer import chamfer_distance
from invrender.imageio_utils import atomic_write, read_image, write_json, write_ply, write_png
from invrender.scene.checks import read_json
from invrender.scene.pose import so3_exp
from invrender.tasks.fit import FitSettings, fit
from invrender.tasks.fit_cli import plot_losses
from invrender.tasks.linear_fit import ROUND_STEPS
from invrender.tasks.reconstruct import REMESH, ReconstructSettings, reconstruct

ROOT = Path(__file__).resolve().parent
DATA = ROOT.parent.parent / "shared" / "data" / "objects"
SUN = (-0.3, -0.75, -0.55)
IRRADIANCE = 3.0
SKY = 0.1
ALBEDO = 0.6
DISTANCE = 4.0
FOV_DEG = 40.0
TASKS = ("reconstruct", "texture", "sun", "ablation")
ABLATION_POINTS = 200_000  # points a side of the ablation's Chamfer distances (a failed variant's take minutes at 1M)


def fibonacci_cameras(n: int, size: int, target: torch.Tensor) -> list[ir.Camera]:
    """n cameras at DISTANCE from `target`, on a Fibonacci spiral of directions, looking at it."""
    golden = math.pi * (3 - math.sqrt(5))
    cams = []
    for i in range(n):
        y = 1 - 2 * (i + 0.5) / n
        r = math.sqrt(1 - y * y)
        d = np.array((r * math.cos(golden * i), y, r * math.sin(golden * i)))
        up = (0, 1, 0) if abs(d[1]) < 0.95 else (1, 0, 0)
        eye = tuple(target.numpy() + DISTANCE * d)
        cams.append(ir.Camera.look_at(eye=eye, target=tuple(target.tolist()), up=up, fov_y_deg=FOV_DEG, width=size,
                                      height=size))
    return cams


def lights(sun=SUN, irradiance=IRRADIANCE) -> list:
    return [ir.DirectionalLight(sun, irradiance), ir.EnvironmentLight(SKY)]


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    return math.degrees(math.acos(float(torch.dot(a / a.norm(), b / b.norm()).clamp(-1, 1))))


def mitsuba_views(mesh: ir.Mesh, material, cams: list, spp: int) -> torch.Tensor:
    from invrender.backends.mitsuba import render_mitsuba

    scene = ir.Scene([ir.Object(mesh, material)], lights(), cams)
    return render_mitsuba(scene, spp=spp, seed=7, per_light=True)


def run_reconstruction(cams, targets, V, F, settings: ReconstructSettings, boundary: bool = True,
                       out: Path | None = None, points: int = 1_000_000) -> dict:
    import invrender.tasks.reconstruct as rec

    original = rec.render
    if not boundary:  # the same run with the visibility terms switched off
        rec.render = lambda *a, **k: original(*a, **{**k, "boundary": False})
    try:
        clock = time.perf_counter()
        res = reconstruct(cams, targets, lights(), settings, reference=(V, F), progress=sys.stderr.isatty())
        seconds = time.perf_counter() - clock
    finally:
        rec.render = original
    diag = float((V.max(0).values - V.min(0).values).norm())
    c = chamfer_distance(res.vertices, res.faces, V, F, points)
    row = {"seconds": seconds, "iterations": res.iterations, "faces": int(res.faces.shape[0]),
           "chamfer": c["chamfer"], "relative": c["chamfer"] / diag, "albedo": res.albedo.tolist(),
           "final_loss": res.history[-1]["total"]}
    if out is not None:
        write_ply(out / "spot_reconstruction.ply", res.vertices, res.faces)
        plot_losses(out / "bench_inverse_loss.png", res.history, "Spot reconstruction")
        with torch.no_grad():
            scene = ir.Scene([ir.Object(res.mesh, ir.Diffuse(res.albedo))], lights(), cams[:4], check=False)
            final = ir.render(scene, spp=16, seed=0, clean=False)
        write_png(out / "bench_inverse_compare.png", torch.cat([torch.cat(list(targets[:4]), 1),
                                                               torch.cat(list(final), 1)]))
        row["chamfer_history"] = [(h["iteration"], h["chamfer"]) for h in res.history if "chamfer" in h]
    return row


def visible_texels(mesh: ir.Mesh, cams: list, size: int) -> torch.Tensor:
    """bool [size, size]: texels covering at least half a pixel of the views (module docstring)."""
    tex = torch.ones(size, size, 3, requires_grad=True)
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(tex))], [ir.EnvironmentLight(1.0)], cams, check=False)
    ir.render(scene, spp=4, seed=0).sum().backward()
    return tex.grad.sum(-1) / 3 >= 0.5


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    mse = float(((a - b) ** 2)[mask].mean())
    return 10 * math.log10(1.0 / max(mse, 1e-20))


def run_texture(mesh: ir.Mesh, cams: list, texture: torch.Tensor, args, out: Path) -> dict:
    T = args.texture_size
    truth = torch.nn.functional.interpolate(texture.permute(2, 0, 1)[None], size=(T, T), mode="area")[0]
    truth = truth.permute(1, 2, 0).contiguous()
    targets = mitsuba_views(mesh, ir.Diffuse(truth), cams, args.ref_spp)
    mask = visible_texels(mesh, cams, T)
    rows, fitted = {}, {}
    solvers = {"linear": FitSettings(iterations=args.texture_rounds * ROUND_STEPS, spp=args.texture_spp,
                                     texture_size=T, smoothness=args.texture_smoothness, solver="linear"),
               "adam": FitSettings(iterations=args.texture_iterations, spp=4, views=4, texture_size=T)}
    for name, settings in solvers.items():
        scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.5))], lights(), cams, check=False)
        clock = time.perf_counter()
        res = fit(scene, targets, ["albedo_texture"], settings, progress=sys.stderr.isatty())
        fitted[name] = scene.objects[0].material.albedo.detach()
        rows[name] = {"seconds": time.perf_counter() - clock, "iterations": res.iterations, "spp": settings.spp,
                      "psnr_db": psnr(fitted[name], truth, mask),
                      "psnr_all_db": psnr(fitted[name], truth, torch.ones_like(mask))}
    write_png(out / "bench_inverse_texture.png", torch.cat([truth, fitted["linear"], fitted["adam"]], 1))
    return {"texture_size": T, "visible_texels": int(mask.sum()), "smoothness": args.texture_smoothness, **rows}


def run_sun(mesh: ir.Mesh, cams: list, targets: torch.Tensor, args) -> dict:
    truth = torch.tensor(SUN) / torch.tensor(SUN).norm()
    axis = torch.linalg.cross(truth, torch.tensor([0.0, 0.0, 1.0]))
    start = so3_exp(axis / axis.norm() * math.radians(20)) @ truth
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(ALBEDO))], lights(start, 1.5), cams, check=False)
    clock = time.perf_counter()
    fit(scene, targets, ["sun"], FitSettings(iterations=args.sun_iterations, spp=4, views=4),
        progress=sys.stderr.isatty())
    sun = scene.lights[0]
    return {"seconds": time.perf_counter() - clock, "start_error_deg": _angle_deg(start, truth),
            "error_deg": _angle_deg(sun.unit_direction.detach(), truth),
            "irradiance": sun.irradiance.detach().tolist(), "irradiance_truth": IRRADIANCE}


def markdown(results: dict) -> str:
    """The table of the tasks in `results` (bench_inverse.json: one entry per task, each with its run's meta)."""
    rec, texture, sun = (results.get(k) for k in ("reconstruction", "texture", "sun"))
    ablation = results.get("ablation") or []
    runs = {}
    lines = ["# Inverse rendering on Spot", "",
             "Targets rendered by Mitsuba 3 (`direct`), 16 views, sun plus a faint constant sky.", "",
             "| task | result | target | seconds | run |", "|---|---|---|---|---|"]

    def run(entry: dict) -> str:
        key = (entry["meta"]["date"], entry["meta"]["command"])
        runs.setdefault(key, (len(runs) + 1, entry["meta"]))
        return str(runs[key][0])

    if rec:
        lines.append(f"| reconstruction from the sphere | Chamfer {rec['chamfer']:.4g} = {100 * rec['relative']:.2f} % "
                     f"of the diagonal ({rec['faces']} faces, albedo {', '.join(f'{a:.3f}' for a in rec['albedo'])} "
                     f"vs {ALBEDO}) | <= 0.5 %, <= 600 s | {rec['seconds']:.0f} | {run(rec)} |")
    if texture and "linear" in texture:
        for name, label in (("linear", "linear least squares"), ("adam", "Adam")):
            r = texture[name]
            lines.append(f"| albedo texture {texture['texture_size']}^2, known geometry, {label} ({r['iterations']} "
                         f"steps at {r['spp']} spp) | PSNR {r['psnr_db']:.1f} dB over {texture['visible_texels']} "
                         f"visible texels ({r['psnr_all_db']:.1f} dB over all) | >= 30 dB | {r['seconds']:.0f} | "
                         f"{run(texture)} |")
    if sun:
        lines.append(f"| sun direction from {sun['start_error_deg']:.0f} degrees off | {sun['error_deg']:.3f} degrees; "
                     f"irradiance {sun['irradiance'][0]:.3f} vs {sun['irradiance_truth']} | <= 0.5 degrees "
                     f"| {sun['seconds']:.0f} | {run(sun)} |")
    if ablation:
        lines += ["", f"Ablation (the reconstruction with one change each; run {run(ablation[0])}):", "",
                  "| variant | iterations | Chamfer (% of diagonal) | faces | seconds |", "|---|---|---|---|---|"]
        lines += [f"| {r['variant']} | {r['iterations']} | {100 * r['relative']:.2f} % | {r['faces']} | "
                  f"{r['seconds']:.0f} |" for r in ablation]
    lines += ["", "Runs:", ""]
    lines += [f"{i}. {m['date']}, commit {m['commit']}, {m['machine']}: `{m['command']}`"
              for i, m in sorted(runs.values(), key=lambda v: v[0])]
    return "\n".join(lines) + "\n"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--views", type=int, default=16)
    p.add_argument("--ref-spp", type=int, default=128)
    p.add_argument("--iterations", type=int, default=ReconstructSettings().iterations)
    p.add_argument("--stages", type=int, default=3)
    p.add_argument("--subdivisions", type=int, default=3)
    p.add_argument("--lr", type=float, default=ReconstructSettings().lr)
    p.add_argument("--stage-lr", type=float, default=ReconstructSettings().stage_lr)
    p.add_argument("--lam", type=float, default=ReconstructSettings().lam)
    p.add_argument("--spp", type=int, default=2)
    p.add_argument("--remesh", default=ReconstructSettings().remesh, choices=REMESH, help="between the stages")
    p.add_argument("--views-per-iteration", type=int, default=4)
    p.add_argument("--texture-size", type=int, default=256)
    p.add_argument("--texture-iterations", type=int, default=200, help="Adam steps of the contrast row")
    p.add_argument("--texture-rounds", type=int, default=4, help="rounds of the linear solver")
    p.add_argument("--texture-spp", type=int, default=16, help="samples per pixel of the linear solver")
    p.add_argument("--texture-smoothness", type=float, default=0.004, help="lambda of the linear solver's TV")
    p.add_argument("--sun-iterations", type=int, default=150)
    p.add_argument("--ablation-iterations", type=int, default=300)
    p.add_argument("--only", default=",".join(TASKS), help=f"comma-separated tasks to run, of {', '.join(TASKS)}")
    p.add_argument("--out", default=str(ROOT / "results"))
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    if not (DATA / "spot.obj").is_file():
        print(f"skipped: {DATA / 'spot.obj'} is absent (the shared data folder is not here)")
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(2)
    mesh = ir.load_mesh(DATA / "spot.obj", normals="smooth")
    welded = ir.load_mesh(DATA / "spot.obj", normals="flat")  # the reference surface for the Chamfer distance
    V, F = welded.vertices.detach(), welded.faces
    centre = 0.5 * (V.min(0).values + V.max(0).values)
    cams = fibonacci_cameras(args.views, args.size, centre)
    tasks = args.only.split(",")
    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        raise SystemExit(f"--only: unknown tasks {unknown}; expected some of {', '.join(TASKS)}")
    # the constant-albedo views of the reconstruction and the sun (the texture task renders its own)
    targets = (mitsuba_views(mesh, ir.Diffuse(ALBEDO), cams, args.ref_spp)
               if {"reconstruct", "sun", "ablation"} & set(tasks) else None)
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine(), "commit": git_state(),
            "command": " ".join([".venv/bin/python", "benchmarks/bench_inverse.py", *(argv or sys.argv[1:])]),
            "settings": vars(args)}
    settings = ReconstructSettings(iterations=args.iterations, stages=args.stages, subdivisions=args.subdivisions,
                                   views=args.views_per_iteration, spp=args.spp, lr=args.lr,
                                   stage_lr=args.stage_lr, lam=args.lam, remesh=args.remesh)
    path = out / "bench_inverse.json"

    def record(key: str, value) -> None:  # each task's result kept as soon as it is done: a stopped run loses none
        print(key, json.dumps(value), flush=True)
        results = read_json(path, "results") if path.is_file() else {}
        results[key] = value
        write_json(path, results)
        text = markdown(results)
        atomic_write(out / "bench_inverse.md", lambda tmp: Path(tmp).write_text(text))

    if "reconstruct" in tasks:
        record("reconstruction", {**run_reconstruction(cams, targets, V, F, settings, out=out), "meta": meta})
    if "texture" in tasks:
        record("texture", {**run_texture(mesh, cams, read_image(DATA / "spot_texture.png"), args, out), "meta": meta})
    if "sun" in tasks:
        record("sun", {**run_sun(mesh, cams, targets, args), "meta": meta})
    if "ablation" in tasks:
        base = dict(iterations=args.ablation_iterations, stages=args.stages, subdivisions=args.subdivisions,
                    views=args.views_per_iteration, spp=args.spp, lr=args.lr, stage_lr=args.stage_lr, lam=args.lam,
                    remesh=args.remesh)
        other = "split" if args.remesh == "isotropic" else "isotropic"
        variants = [("default", base, True), ("no boundary terms", base, False),
                    (f"remesh {other}", {**base, "remesh": other}, True),
                    ("one stage (no coarse to fine)", {**base, "stages": 1,
                                                       "subdivisions": args.subdivisions + args.stages - 1}, True),
                    ("Laplacian term 10", {**base, "smoothness": 10.0}, True),
                    ("L2 instead of L1", {**base, "loss": "l2"}, True)]
        ablation = []
        for name, kw, boundary in variants:
            row = run_reconstruction(cams, targets, V, F, ReconstructSettings(**kw), boundary=boundary,
                                     points=ABLATION_POINTS)
            ablation.append({"variant": name, "meta": meta, **row})
            record("ablation", ablation)
    print(markdown(read_json(path, "results")))


if __name__ == "__main__":
    main()
