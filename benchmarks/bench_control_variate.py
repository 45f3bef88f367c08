"""The recursive control variate (optim/control_variates.py) against the plain gradient at equal cost.

A texture fit (a 16 x 16 checker on a sunlit rectangle, 64 px, the L2 loss of `invrender fit`): a trajectory
theta_0 .. theta_K is made once by Adam on the plain 1-spp gradient; then, along that fixed trajectory, R
independent runs of the control variate at S spp (two gradient evaluations an iteration, each with the run's seed
for that iteration) give G_k, and R plain gradients at 2 S spp give F_k: the same renders per iteration. The
variance over the runs, summed over the texels, of each, at iterations k, is reported as the ratio
Var(F_2S) / Var(G) (> 1: the control variate wins at equal cost), with the seconds per estimate, and the texture
error of `fit` itself after the same iterations with and without it (Adam scales its steps by the gradient's
spread, so the final error can gain less than the variance). Writes benchmarks/results/bench_control_variate.json
and .md.

    .venv/bin/python benchmarks/bench_control_variate.py [--iterations 60] [--runs 8] [--spp 1]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time
from pathlib import Path

import torch

import invrender as ir
from invrender.models.primitives import rectangle
from invrender.optim.control_variates import RecursiveControlVariate
from invrender.tasks.fit import FitSettings, fit

ROOT = Path(__file__).resolve().parent


def _setup(size: int = 64, texels: int = 16):
    cam = ir.Camera.look_at(eye=(0, 0, 2.6), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=45, width=size, height=size)
    yy, xx = torch.meshgrid(torch.arange(texels), torch.arange(texels), indexing="ij")
    checker = torch.where(((yy // 4 + xx // 4) % 2 == 0)[..., None], torch.tensor([0.8, 0.3, 0.2]),
                          torch.tensor([0.2, 0.5, 0.7]))
    light = [ir.DirectionalLight((0.0, 0.3, -1.0), 3.0)]
    with torch.no_grad():
        target = ir.render(ir.Scene([ir.Object(rectangle(), ir.Diffuse(checker))], light, cam), spp=256, seed=1000)
    return cam, light, checker, target


def _gradient(cam, light, target, A: torch.Tensor, spp: int, seed: int) -> torch.Tensor:
    """d/dA of mean |R(A) - I|^2 at texture A [T, T, 3], rendered at spp with seed."""
    A = A.detach().clone().requires_grad_(True)
    img = ir.render(ir.Scene([ir.Object(rectangle(), ir.Diffuse(A))], light, cam), spp=spp, seed=seed)
    ((img - target) ** 2).mean().backward()
    return A.grad


def trajectory(cam, light, target, iterations: int, spp: int, texels: int = 16) -> list[torch.Tensor]:
    """theta_0 .. theta_K: Adam (lr 0.02) on the plain gradient at spp, from a grey texture."""
    A = torch.full((texels, texels, 3), 0.5, requires_grad=True)
    opt = torch.optim.Adam([A], lr=0.02)
    out = []
    for k in range(iterations):
        out.append(A.detach().clone())
        A.grad = _gradient(cam, light, target, A, spp, 10_000 + k)
        opt.step()
        with torch.no_grad():
            A.clamp_(0.01, 0.99)
    return out


def run(args: argparse.Namespace) -> dict:
    cam, light, checker, target = _setup()
    thetas = trajectory(cam, light, target, args.iterations, args.spp)
    marks = [k for k in (5, 10, 20, 40, args.iterations - 1) if k < args.iterations]
    G = {k: [] for k in marks}
    clock = time.perf_counter()
    for r in range(args.runs):
        cv = RecursiveControlVariate()
        for k, A in enumerate(thetas):
            seed = 1_000_000 * (r + 1) + k
            F = [_gradient(cam, light, target, A, args.spp, seed)]
            H = None if cv.previous is None else [_gradient(cam, light, target, cv.previous[0], args.spp, seed)]
            g = cv.combine(F, H)[0]
            cv.remember([A])
            if k in G:
                G[k].append(g)
    seconds_cv = (time.perf_counter() - clock) / (args.runs * args.iterations)
    clock = time.perf_counter()
    plain = {k: [_gradient(cam, light, target, thetas[k], 2 * args.spp, 1_000_000 * (r + 1) + k)
                 for r in range(args.runs)] for k in marks}
    seconds_plain = (time.perf_counter() - clock) / (args.runs * len(marks))
    rows = []
    for k in marks:
        var_G = float(torch.stack(G[k]).var(0).sum())
        var_F = float(torch.stack(plain[k]).var(0).sum())
        rows.append({"iteration": k, "var_plain_2spp": var_F, "var_cv": var_G, "ratio": var_F / max(var_G, 1e-300)})
    final = {}
    for cv_on in (False, True):
        spp = args.spp if cv_on else 2 * args.spp
        errs = []
        for seed in range(args.fit_seeds):
            scene = ir.Scene([ir.Object(rectangle(), ir.Diffuse(0.5))], light, cam)
            fit(scene, target, ["albedo_texture"], FitSettings(iterations=args.iterations, spp=spp, texture_size=16,
                                                              seed=1000 * seed, control_variate=cv_on))
            tex = scene.objects[0].material.albedo
            errs.append(float((tex[1:15, 1:15] - checker[1:15, 1:15]).pow(2).mean().sqrt()))
        final["control_variate" if cv_on else "plain_2spp"] = errs
    return {"date": datetime.date.today().isoformat(), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "torch": torch.__version__, "iterations": args.iterations, "runs": args.runs, "spp": args.spp,
            "rows": rows, "seconds_per_estimate": {"control_variate": seconds_cv, "plain_2spp": seconds_plain},
            "fit_texture_rmse": final}


def markdown(res: dict) -> str:
    lines = [f"# Recursive control variate against the plain gradient at equal cost ({res['date']})", "",
             f"{res['machine']}, torch {res['torch']}; texture fit, {res['runs']} runs along one trajectory; control "
             f"variate at {res['spp']} spp (two evaluations an iteration) against the plain gradient at "
             f"{2 * res['spp']} spp.", "",
             "| iteration | Var plain (2S spp) | Var control variate | ratio |", "|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['iteration']} | {r['var_plain_2spp']:.3e} | {r['var_cv']:.3e} | {r['ratio']:.2f} |")
    s = res["seconds_per_estimate"]
    f = res["fit_texture_rmse"]
    lines += ["", f"Seconds per estimate: control variate {s['control_variate']:.3f}, plain {s['plain_2spp']:.3f}.",
              f"`fit` texture RMSE after {res['iterations']} iterations: control variate "
              f"{', '.join(f'{e:.4f}' for e in f['control_variate'])}; plain at twice the spp "
              f"{', '.join(f'{e:.4f}' for e in f['plain_2spp'])}.", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--fit-seeds", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "results"))
    args = ap.parse_args()
    res = run(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_control_variate.json").write_text(json.dumps(res, indent=1))
    (out / "bench_control_variate.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
