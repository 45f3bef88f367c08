"""Direct lighting, side by side with Mitsuba 3 in one process: forward time, forward + backward time of a
translation gradient with visibility (boundary) terms, peak memory, and each renderer's gradient error against
central finite differences of its own forward renders (common random numbers).

Scenes (the issue's): a 20,480-face smooth icosphere before a backdrop that catches its shadow, and the
flat-shaded procedural satellite before a backdrop; point light; 256x256, 16 spp. Mitsuba: `direct` for the
forward, `direct_projective` for forward + backward.

The two renderers are timed in alternation (invrender, Mitsuba, invrender, ...), so that both see the same
load on the machine (a shared virtual machine's timings drift by tens of percent within a minute); the ratios are
the medians of the per-pair ratios, the times the medians of each renderer's own; each timed call follows an
untimed one of the same renderer (steady state: right after the other renderer, Dr.Jit's worker threads are still
spinning, and after an idle pause the caches are cold). Peak memory is the process's
(ru_maxrss): invrender's before Mitsuba is loaded, Mitsuba's with both.

    .venv/bin/python benchmarks/bench_direct.py [--size 256] [--spp 16] [--repeats 3] [--fd-seeds 4]

Writes benchmarks/results/bench_direct.json and .md (a table with machine and date).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import invrender as ir
from invrender.diagnostics.gradcheck import smooth_weights
from invrender.models.scenes import satellite_on_backdrop, sphere_on_backdrop

SCENES = {"sphere (20,480 faces, smooth)": sphere_on_backdrop, "satellite (flat)": satellite_on_backdrop}


def _paired_times(fns: list, repeats: int) -> tuple[list[float], list[list[float]]]:
    """Each of fns timed `repeats` times in alternation after one warm-up call each (BVH builds, JIT
    compilation); in each round every fn is called twice back to back and the second call timed: the first
    absorbs the change of renderer (measured here: invrender right after a Mitsuba render took 70 ms, 56 ms alone,
    Dr.Jit's threads still spinning on the two cores; after 200 ms idle 52-62 ms against 40-41 ms back to back,
    caches and threads gone cold) -> (the median time of each, the per-round times [repeats][len(fns)])."""
    for fn in fns:
        fn()
    rounds = []
    for _ in range(repeats):
        times = []
        for fn in fns:
            fn()
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        rounds.append(times)
    return [statistics.median(r[k] for r in rounds) for k in range(len(fns))], rounds


def _rel_err(ad: np.ndarray, fd: np.ndarray) -> float:
    return float(np.linalg.norm(ad - fd) / max(np.linalg.norm(fd), 1e-12))


# ---- invrender ----------------------------------------------------------------------------------------------
def invrender_runner(scene: ir.Scene, spp: int, fd_seeds: int, h: float):
    """(forward, forward_backward, evaluate): the two timed calls, and the gradient check -> dict."""
    t = scene.objects[0].pose.translation
    w = smooth_weights((scene.cameras[0].height, scene.cameras[0].width, 3))

    def forward():
        with torch.no_grad():
            return ir.render(scene, spp=spp, seed=0)

    def forward_backward(seed=0):
        t.grad = None
        t.requires_grad_(True)
        (ir.render(scene, spp=spp, seed=seed) * w).sum().backward()
        t.requires_grad_(False)
        return t.grad.clone()

    def evaluate() -> dict:
        return _invrender_gradients(scene, t, w, forward_backward, spp, fd_seeds, h)

    return forward, forward_backward, evaluate


def _invrender_gradients(scene, t, w, forward_backward, spp: int, fd_seeds: int, h: float) -> dict:
    ads = np.stack([forward_backward(s).numpy() for s in range(fd_seeds)])
    base = t.detach().clone()
    fds = np.zeros((fd_seeds, 3))
    with torch.no_grad():
        for s in range(fd_seeds):
            for k in range(3):
                e = torch.zeros(3)
                e[k] = h
                t.copy_(base + e)
                plus = float((ir.render(scene, spp=spp, seed=s) * w).sum())
                t.copy_(base - e)
                minus = float((ir.render(scene, spp=spp, seed=s) * w).sum())
                fds[s, k] = (plus - minus) / (2 * h)
        t.copy_(base)
    ad, fd = ads.mean(0), fds.mean(0)
    se = (lambda x: (x.std(0, ddof=1) / np.sqrt(len(x))).tolist()) if fd_seeds > 1 else (lambda x: [0.0] * 3)
    return {"grad": ad.tolist(), "fd": fd.tolist(), "grad_se": se(ads), "fd_se": se(fds),
            "grad_rel_err": _rel_err(ad, fd)}


# ---- Mitsuba 3 --------------------------------------------------------------------------------------------
def mitsuba_runner(scene: ir.Scene, spp: int, fd_seeds: int, h: float):
    """(forward, forward_backward, evaluate) as invrender_runner, for Mitsuba's direct / direct_projective."""
    from invrender.backends.mitsuba import load_mitsuba, scene_dict

    mi = load_mitsuba()
    import drjit as dr

    w_np = smooth_weights((scene.cameras[0].height, scene.cameras[0].width, 3)).numpy()
    weights = mi.TensorXf(w_np)
    fwd_scene = mi.load_dict(scene_dict(scene, spp, integrator="direct"))
    proj_scene = mi.load_dict(scene_dict(scene, spp, integrator="direct_projective"))

    def forward():
        img = mi.render(fwd_scene, spp=spp, seed=0)
        dr.eval(img)
        dr.sync_thread()  # the LLVM backend runs kernels asynchronously: wait for this one to finish
        return img

    params = mi.traverse(proj_scene)
    key = "object_0.vertex_positions"
    v0 = dr.unravel(mi.Point3f, params[key])
    v0 = mi.Point3f(np.array(v0.x), np.array(v0.y), np.array(v0.z))  # a detached copy

    def forward_backward(seed=0):
        tr = mi.Vector3f(0.0)
        dr.enable_grad(tr)
        params[key] = dr.ravel(v0 + tr)
        params.update()
        img = mi.render(proj_scene, params, spp=spp, seed=seed, seed_grad=seed + 1000)
        loss = dr.sum(img * weights, axis=None)
        dr.backward(loss)
        g = dr.grad(tr)
        dr.sync_thread()
        return np.array([g.x[0], g.y[0], g.z[0]])

    def evaluate() -> dict:
        ad = np.stack([forward_backward(s) for s in range(fd_seeds)]).mean(0)
        fd = _mitsuba_fd(mi, dr, fwd_scene, key, w_np, spp, fd_seeds, h)
        return {"grad": ad.tolist(), "fd": fd.tolist(), "grad_rel_err": _rel_err(ad, fd)}

    return forward, forward_backward, evaluate


