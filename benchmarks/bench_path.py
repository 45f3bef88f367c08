"""The path tracer against Mitsuba 3's `path` and `prb`, side by side in one process: forward time, the image's
agreement with a high-sample Mitsuba reference (next to Mitsuba's own at the same samples), forward + backward
time of an albedo gradient (invrender's path replay vs Mitsuba's `prb`), and the backward pass's peak memory
against the path length (path replay keeps it flat).

Scenes (models.scenes.sphere_in_a_corner): a sphere in a corner of a grey floor and a red and a green wall,
  - "corner, point light + sky": depth 6;
  - "corner, ceiling panel (area light)": depth 4;
  - "corner, metal sphere, sky map with a sun patch": depth 3, GGX conductor (Mitsuba: principled, metallic 1).

    .venv/bin/python benchmarks/bench_path.py [--size 128] [--spp 64] [--repeats 3]

Timings alternate the two renderers (bench_direct.py's `_paired_times`). Writes benchmarks/results/bench_path.json
and .md (machine and date).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

import invrender as ir
from bench_direct import _paired_times
from invrender.backends.mitsuba import load_mitsuba, scene_dict
from invrender.diagnostics.gradcheck import smooth_weights
from invrender.models.scenes import ceiling_panel, sphere_in_a_corner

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


SCENES = {
    "corner, point light + sky": (lambda s: sphere_in_a_corner(s, s, sky=0.3), 6),
    "corner, ceiling panel (area light)": (_panel, 4),
    "corner, metal sphere, sky map with a sun patch": (lambda s: sphere_in_a_corner(
        s, s, sky=_sky_map(), sphere_material=ir.Microfacet((0.9, 0.6, 0.3), roughness=0.35, metallic=1.0)), 3),
}


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _mitsuba_albedo_key(params) -> str:
    """The Mitsuba parameter of the red wall's reflectance (object_1; diffuse, possibly inside twosided)."""
    keys = [k for k in params.keys() if k.startswith("object_1.") and k.endswith("reflectance.value")]
    if len(keys) != 1:
        raise RuntimeError(f"expected one reflectance parameter of object_1, found {keys}")
    return keys[0]


def bench_scene(name: str, size: int, spp: int, repeats: int) -> dict:
    import drjit as dr

    mi = load_mitsuba()
    build, depth = SCENES[name]
    scene = build(size)
    ref = np.array(mi.render(mi.load_dict(scene_dict(scene, spp * 16, "path", 0, depth)), seed=99))
    m_scene = mi.load_dict(scene_dict(scene, spp, "path", 0, depth))
    ir_fwd = lambda: ir.render(scene, integrator="path", spp=spp, max_depth=depth)
    mi_fwd = lambda: dr.eval(mi.render(m_scene, spp=spp, seed=1))
    (t_ir, t_mi), rounds = _paired_times([ir_fwd, mi_fwd], repeats)
    a = ir_fwd().numpy()
    b = np.array(mi.render(m_scene, spp=spp, seed=1))

    W = smooth_weights((size, size, 3))
    albedo = scene.objects[1].material.albedo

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
    key = _mitsuba_albedo_key(params)
    W_mi = mi.TensorXf(W.numpy())

    def mi_grad():
        p = params[key]
        dr.enable_grad(p)
        params.update()
        img = mi.render(m_grad_scene, params, spp=spp, seed=1)
        dr.backward(dr.sum(img * W_mi, axis=None))
        g = dr.grad(p)
        dr.disable_grad(p)
        return np.array(g)

    (tg_ir, tg_mi), grounds = _paired_times([ir_grad, mi_grad], repeats)
    g_ir, g_mi = ir_grad().numpy(), mi_grad().reshape(-1)
    return {"scene": name, "size": size, "spp": spp, "max_depth": depth,
            "forward_s": {"invrender": t_ir, "mitsuba": t_mi},
            "forward_ratio": float(np.median([r[0] / r[1] for r in rounds])),
            "rel_rmse_vs_reference": {"invrender": _rel(a, ref), "mitsuba": _rel(b, ref)},
            "mean": {"invrender": float(a.mean()), "mitsuba": float(b.mean()), "reference": float(ref.mean())},
            "gradient_s": {"invrender": tg_ir, "mitsuba_prb": tg_mi},
            "gradient_ratio": float(np.median([r[0] / r[1] for r in grounds])),
            "albedo_gradient": {"invrender": g_ir.tolist(), "mitsuba_prb": g_mi.tolist()}}


def peak_memory(depth: int, size: int, spp: int) -> float:
    """Peak RSS (MiB) of one forward + backward (albedo gradient) at max_depth = rr_depth = depth, in a fresh
    process (ru_maxrss only grows)."""
    code = (f"import resource, torch, invrender as ir\n"
            f"from invrender.models.scenes import sphere_in_a_corner\n"
            f"s = sphere_in_a_corner({size}, {size}, sky=0.3)\n"
            f"a = s.objects[1].material.albedo; a.requires_grad_(True)\n"
            f"ir.render(s, integrator='path', spp={spp}, max_depth={depth}, rr_depth={depth}).sum().backward()\n"
            f"print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rows = [bench_scene(name, args.size, args.spp, args.repeats) for name in SCENES]
    memory = {d: peak_memory(d, 256, 16) for d in (2, 4, 8, 16)}
    meta = {"date": datetime.date.today().isoformat(), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "torch": torch.__version__, "peak_rss_self_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bench_path.json").write_text(json.dumps({"meta": meta, "rows": rows, "peak_rss_mib_by_depth": memory},
                                                        indent=1))
    lines = [f"Path tracing, {args.size}x{args.size}, {args.spp} spp; {meta['machine']}, torch {meta['torch']}; "
             f"{meta['date']}.", "",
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
    lines += ["", "Albedo gradient of the red wall (L = sum(W * image), W smooth random weights), invrender's path "
              "replay and Mitsuba's `prb`, one seed each:", "", "| scene | invrender | Mitsuba prb |", "|---|---|---|"]
    for r in rows:
        fmt = lambda v: "(" + ", ".join(f"{x:.1f}" for x in v) + ")"
        lines.append(f"| {r['scene']} | {fmt(r['albedo_gradient']['invrender'])} | "
                     f"{fmt(r['albedo_gradient']['mitsuba_prb'])} |")
    lines += ["", "Peak RSS of a 256x256, 16 spp forward + backward (albedo gradient, no Russian roulette) against "
              "the path length:", "", "| max_depth | peak RSS (MiB) |", "|---|---|"]
    lines += [f"| {d} | {m:.0f} |" for d, m in memory.items()]
    (RESULTS / "bench_path.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
