"""Tracking benchmark: whole approach sequences rendered by Mitsuba 3 with a reflectance the solver's model lacks,
tracked by `tasks.track.Tracker` with the sun and exposure estimated; and the multi-start search's basin.

Sequences (the target images: Mitsuba 3 `direct`, a `roughplastic` BSDF (GGX α = 0.3, the scenario's albedo as
its diffuse reflectance), encoded as 8-bit sRGB PNG with Gaussian noise of σ = 2/255, read back):
- "iss": an approach from 300 m to 60 m along the line of sight with a slow tumble (0.25°/frame about a fixed
  axis) and a lateral drift; 30° field of view (the station overfills the view in the last frames).
- "itokawa": a flyby at 1500 m closest range, ±400 m along track, the view turning by the flyby geometry and
  the asteroid spinning 0.5°/frame.
The solver (invrender, a Lambertian model, intensity features, pyramid levels 1 then 0) starts from the first
frame's pose turned by 2° and moved by the scenario's translation error, with its sun 20° off and no knowledge of
the exposure. Success: a frame's errors within the seed's figures (ISS 0.12 m / 0.12°, Itokawa 2.38 m / 2.11°).
Reported per method: success fraction, error medians, the sun's error at the end, frames per second, and the
perturbed renders per frame over the sequence (the learned Jacobian lives across the frames).

Multi-start basin: for random true poses (any rotation) of the procedural satellite and the ISS, the pose found
with no start at all (`tasks.multistart`), counted a success within 1° and 2 % of the range.

Writes benchmarks/results/bench_track.json, bench_track.md and bench_track.png.

    python benchmarks/bench_track.py --frames 60 --scenarios iss,itokawa --methods lstsq,learned --basin 5
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

import invrender as ir
from bench_pose import DATA, SETUPS, camera_file, centred, random_truth, scene_for
from invrender.backends import render_mitsuba
from invrender.backends.invrender_backend import InvrenderBackend
from invrender.imageio_utils import save_figure, write_json
from invrender.scene.pose import so3_exp
from invrender.tasks.multistart import multistart_pose
from invrender.tasks.pose import pose_errors
from invrender.tasks.track import Tracker

ROOT = Path(__file__).resolve().parent
ROUGHPLASTIC_ALPHA = 0.3


def unit(v) -> torch.Tensor:
    v = torch.as_tensor(v, dtype=torch.float64)
    return v / v.norm()


def sequence_poses(name: str, frames: int) -> list[ir.Pose]:
    """The true object-to-camera poses of a scenario's frames (module docstring)."""
    R0 = so3_exp(torch.tensor([0.4, -0.9, 0.3], dtype=torch.float64))
    poses = []
    for k in range(frames):
        s = k / max(1, frames - 1)
        if name == "iss":
            spin = so3_exp(unit([0.3, 1.0, 0.2]) * math.radians(0.25 * k))
            t = torch.tensor([3.0 * s, -2.0 * s, 300.0 - 240.0 * s], dtype=torch.float64)
        else:                                         # a flyby: along-track offset x, closest range d
            x, d = -400.0 + 800.0 * s, 1500.0
            view = so3_exp(torch.tensor([0.0, -math.atan2(x, d), 0.0], dtype=torch.float64))  # line of sight turns
            spin = view @ so3_exp(unit([0.2, 0.1, 1.0]) * math.radians(0.5 * k))
            t = torch.tensor([0.0, 0.0, math.hypot(x, d)], dtype=torch.float64)
        poses.append(ir.Pose(ir.Rotation("matrix", (spin @ R0).float()), t.float()))
    return poses


def start_of(truth: ir.Pose, max_trans: float) -> ir.Pose:
    """The first frame's start: 2° about a fixed axis, max_trans along a fixed direction."""
    delta = torch.cat([unit([1.0, 2.0, -1.0]) * math.radians(2.0), unit([-1.0, 1.0, 2.0]) * max_trans])
    return truth.retract(delta.float())


def observe(mesh, setup, size: int, pose: ir.Pose, spp: int, seed: int, folder: Path,
            rng: torch.Generator) -> torch.Tensor:
    """The camera file of one frame: Mitsuba's roughplastic render at `pose`, 8-bit with noise."""
    bsdf = {"type": "twosided", "material": {"type": "roughplastic", "distribution": "ggx",
                                             "alpha": ROUGHPLASTIC_ALPHA,
                                             "diffuse_reflectance": {"type": "rgb", "value": setup.albedo}}}
    clean = render_mitsuba(scene_for(mesh, setup, size, pose), spp=spp, seed=seed, bsdfs={0: bsdf})
    return camera_file(clean, folder / f"frame_{seed:04d}.png", rng)


