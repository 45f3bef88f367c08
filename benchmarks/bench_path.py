"""The path tracer against Mitsuba 3's `path` and `prb`, side by side in one process: forward time, the image's
agreement with a high-sample Mitsuba reference (next to Mitsuba's own at the same samples), forward + backward
time of the red wall's albedo gradient (invrender's path replay vs Mitsuba's `prb`), each renderer's gradient
against central differences of its own renders, and the peak memory of forward + backward against the path
length, path replay's next to plain autodiff's (the whole walk's graph kept).

Scenes: the Cornell box (models.scenes.cornell_box: area light, two boxes; depth 6) and a sphere in a corner of
a floor and a red and a green wall (models.scenes.sphere_in_a_corner) under a point light and a sky (depth 6),
under a ceiling panel (depth 4), and with a GGX metal sphere under a sky map with a sun patch (depth 3;
Mitsuba: principled, metallic 1).

    .venv/bin/python benchmarks/bench_path.py [--size 256] [--spp 16] [--repeats 3]

Timings alternate the two renderers (bench_direct.py's `_paired_times`). Writes benchmarks/results/bench_path.json
and .md (machine and date).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

import invrender as ir
from bench_direct import _paired_times
from invrender.backends.mitsuba import load_mitsuba, scene_dict
from invrender.diagnostics.gradcheck import smooth_weights
from invrender.models.scenes import ceiling_panel, cornell_box, sphere_in_a_corner

RESULTS = Path(__file__).resolve().parent / "results"


def _sky_map() -> torch.Tensor:
    H, W = 8, 16
    r = torch.arange(H, dtype=torch.float32)[:, None, None] / (H - 1)
    sky = ((0.15 + 0.25 * (1 - r)) * torch.tensor([0.6, 0.8, 1.0])).expand(H, W, 3).clone()
    sky[2:4, 3:5] = torch.tensor([6.0, 5.0, 4.0])
    return sky


def _panel(size: int) -> ir.Scene:
    scene = sphere_in_a_corner(size, size, lights=[ir.AreaLight(ceiling_panel(), (6.0, 5.0, 4.0))])
    scene.camera = ir.Camera.look_at(eye=(2.5, 2.9, 3.5), target=(0, 0.9, 0), up=(0, 1, 0), fov_y_deg=55.0,
                                     width=size, height=size)
    return scene


SCENES = {  # name: (builder of a size, max_depth, the red wall's object index)
    "Cornell box": (lambda s: cornell_box(s, s), 6, 3),
    "corner, point light + sky": (lambda s: sphere_in_a_corner(s, s, sky=0.3), 6, 1),
    "corner, ceiling panel (area light)": (_panel, 4, 1),
    "corner, metal sphere, sky map with a sun patch": (lambda s: sphere_in_a_corner(
        s, s, sky=_sky_map(), sphere_material=ir.Microfacet((0.9, 0.6, 0.3), roughness=0.35, metallic=1.0)), 3, 1),
}


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _mitsuba_albedo_key(params, index: int) -> str:
    """The Mitsuba parameter of object `index`'s reflectance (diffuse, possibly inside twosided)."""
    keys = [k for k in params.keys() if k.startswith(f"object_{index}.") and k.endswith("reflectance.value")]
    if len(keys) != 1:
        raise RuntimeError(f"expected one reflectance parameter of object_{index}, found {keys}")
    return keys[0]


