"""The path tracer's pose gradient through bounces against central differences and Mitsuba 3, in one process.

For the sphere of `sphere_in_a_corner` (objects[3]) and L = sum(W * image), W = smooth_weights: dL/dt by
invrender's path replay (interior + every boundary term: the camera's contours and shadows, the contours and
shadows seen from each path vertex), invrender's own central differences (common random numbers), Mitsuba 3's
`path` central differences (the independent renderer's forward images) and Mitsuba's `prb_projective` autodiff,
each with its standard error over seeds; and the time of one forward + backward, invrender's next to
`prb_projective`'s. Scenes: a point light (depth 4), a sky alone (depth 3), a ceiling panel (area light, depth 3).

    .venv/bin/python benchmarks/bench_path_geometry.py [--size 48] [--spp 64] [--seeds 8] [--step 0.005]

Writes benchmarks/results/bench_path_geometry.json and .md (machine and date).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

import invrender as ir
from invrender.backends.mitsuba import load_mitsuba, scene_dict
from invrender.diagnostics.gradcheck import smooth_weights
from invrender.models.scenes import ceiling_panel, sphere_in_a_corner

RESULTS = Path(__file__).resolve().parent / "results"
STEP = 0.005  # the FD step, metres (at 1 cm the secant of a loss curved at the sub-pixel scale biases it: the
#              point-light scene's x component 0.64 at 10 mm, 3.05 at 5 mm, 3.63 at 3 mm, autodiff 3.6-4.2)
MITSUBA_FD_SPP = 4  # Mitsuba's FD renders take this many times the samples (its noise is not common-number)


def _panel(size: int) -> ir.Scene:
    scene = sphere_in_a_corner(size, size, lights=[ir.AreaLight(ceiling_panel(), (6.0, 5.0, 4.0))])
    scene.camera = ir.Camera.look_at(eye=(2.5, 2.9, 3.5), target=(0, 0.9, 0), up=(0, 1, 0), fov_y_deg=55.0,
                                     width=size, height=size)
    return scene


SCENES = {  # name: (builder of a size, max_depth)
    "corner, point light": (lambda s: sphere_in_a_corner(s, s), 4),
    "corner, sky only": (lambda s: sphere_in_a_corner(s, s, sky=0.5, lights=[]), 3),
    "corner, ceiling panel": (_panel, 3),
}


def _mean_se(rows: list) -> tuple[list[float], list[float]]:
    a = np.array(rows, dtype=np.float64)
    return a.mean(0).tolist(), (a.std(0, ddof=1) / np.sqrt(len(a))).tolist()


def invrender_rows(scene: ir.Scene, W: torch.Tensor, spp: int, depth: int, seeds: int, h: float):
    t = scene.objects[3].pose.translation
    ad, fd, times = [], [], []
    t.requires_grad_(True)
    for seed in range(seeds):
        t.grad = None
        t0 = time.perf_counter()
        (ir.render(scene, integrator="path", spp=spp, seed=seed, max_depth=depth) * W).sum().backward()
        times.append(time.perf_counter() - t0)
        ad.append(t.grad.tolist())
    t.requires_grad_(False)
    with torch.no_grad():
        for seed in range(seeds):
            row = []
            for c in range(3):
                sums = []
                for sign in (1.0, -1.0):
                    t[c] += sign * h
                    sums.append(float((ir.render(scene, integrator="path", spp=spp, seed=seed, max_depth=depth)
                                       * W).sum()))
                    t[c] -= sign * h
                row.append((sums[0] - sums[1]) / (2 * h))
            fd.append(row)
    return ad, fd, float(np.median(times))


def mitsuba_rows(scene: ir.Scene, W: torch.Tensor, spp: int, depth: int, seeds: int, h: float):
    import drjit as dr

    mi = load_mitsuba()
    mi.set_log_level(mi.LogLevel.Error)
    weights = mi.TensorXf(W.numpy())
    key = "object_3.vertex_positions"
    projective = mi.load_dict(scene_dict(scene, spp, integrator="prb_projective", max_depth=depth))
    params = mi.traverse(projective)
    X0 = mi.Float(params[key])
    ad, times = [], []
    for seed in range(seeds):
        dt = mi.Vector3f(0.0)
        dr.enable_grad(dt)
        moved = dr.unravel(mi.Vector3f, X0) + dt
        params[key] = dr.ravel(moved)
        params.update()
        t0 = time.perf_counter()
        image = mi.render(projective, params, spp=spp, seed=seed, seed_grad=seed + 1000)
        dr.backward(dr.sum(image * weights, axis=None))
        g = dr.grad(dt)
        dr.sync_thread()
        times.append(time.perf_counter() - t0)
        ad.append([float(g[c][0]) for c in range(3)])
    forward = mi.load_dict(scene_dict(scene, spp, integrator="path", max_depth=depth))
    params = mi.traverse(forward)
    base = np.array(params[key], dtype=np.float64).reshape(-1, 3)
    fd = []
    for seed in range(seeds):
        row = []
        for c in range(3):
            sums = []
            for sign in (1.0, -1.0):
                X = base.copy()
                X[:, c] += sign * h
                params[key] = mi.Float(X.ravel().astype(np.float32))
                params.update()
                img = np.array(mi.render(forward, params, spp=spp * MITSUBA_FD_SPP, seed=seed))
                sums.append(float((img * W.numpy()).sum()))
            row.append((sums[0] - sums[1]) / (2 * h))
        fd.append(row)
    return ad, fd, float(np.median(times))


def _rel(a: list[float], b: list[float]) -> float:
    return float(np.linalg.norm(np.subtract(a, b)) / max(np.linalg.norm(b), 1e-30))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--step", type=float, default=STEP, help="central differences' step (m)")
    args = ap.parse_args()
    rows = []
    for name, (build, depth) in SCENES.items():
        scene = build(args.size)
        W = smooth_weights((args.size, args.size, 3))
        ad, fd, t_ir = invrender_rows(scene, W, args.spp, depth, args.seeds, args.step)
        m_ad, m_fd, t_mi = mitsuba_rows(scene, W, args.spp, depth, args.seeds, args.step)
        row = {"scene": name, "depth": depth}
        for key, value in (("ad", ad), ("fd", fd), ("mitsuba_fd", m_fd), ("mitsuba_projective", m_ad)):
            row[key], row[key + "_se"] = _mean_se(value)
        row.update(seconds=t_ir, mitsuba_seconds=t_mi, err_vs_mitsuba_fd=_rel(row["ad"], row["mitsuba_fd"]),
                   err_vs_own_fd=_rel(row["ad"], row["fd"]),
                   mitsuba_projective_err=_rel(row["mitsuba_projective"], row["mitsuba_fd"]))
        rows.append(row)
        print(json.dumps(row), flush=True)
    meta = {"date": datetime.date.today().isoformat(), "machine": platform.processor() or platform.machine(),
            "cpus": torch.get_num_threads(), "size": args.size, "spp": args.spp, "seeds": args.seeds, "h": args.step,
            "mitsuba_fd_spp": args.spp * MITSUBA_FD_SPP}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_path_geometry.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    fmt = lambda v, e: "(" + ", ".join(f"{a:.3g}" for a in v) + ") ± (" + ", ".join(f"{b:.2g}" for b in e) + ")"  # noqa: E731
    lines = [f"# Path tracer: pose gradient through bounces ({meta['date']}, {meta['machine']}, "
             f"{meta['cpus']} threads)",
             "", f"{args.size}x{args.size}, {args.spp} spp, {args.seeds} seeds, FD step {args.step} m (Mitsuba's FD at "
             f"{meta['mitsuba_fd_spp']} spp). Command: `.venv/bin/python benchmarks/bench_path_geometry.py`", "",
             "| scene | depth | invrender autodiff | invrender FD | Mitsuba `path` FD | Mitsuba `prb_projective` | "
             "error vs Mitsuba FD (invrender / prb_projective) | fwd+bwd s (invrender / prb_projective) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['depth']} | {fmt(r['ad'], r['ad_se'])} | {fmt(r['fd'], r['fd_se'])} | "
                     f"{fmt(r['mitsuba_fd'], r['mitsuba_fd_se'])} | "
                     f"{fmt(r['mitsuba_projective'], r['mitsuba_projective_se'])}"
                     f" | {100 * r['err_vs_mitsuba_fd']:.1f} % / {100 * r['mitsuba_projective_err']:.1f} % | "
                     f"{r['seconds']:.2f} / {r['mitsuba_seconds']:.2f} |")
    (RESULTS / "bench_path_geometry.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
