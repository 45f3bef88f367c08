"""Peak memory of a large forward + backward: 1024x1024 at 64 spp (67M samples) on the benchmark sphere scene,
translation gradient with boundary terms. The forward keeps no graph; the backward replays chunk by chunk.

    .venv/bin/python benchmarks/bench_memory.py [--size 1024] [--spp 64]

Prints the peak resident set size (MiB) and the wall time; the issue's bound is 4 GiB.
"""

from __future__ import annotations

import argparse
import resource
import time

import invrender as ir
from invrender.models.scenes import sphere_on_backdrop


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--spp", type=int, default=64)
    args = ap.parse_args()
    scene = sphere_on_backdrop(args.size, args.size)
    t = scene.objects[0].pose.translation
    t.requires_grad_(True)
    t0 = time.perf_counter()
    ir.render(scene, spp=args.spp, seed=0).sum().backward()
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{args.size}x{args.size}, {args.spp} spp, forward + backward: {seconds:.1f} s, peak RSS {peak:.0f} MiB, "
          f"grad {t.grad.tolist()}")


if __name__ == "__main__":
    main()