def bench_scene(name: str, size: int, spp: int, repeats: int, fd_seeds: int) -> dict:
    import drjit as dr

    mi = load_mitsuba()
    build, depth, wall = SCENES[name]
    scene = build(size)
    ref = np.array(mi.render(mi.load_dict(scene_dict(scene, spp * 16, "path", 0, depth)), seed=99))
    m_scene = mi.load_dict(scene_dict(scene, spp, "path", 0, depth))
    ir_fwd = lambda: ir.render(scene, integrator="path", spp=spp, max_depth=depth)
    mi_fwd = lambda: dr.eval(mi.render(m_scene, spp=spp, seed=1))
    (t_ir, t_mi), rounds = _paired_times([ir_fwd, mi_fwd], repeats)
    a = ir_fwd().numpy()
    b = np.array(mi.render(m_scene, spp=spp, seed=1))

    W = smooth_weights((size, size, 3))
    albedo = scene.objects[wall].material.albedo

    def ir_grad():
        albedo.requires_grad_(True)
        albedo.grad = None
        (ir.render(scene, integrator="path", spp=spp, max_depth=depth) * W).sum().backward()
        albedo.requires_grad_(False)
        return albedo.grad.clone()

    d = scene_dict(scene, spp, "path", 0, depth)
    d["integrator"] = {"type": "prb", "max_depth": depth}
    m_grad_scene = mi.load_dict(d)
    params = mi.traverse(m_grad_scene)
    key = _mitsuba_albedo_key(params, wall)
    W_mi = mi.TensorXf(W.numpy())

    def mi_grad(seed: int = 1):
        p = params[key]
        dr.enable_grad(p)
        params.update()
        img = mi.render(m_grad_scene, params, spp=spp, seed=seed)
        dr.backward(dr.sum(img * W_mi, axis=None))
        g = dr.grad(p)
        dr.disable_grad(p)
        return np.array(g).reshape(-1)

    (tg_ir, tg_mi), grounds = _paired_times([ir_grad, mi_grad], repeats)
    g_ir, g_mi = ir_grad().numpy(), mi_grad()
    fd = {}
    if fd_seeds:
        base_ir, base_mi = albedo.detach().clone(), mi.Color3f(params[key])

        def ir_loss(seed, delta):
            if delta is None:
                albedo.requires_grad_(True)
                albedo.grad = None
                (ir.render(scene, integrator="path", spp=spp, seed=seed, max_depth=depth) * W).sum().backward()
                albedo.requires_grad_(False)
                return albedo.grad.numpy().copy()
            with torch.no_grad():
                albedo.copy_(base_ir + torch.as_tensor(delta, dtype=torch.float32))
                value = float((ir.render(scene, integrator="path", spp=spp, seed=seed, max_depth=depth) * W).sum())
                albedo.copy_(base_ir)
            return value

        def mi_loss(seed, delta):
            if delta is None:
                return mi_grad(seed)
            params[key] = base_mi + mi.Color3f(*(float(x) for x in delta))
            params.update()
            value = float(np.array(mi.render(m_grad_scene, params, spp=spp, seed=seed) * W_mi).sum(dtype=np.float64))
            params[key] = base_mi
            params.update()
            return value

        fd = _gradient_check(ir_loss, mi_loss, fd_seeds)
    return {**fd, "scene": name, "size": size, "spp": spp, "max_depth": depth,
            "forward_s": {"invrender": t_ir, "mitsuba": t_mi},
            "forward_ratio": float(np.median([r[0] / r[1] for r in rounds])),
            "rel_rmse_vs_reference": {"invrender": _rel(a, ref), "mitsuba": _rel(b, ref)},
            "mean": {"invrender": float(a.mean()), "mitsuba": float(b.mean()), "reference": float(ref.mean())},
            "gradient_s": {"invrender": tg_ir, "mitsuba_prb": tg_mi},
            "gradient_ratio": float(np.median([r[0] / r[1] for r in grounds])),
            "albedo_gradient": {"invrender": g_ir.tolist(), "mitsuba_prb": g_mi.tolist()}}


def _gradient_check(ir_loss, mi_loss, seeds: int, h: float = 0.01) -> dict:
    """Each renderer's albedo gradient, mean +- standard error over `seeds` seeds, and central differences of its
    own renders with the same seed on both sides (common random numbers). ir_loss / mi_loss(seed, delta) -> the
    loss at albedo + delta [3] (a float), or with delta None its gradient [3]."""
    out = {}
    for name, loss in (("invrender", ir_loss), ("mitsuba_prb", mi_loss)):
        ad, fd = [], []
        for seed in range(seeds):
            ad.append(loss(seed, None))
            steps = [np.eye(3)[k] * h for k in range(3)]
            fd.append([(loss(seed, e) - loss(seed, -e)) / (2 * h) for e in steps])
        ad, fd = np.array(ad), np.array(fd)
        n = np.sqrt(seeds)
        out[name] = {"autodiff": ad.mean(0).tolist(), "autodiff_se": (ad.std(0, ddof=1) / n).tolist(),
                     "fd": fd.mean(0).tolist(), "fd_se": (fd.std(0, ddof=1) / n).tolist(),
                     "rel_error": float(np.linalg.norm(ad.mean(0) - fd.mean(0)) / np.linalg.norm(fd.mean(0)))}
    return {"gradient_check": out}


MEMORY_RUN = """
import torch, invrender as ir
from invrender.models.scenes import cornell_box
from invrender.render.integrators.path import PathSettings, trace_paths
from invrender.render.render import make_job
from invrender.render.world import camera_rays

def status(key):  # kB
    return int(next(line for line in open("/proc/self/status") if line.startswith(key)).split()[1])

def run(size, spp, depth, plain):
    s = cornell_box(size, size)
    a = s.objects[3].material.albedo
    a.requires_grad_(True)
    if not plain:
        ir.render(s, integrator="path", spp=spp, max_depth=depth, rr_depth=depth).sum().backward()
        return
    job = make_job(s, "path", spp, 0, (), False, "auto", 1 << 30, None, True, PathSettings(depth, depth))
    w = job.world(s.parameters())
    i, b, pix, px = job.samples(w, 0, size * size * spp)
    o, d = camera_rays(w, b, px)
    L = trace_paths(w, b, o, d, i, 0, job.path, graph=True)[0]
    if L.requires_grad:  # depth 1: only the light is seen, nothing depends on the albedo
        L.sum().backward()

run(8, 1, DEPTH, PLAIN)  # compile and warm up
open("/proc/self/clear_refs", "w").write("5")  # reset the peak resident size (VmHWM)
before = status("VmRSS:")
run(SIZE, SPP, DEPTH, PLAIN)
print((status("VmHWM:") - before) / 1024)
"""