def track_case(name: str, method: str, args, folder: Path) -> dict:
    setup = SETUPS[name]
    mesh = centred(setup.load())
    truths = sequence_poses(name, args.frames)
    rng = torch.Generator().manual_seed(args.seed)
    images = [(f"frame_{k:04d}", observe(mesh, setup, args.size, p, args.target_spp, k, folder, rng))
              for k, p in enumerate(truths)]
    solver_scene = scene_for(mesh, setup, args.size, truths[0], "sun20")
    true_sun = unit(setup.sun).float()
    tracker = Tracker(InvrenderBackend(solver_scene, spp=args.spp), solver_scene.camera, mesh, jacobian=method,
                      pyramid=(1, 0), max_iters=args.max_iters, estimate_light=True, truth_sun=true_sun)
    start = time.perf_counter()
    rows = []
    for f in tracker.track(images, start_of(truths[0], setup.max_trans), truths):
        ok = not f.flagged and f.errors["rot_deg"] <= setup.tol_deg and f.errors["trans_m"] <= setup.tol_m
        rows.append({"frame": f.index, "rot_deg": f.errors["rot_deg"], "trans_m": f.errors["trans_m"],
                     "sun_deg": f.errors.get("sun_deg"), "exposure": f.exposure, "flagged": f.flagged,
                     "iterations": f.iterations, "perturbed_renders": f.perturbed_renders, "renders": f.renders,
                     "seconds": f.seconds, "success": ok})
        print(f"{name:<8} {method:<8} #{f.index:<3} rot {f.errors['rot_deg']:.3f}° trans {f.errors['trans_m']:.3f} "
              f"sun {f.errors.get('sun_deg', math.nan):.2f}° {f.perturbed_renders:>3} perturbed {f.seconds:.2f} s"
              f"{' FLAGGED ' + f.reason if f.flagged else ''}", flush=True)
    seconds = time.perf_counter() - start
    half = rows[len(rows) // 2:]
    return {"scenario": name, "method": method, "frames": len(rows), "rows": rows,
            "success": sum(r["success"] for r in rows) / len(rows),
            "median_rot_deg": statistics.median(r["rot_deg"] for r in rows),
            "median_trans_m": statistics.median(r["trans_m"] for r in rows),
            "final_sun_deg": rows[-1]["sun_deg"], "fps": len(rows) / seconds,
            "perturbed_per_frame_second_half": statistics.mean(r["perturbed_renders"] for r in half),
            "flagged": sum(r["flagged"] for r in rows), "tol_m": setup.tol_m, "tol_deg": setup.tol_deg}


def basin_case(name: str, args, folder: Path) -> dict:
    setup = SETUPS[name]
    mesh = centred(setup.load())
    rng = torch.Generator().manual_seed(args.seed + 1)
    out = []
    for trial in range(args.basin):
        truth = random_truth(setup, rng)
        clean = render_mitsuba(scene_for(mesh, setup, args.size, truth), spp=args.target_spp, seed=trial)
        image = camera_file(clean, folder / f"basin_{name}_{trial}.png", rng)
        scene = scene_for(mesh, setup, args.size, truth)
        res = multistart_pose(InvrenderBackend(scene, spp=args.spp), image, scene.camera, mesh, progress=False,
                              truth=truth)
        e = pose_errors(res.pose, truth)
        ok = e["rot_deg"] < 1.0 and e["trans_m"] < 0.02 * setup.distance
        out.append({"trial": trial, **e, "residual": res.residual, "renders": res.renders,
                    "seconds": res.seconds, "success": ok})
        print(f"basin {name:<9} #{trial} rot {e['rot_deg']:.3f}° trans {e['trans_m']:.3f} "
              f"{res.renders} renders {res.seconds:.1f} s {'ok' if ok else 'MISSED'}", flush=True)
    return {"scenario": name, "trials": out, "success": sum(t["success"] for t in out) / max(1, len(out)),
            "median_seconds": statistics.median(t["seconds"] for t in out) if out else None}


def plot(path: Path, cases: list[dict]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({c["scenario"] for c in cases})
    fig, axes = plt.subplots(len(names), 3, figsize=(15, 3.4 * len(names)), squeeze=False)
    for row, name in zip(axes, names):
        for c in (c for c in cases if c["scenario"] == name):
            k = [r["frame"] for r in c["rows"]]
            row[0].semilogy(k, [max(r["rot_deg"], 1e-5) for r in c["rows"]], ".-", label=c["method"])
            row[1].semilogy(k, [max(r["trans_m"], 1e-6) for r in c["rows"]], ".-", label=c["method"])
            row[2].plot(k, [r["perturbed_renders"] for r in c["rows"]], ".-", label=c["method"])
            tol_deg, tol_m = c["tol_deg"], c["tol_m"]
        row[0].axhline(tol_deg, color="k", ls="--", lw=0.8)
        row[1].axhline(tol_m, color="k", ls="--", lw=0.8)
        row[0].set(title=f"{name}: rotation error (deg)", xlabel="frame")
        row[1].set(title=f"{name}: translation error (m)", xlabel="frame")
        row[2].set(title=f"{name}: perturbed renders per frame", xlabel="frame")
        for a in row:
            a.grid(True, which="both", alpha=0.3)
            a.legend()
    fig.tight_layout()
    return save_figure(path, fig)


def markdown(result: dict) -> str:
    m = result["meta"]
    lines = [f"# Tracking benchmark ({m['date']}, {m['machine']}, torch {m['torch']}, {m['threads']} threads)", "",
             f"Settings: {json.dumps(m['settings'])}", "",
             "Targets: Mitsuba 3 `direct`, roughplastic (GGX α = 0.3), 8-bit with noise; solver: Lambertian, sun 20° "
             "off at the start, sun and exposure estimated per frame. Success: errors within the seed's figures.", "",
             "| scenario | method | frames | success | median rot (°) | median trans (m) | final sun error (°) | "
             "flagged | frames / s | perturbed renders / frame (2nd half) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in result["cases"]:
        sun = "n/a" if c["final_sun_deg"] is None else f"{c['final_sun_deg']:.2f}"
        lines.append(f"| {c['scenario']} | {c['method']} | {c['frames']} | {100 * c['success']:.0f} % | "
                     f"{c['median_rot_deg']:.4f} | {c['median_trans_m']:.4f} | {sun} | {c['flagged']} | "
                     f"{c['fps']:.2f} | {c['perturbed_per_frame_second_half']:.1f} |")
    if result["basin"]:
        lines += ["", "Multi-start from no start (random true rotations, success within 1° and 2 % of the range):", "",
                  "| model | trials | success | median time (s) |", "|---|---|---|---|"]
        for b in result["basin"]:
            lines.append(f"| {b['scenario']} | {len(b['trials'])} | {100 * b['success']:.0f} % | "
                         f"{b['median_seconds']:.1f} |")
    if result["skipped"]:
        lines += ["", *result["skipped"]]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=60, help="frames per sequence (0: the basin alone)")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--scenarios", default="iss,itokawa")
    p.add_argument("--methods", default="lstsq,learned")
    p.add_argument("--spp", type=int, default=8, help="samples per pixel of the solver's renders")
    p.add_argument("--target-spp", type=int, default=64, help="samples per pixel of Mitsuba's targets")
    p.add_argument("--max-iters", type=int, default=10, help="LM steps per pyramid level and frame")
    p.add_argument("--basin", type=int, default=5, help="multi-start trials per model (0: none)")
    p.add_argument("--basin-models", default="satellite,iss")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "results"))
    args = p.parse_args()
    torch.set_num_threads(2)
    cases, basin, skipped = [], [], []
    with tempfile.TemporaryDirectory(prefix="bench_track_") as tmp:
        for name in args.scenarios.split(",") if args.frames else []:
            if SETUPS[name].needs and not (DATA / SETUPS[name].needs).is_file():
                skipped.append(f"{name}: skipped, {DATA / SETUPS[name].needs} is absent")
                print(skipped[-1])
                continue
            for method in args.methods.split(","):
                cases.append(track_case(name, method, args, Path(tmp)))
        for name in args.basin_models.split(",") if args.basin else []:
            if SETUPS[name].needs and not (DATA / SETUPS[name].needs).is_file():
                skipped.append(f"basin {name}: skipped, {DATA / SETUPS[name].needs} is absent")
                continue
            basin.append(basin_case(name, args, Path(tmp)))
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "machine": f"{platform.node()} {platform.machine()} {platform.processor() or ''}".strip(),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "settings": vars(args)}
    result = {"meta": meta, "cases": cases, "basin": basin, "skipped": skipped}
    out = Path(args.out)
    write_json(out / "bench_track.json", result)
    (out / "bench_track.md").write_text(markdown(result))
    if cases:
        plot(out / "bench_track.png", cases)
    print(markdown(result))


if __name__ == "__main__":
    main()
