"""Seconds per Levenberg-Marquardt iteration at 256x256 with each Jacobian source (procedural satellite,
dense intensity features, invrender backend, 8 spp), the issue's target being <= 0.5 s with the exact one.
Each method first runs one warm-up iteration (BVH build, self-intersection search, allocator warm-up: costs a
tracking user pays once per model), then the timed solve; the median over --repeats timed solves is reported.

    .venv/bin/python benchmarks/bench_lm_iteration.py [--size 256] [--spp 8] [--iters 4]
"""

from __future__ import annotations

import argparse
import statistics
import time

from invrender.backends.invrender_backend import InvrenderBackend
from invrender.render.render import render
from invrender.tasks.demo import perturbed, scenario
from invrender.tasks.pose import estimate_pose, pose_errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--methods", default="autodiff,lstsq,learned")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    sc = scenario("satellite")
    scene = sc.scene(args.size)
    target = render(scene, spp=4 * args.spp, seed=1000)
    for method in args.methods.split(","):
        backend = InvrenderBackend(scene, spp=args.spp, seed=0)
        init = perturbed(sc.truth, 2.0, 0.01, 1)
        t0 = time.perf_counter()
        estimate_pose(backend, "intensity", target, init, jacobian=method, max_iters=1, progress=False)
        warm = time.perf_counter() - t0
        per_iter = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            result = estimate_pose(backend, "intensity", target, init, jacobian=method, max_iters=args.iters,
                                   truth=sc.truth, progress=False)
            per_iter.append((time.perf_counter() - t0) / max(result.iterations, 1))
        e = pose_errors(result.pose, sc.truth)
        print(f"{method:9s} {args.size}x{args.size}: {statistics.median(per_iter):.2f} s per iteration (median of "
              f"{args.repeats}; first call {warm:.2f} s; {result.iterations} iterations, {result.renders} renders), "
              f"final {e['rot_deg']:.3f} deg / {e['trans_m']:.4f} m")


if __name__ == "__main__":
    main()