def peak_memory(depth: int, size: int, spp: int, plain: bool) -> float:
    """The peak resident size (MiB) that one forward + backward (the Cornell box's red-wall albedo gradient) at
    max_depth = rr_depth = depth adds to its process, warmed up beforehand (Linux: VmHWM reset through
    /proc/self/clear_refs): by path replay, or (`plain`) by autodiff of the whole walk (trace_paths(graph=True))."""
    code = (MEMORY_RUN.replace("DEPTH", str(depth)).replace("PLAIN", str(plain)).replace("SIZE", str(size))
            .replace("SPP", str(spp)))
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fd-seeds", type=int, default=4, help="seeds of the Cornell box's gradient check (0: none)")
    ap.add_argument("--memory-size", type=int, default=256, help="image side of the memory runs")
    ap.add_argument("--memory-only", action="store_true", help="redo the memory runs only (the rest from the last "
                    "results/bench_path.json)")
    args = ap.parse_args()
    today = datetime.date.today().isoformat()
    if args.memory_only:
        earlier = json.loads((RESULTS / "bench_path.json").read_text())
        rows, rows_date = earlier["rows"], earlier["meta"].get("rows_date", earlier["meta"]["date"])
    else:
        rows_date = today
        rows = [bench_scene(name, args.size, args.spp, args.repeats, args.fd_seeds if k == 0 else 0)
                for k, name in enumerate(SCENES)]
    depths = (1, 4, 8, 16)
    memory = {kind: {d: peak_memory(d, args.memory_size, 16, kind == "plain autodiff") for d in depths}
              for kind in ("path replay", "plain autodiff")}
    meta = {"date": today, "rows_date": rows_date, "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "torch": torch.__version__}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_path.json").write_text(json.dumps({"meta": meta, "rows": rows, "peak_rss_mib": memory},
                                                        indent=1))
    lines = [f"Path tracing, {args.size}x{args.size}, {args.spp} spp; {meta['machine']}, torch {meta['torch']}; "
             f"{rows_date}" + (f" (memory {today})" if rows_date != today else "") + ".", "",
             "| scene | depth | forward invrender / Mitsuba `path` (s) | ratio | rel RMSE vs 16x-spp Mitsuba "
             "(invrender / Mitsuba) | mean (invrender / Mitsuba / ref) | albedo gradient fwd+bwd invrender / "
             "Mitsuba `prb` (s) | ratio |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['max_depth']} | {r['forward_s']['invrender']:.2f} / "
                     f"{r['forward_s']['mitsuba']:.2f} | {r['forward_ratio']:.1f}x | "
                     f"{100 * r['rel_rmse_vs_reference']['invrender']:.1f} % / "
                     f"{100 * r['rel_rmse_vs_reference']['mitsuba']:.1f} % | {r['mean']['invrender']:.4f} / "
                     f"{r['mean']['mitsuba']:.4f} / {r['mean']['reference']:.4f} | "
                     f"{r['gradient_s']['invrender']:.2f} / {r['gradient_s']['mitsuba_prb']:.2f} | "
                     f"{r['gradient_ratio']:.1f}x |")
    fmt = lambda v: "(" + ", ".join(f"{x:.2f}" for x in v) + ")"
    lines += ["", "Red-wall albedo gradient (L = sum(W * image), W smooth random weights), seed 1, invrender's path "
              "replay and Mitsuba's `prb`:", "", "| scene | invrender | Mitsuba prb |", "|---|---|---|"]
    lines += [f"| {r['scene']} | {fmt(r['albedo_gradient']['invrender'])} | "
              f"{fmt(r['albedo_gradient']['mitsuba_prb'])} |" for r in rows]
    check = rows[0].get("gradient_check")
    if check:
        lines += ["", f"Cornell box, each renderer's albedo gradient against central differences of its own renders "
                  f"(step 0.01, common random numbers, {args.fd_seeds} seeds, mean +- standard error):", "",
                  "| renderer | autodiff | finite differences | relative error |", "|---|---|---|---|"]
        for name, c in check.items():
            lines.append(f"| {name} | {fmt(c['autodiff'])} +- {fmt(c['autodiff_se'])} | {fmt(c['fd'])} +- "
                         f"{fmt(c['fd_se'])} | {100 * c['rel_error']:.2f} % |")
    lines += ["", f"Memory (MiB) a {args.memory_size}x{args.memory_size}, 16 spp forward + backward of the Cornell box "
              "adds to its warmed-up process at its peak (albedo gradient, no Russian roulette), against the path "
              "length:", "",
              "| max_depth | " + " | ".join(str(d) for d in depths) + " |", "|---|" + "---|" * len(depths)]
    lines += [f"| {kind} | " + " | ".join(f"{m[d]:.0f}" for d in depths) + " |" for kind, m in memory.items()]
    (RESULTS / "bench_path.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
