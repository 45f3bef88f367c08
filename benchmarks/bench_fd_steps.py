"""Does a finite difference at one pixel of motion estimate the derivative? invrender's central differences of the
CAD benchmark's loss at shrinking steps, against its autodiff.

For each (model, view) of bench_gradients_cad.py: the autodiff of L = sum(W * image) (8 seeds, 16 spp) and
invrender's own central differences (common random numbers, --fd-spp, --seeds seeds) at steps of 1, 1/2, 1/4 ...
pixel of image motion per pose axis, with the relative error of the autodiff against each. Where a surface the
light grazes makes a shadow or a shading horizon sweep many pixels per pixel of motion, the loss is curved at a
sub-pixel scale and the one-pixel secant is not the derivative: the error then shrinks with the step.

    .venv/bin/python benchmarks/bench_fd_steps.py [--rows cubesat:pose,cubesat:sunlit] [--steps 1,0.5,0.25]
        [--seeds 6] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import numpy as np
import torch

import invrender as ir
from bench_gradients_cad import (
    Base,
    _rel,
    base_of,
    central_differences,
    invrender_autodiff,
    load_model,
    machine,
    model_path,
    view_scene,
)
from invrender.diagnostics.gradcheck import smooth_weights

ROOT = Path(__file__).resolve().parent


def study(model: str, view: str, steps: list[float], seeds: int, fd_spp: int) -> dict:
    scene = view_scene(load_model(model, "file"), model, view, 128, 256)
    cam = scene.cameras[0]
    W = smooth_weights((cam.height, cam.width, 3))
    one_px = base_of(scene, 1.0)
    ad = np.stack([invrender_autodiff(scene, one_px, W, 16, s, True) for s in range(8)]).mean(0)
    row = {"model": model, "view": view, "autodiff": ad.tolist(), "steps": []}
    for step in steps:
        base = Base(one_px.R0, one_px.t0, one_px.steps * step)
        g = np.stack([central_differences(lambda sc, seed: ir.render(sc, spp=fd_spp, seed=seed), scene, base, W, s)
                      for s in range(seeds)])
        m, se = g.mean(0), g.std(0, ddof=1) / np.sqrt(seeds)
        row["steps"].append({"step_px": step, "fd": m.tolist(), "se": se.tolist(),
                             "err_t": _rel(ad[:3], m[:3]), "err_rot": _rel(ad[3:], m[3:]),
                             "noise_t": float(np.linalg.norm(se[:3]) / np.linalg.norm(m[:3])),
                             "noise_rot": float(np.linalg.norm(se[3:]) / np.linalg.norm(m[3:]))})
        print(json.dumps(row["steps"][-1]), flush=True)
    return row


def markdown(meta: dict, rows: list[dict]) -> str:
    lines = [f"# Finite-difference steps on the CAD views ({meta['date']})", "", f"- machine: {meta['machine']}",
             f"- command: `{meta['command']}`", "",
             "err = |autodiff - FD| / |FD| of the translation / rotation 3-vectors; noise = |se| / |FD| of the FD.",
             "", "| model | view | step (px) | err t | err rot | FD noise t / rot |", "|---|---|---|---|---|---|"]
    for r in rows:
        for s in r["steps"]:
            lines.append(f"| {r['model']} | {r['view']} | {s['step_px']:g} | {100 * s['err_t']:.1f} % | "
                         f"{100 * s['err_rot']:.1f} % | {100 * s['noise_t']:.1f} % / {100 * s['noise_rot']:.1f} % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rows", default="cubesat:pose,cubesat:sunlit,iss:sunlit,iss:point,atlas_v:point")
    p.add_argument("--steps", default="1,0.5,0.25")
    p.add_argument("--seeds", type=int, default=6)
    p.add_argument("--fd-spp", type=int, default=256)
    p.add_argument("--out", default=str(ROOT / "results"))
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    rows = []
    for item in args.rows.split(","):
        model, view = item.split(":")
        if not model_path(model).is_file():
            print(f"{model}: skipped, {model_path(model)} is absent (the shared data folder is not here)")
            continue
        rows.append(study(model, view, [float(s) for s in args.steps.split(",")], args.seeds, args.fd_spp))
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
            "command": " ".join([".venv/bin/python", "benchmarks/bench_fd_steps.py", *(argv or sys.argv[1:])])}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_fd_steps.json").write_text(json.dumps({**meta, "rows": rows}, indent=1))
    (out / "bench_fd_steps.md").write_text(markdown(meta, rows))
    print(markdown(meta, rows))


if __name__ == "__main__":
    main()