def _mitsuba_fd(mi, dr, fwd_scene, key: str, w_np: np.ndarray, spp: int, fd_seeds: int, h: float) -> np.ndarray:
    fparams = mi.traverse(fwd_scene)
    fv0 = dr.unravel(mi.Point3f, fparams[key])
    fv0 = mi.Point3f(np.array(fv0.x), np.array(fv0.y), np.array(fv0.z))
    fd = np.zeros(3)
    for s in range(fd_seeds):
        for k in range(3):
            vals = []
            for sign in (1, -1):
                d = [0.0, 0.0, 0.0]
                d[k] = sign * h
                fparams[key] = dr.ravel(fv0 + mi.Vector3f(*d))
                fparams.update()
                img = mi.render(fwd_scene, fparams, spp=spp, seed=s)
                vals.append(float(np.sum(np.array(img) * w_np)))
            fd[k] += (vals[0] - vals[1]) / (2 * h) / fd_seeds
    fparams[key] = dr.ravel(fv0)
    fparams.update()
    return fd


def bench_scene(name: str, make, args) -> dict:
    """One scene's row: both renderers' times (in alternation), ratios, peak memory and gradient checks."""
    runners = {"invrender": invrender_runner(make(args.size, args.size), args.spp, args.fd_seeds, args.step)}
    runners["invrender"][1]()  # its peak memory before Mitsuba is loaded (ru_maxrss is the process's)
    peak = {"invrender": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    row = {"scene": name}
    try:
        runners["mitsuba"] = mitsuba_runner(make(args.size, args.size), args.spp, args.fd_seeds, args.step)
    except Exception as exc:  # Mitsuba missing or its LLVM backend unavailable: report, keep invrender's row
        row["mitsuba"] = {"error": f"{type(exc).__name__}: {exc}"}
    names = list(runners)
    f, f_rounds = _paired_times([runners[k][0] for k in names], args.repeats)
    fb, fb_rounds = _paired_times([runners[k][1] for k in names], args.repeats)
    peak["mitsuba"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the process's, both loaded
    for k, who in enumerate(names):
        row[who] = {"forward_s": f[k], "forward_backward_s": fb[k], "peak_rss_mib": peak[who], **runners[who][2]()}
    if len(names) == 2:
        row["forward_ratio"] = statistics.median(r[0] / r[1] for r in f_rounds)
        row["forward_backward_ratio"] = statistics.median(r[0] / r[1] for r in fb_rounds)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fd-seeds", type=int, default=4)
    ap.add_argument("--step", type=float, default=0.02, help="FD step of the translation (m)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args()
    rows = []
    for name, make in SCENES.items():
        rows.append(bench_scene(name, make, args))
        print(json.dumps(rows[-1], indent=1), flush=True)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}"
    date = datetime.date.today().isoformat()
    lines = [f"Direct lighting, {args.size}x{args.size}, {args.spp} spp, point light; {machine}; {date}.", "",
             "| scene | renderer | forward (s) | fwd+bwd with visibility (s) | peak RSS (MiB) | "
             "translation grad error vs FD |", "|---|---|---|---|---|---|"]
    for row in rows:
        for who in ("invrender", "mitsuba"):
            r = row[who]
            if "error" in r:
                lines.append(f"| {row['scene']} | {who} | n/a | n/a | n/a | {r['error'][:60]} |")
                continue
            label = who if who == "invrender" else "Mitsuba 3 (direct / direct_projective)"
            lines.append(f"| {row['scene']} | {label} | {r['forward_s']:.3f} | {r['forward_backward_s']:.3f} | "
                         f"{r['peak_rss_mib']:.0f} | {100 * r['grad_rel_err']:.1f}% |")
        if "forward_ratio" in row:
            lines.append(f"| {row['scene']} | ratio invrender / Mitsuba (median per pair) | "
                         f"{row['forward_ratio']:.2f}x | {row['forward_backward_ratio']:.2f}x | | |")
    lines += ["", f"invrender's translation gradient per component, mean +- standard error over {args.fd_seeds} seeds "
              f"(finite differences: step {args.step}, common random numbers):", "",
              "| scene | component | autodiff | finite differences | relative difference |", "|---|---|---|---|---|"]
    for row in rows:
        r = row["invrender"]
        for k, axis in enumerate("xyz"):
            lines.append(f"| {row['scene']} | {axis} | {r['grad'][k]:.1f} +- {r['grad_se'][k]:.1f} | "
                         f"{r['fd'][k]:.1f} +- {r['fd_se'][k]:.1f} | "
                         f"{100 * abs(r['grad'][k] - r['fd'][k]) / max(abs(r['fd'][k]), 1e-12):.1f}% |")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_direct.json").write_text(json.dumps({"machine": machine, "date": date, "args": vars(args),
                                                       "rows": rows}, indent=2))
    (out / "bench_direct.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
