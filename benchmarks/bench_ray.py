"""Ray throughput of a black-box renderer: views per second of Mitsuba 3 as the pose pipeline's backend
(`MitsubaPoseBackend`), rendered in this process and by `RayBackend` with 1 and 2 workers of a local Ray instance
(one CPU and one thread each), on the same batches; with the scaling it implies.

The batch is what the solver asks for: the 12 views of a symmetric pose Jacobian, repeated `--batches` times.
The procedural satellite, 256x256, 16 spp (Mitsuba `direct`). Writes benchmarks/results/bench_ray.json and .md.

    python benchmarks/bench_ray.py --batches 4
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import platform
import time
from pathlib import Path

import torch

import invrender as ir
from invrender.imageio_utils import write_json
from invrender.models import satellite
from invrender.tasks.demo import perturbed
from invrender.tasks.pose_cli import make_backend

ROOT = Path(__file__).resolve().parent


def timed(backend, batches: list[list[ir.Pose]]) -> tuple[float, torch.Tensor]:
    backend.render(batches[0][:1])                                  # warm-up (scene load, JIT)
    start = time.perf_counter()
    images = [backend.render(b) for b in batches]
    return time.perf_counter() - start, torch.cat(images)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--backend", default="mitsuba", choices=("mitsuba", "invrender"))
    p.add_argument("--out", default=str(ROOT / "results"))
    args = p.parse_args()
    import ray

    from invrender.backends.ray_backend import RayBackend

    truth = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1])), torch.tensor([0.0, 0.0, 12.0]))
    f = 2.2 * args.size
    scene = ir.Scene([ir.Object(satellite(0), ir.Diffuse(0.7), truth)], [ir.DirectionalLight([-0.4, 0.5, 1.0], 3.0)],
                     ir.Camera(f, f, args.size / 2, args.size / 2, args.size, args.size))
    batches = [[perturbed(truth, 0.5, 0.002, 12 * b + k) for k in range(12)] for b in range(args.batches)]
    views = 12 * args.batches
    torch.set_num_threads(1)
    factory = functools.partial(make_backend, args.backend, scene, args.spp, 0)
    local_s, local_images = timed(factory(), batches)
    rows = [{"runner": "in process, 1 thread", "seconds": local_s, "views_per_s": views / local_s, "max_abs_diff": 0.0}]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    for workers in (1, 2):
        backend = RayBackend(factory, workers=workers, threads=1, address=None)
        s, images = timed(backend, batches)
        rows.append({"runner": f"Ray, {workers} worker{'s' if workers > 1 else ''}", "seconds": s,
                     "views_per_s": views / s, "max_abs_diff": float((images - local_images).abs().max())})
        backend.close()
    ray.shutdown()
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "machine": f"{platform.node()} {platform.machine()}", "torch": torch.__version__,
            "ray": ray.__version__, "settings": vars(args), "views": views}
    write_json(Path(args.out) / "bench_ray.json", {"meta": meta, "rows": rows})
    lines = [f"# Ray throughput ({meta['date']}, {meta['machine']}, ray {meta['ray']})", "",
             f"Settings: {json.dumps(meta['settings'])}; {views} views in batches of 12.", "",
             "| runner | seconds | views / s | speed-up | max abs difference to in-process |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['runner']} | {r['seconds']:.2f} | {r['views_per_s']:.2f} | "
                     f"{r['views_per_s'] / rows[0]['views_per_s']:.2f}x | {r['max_abs_diff']:.2e} |")
    text = "\n".join(lines) + "\n"
    (Path(args.out) / "bench_ray.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
