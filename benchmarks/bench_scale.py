"""Forward (and forward + backward) time against the face count, side by side with Mitsuba 3.

A smooth icosphere of 20,480 to 1,310,720 faces (subdivisions 5 to 8) before a backdrop that catches its shadow,
point light (models.scenes.sphere_on_backdrop), 16 spp, at 256 and 1024 px. Per size: both renderers' forward
(Mitsuba's `direct`) in alternation, medians after warm-ups (bench_direct._paired_times), and at 256 px their
forward + backward of a translation gradient with visibility terms (Mitsuba's `direct_projective`). The first
render of the largest mesh in a fresh process (mesh built, scene loaded, acceleration structure, compiled loops;
numba's on-disk cache warm, as after an install's first run) and that process's peak memory are measured in
subprocesses: invrender's with its mesh cache (scene/mesh_cache.py) empty, then filled by that first process.
Writes benchmarks/results/bench_scale.json, .md and a log-log plot bench_scale.png.

    .venv/bin/python benchmarks/bench_scale.py [--subdivisions 5,6,7,8] [--sizes 256,1024] [--repeats 3]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_direct import _paired_times, invrender_runner, mitsuba_runner
from invrender.imageio_utils import save_figure
from invrender.models.scenes import sphere_on_backdrop

ROOT = Path(__file__).resolve().parent
FIRST_RENDER = """
import resource, sys, time
t0 = time.perf_counter()
from invrender.models.scenes import sphere_on_backdrop
scene = sphere_on_backdrop({size}, {size}, subdivisions={sub})
if "{who}" == "invrender":
    import invrender as ir, torch
    with torch.no_grad():
        ir.render(scene, spp={spp}, seed=0)
else:
    from invrender.backends.mitsuba import render_mitsuba
    render_mitsuba(scene, spp={spp}, seed=0)
print(time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def first_render(who: str, sub: int, size: int, spp: int, cache: str) -> dict:
    """Seconds from a fresh interpreter's first import to the first image, and its peak RSS (MiB); `cache`: its
    INVRENDER_CACHE folder."""
    code = FIRST_RENDER.format(who=who, sub=sub, size=size, spp=spp)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT,
                         env={**os.environ, "INVRENDER_CACHE": cache})
    seconds, rss = out.stdout.split()[-2:]
    return {"seconds": float(seconds), "peak_rss_mib": float(rss)}


def row(sub: int, size: int, spp: int, repeats: int, backward: bool) -> dict:
    runners = {"invrender": invrender_runner(sphere_on_backdrop(size, size, subdivisions=sub), spp, 1, 0.02),
               "mitsuba": mitsuba_runner(sphere_on_backdrop(size, size, subdivisions=sub), spp, 1, 0.02)}
    faces = 20 * 4 ** sub  # the icosphere's
    f, f_rounds = _paired_times([runners[k][0] for k in runners], repeats)
    out = {"faces": faces, "size": size, "spp": spp, "forward_s": dict(zip(runners, f)),
           "forward_ratio": statistics.median(r[0] / r[1] for r in f_rounds)}
    if backward:
        fb, fb_rounds = _paired_times([runners[k][1] for k in runners], repeats)
        out["forward_backward_s"] = dict(zip(runners, fb))
        out["forward_backward_ratio"] = statistics.median(r[0] / r[1] for r in fb_rounds)
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for size in sorted({r["size"] for r in rows}):
        rs = [r for r in rows if r["size"] == size]
        for who, style in (("invrender", "-o"), ("mitsuba", "--s")):
            ax.plot([r["faces"] for r in rs], [r["forward_s"][who] for r in rs], style, label=f"{who} {size} px")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("faces")
    ax.set_ylabel("forward time (s)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    save_figure(path, fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subdivisions", default="5,6,7,8")
    ap.add_argument("--sizes", default="256,1024")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "results"))
    args = ap.parse_args()
    subs = [int(s) for s in args.subdivisions.split(",")]
    rows = []
    for size in (int(s) for s in args.sizes.split(",")):
        for sub in subs:
            rows.append(row(sub, size, args.spp, args.repeats, backward=size <= 256))
            print(json.dumps(rows[-1]), flush=True)
    with tempfile.TemporaryDirectory() as cache:
        first = {"invrender_cold": first_render("invrender", max(subs), 256, args.spp, cache),
                 "invrender": first_render("invrender", max(subs), 256, args.spp, cache),
                 "mitsuba": first_render("mitsuba", max(subs), 256, args.spp, cache)}
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    date = datetime.date.today().isoformat()
    lines = [f"# Forward time against faces ({date})", "",
             f"{machine}; smooth icosphere before a backdrop, point light, {args.spp} spp; medians of {args.repeats} "
             "in alternation; ratios are medians of the per-pair ratios.", "",
             "| faces | px | invrender forward | Mitsuba `direct` | ratio | invrender fwd+bwd | Mitsuba "
             "`direct_projective` | ratio |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fb = (f"{r['forward_backward_s']['invrender']:.3f} s | {r['forward_backward_s']['mitsuba']:.3f} s | "
              f"{r['forward_backward_ratio']:.2f}x" if "forward_backward_s" in r else " | | ")
        lines.append(f"| {r['faces']:,} | {r['size']} | {r['forward_s']['invrender']:.3f} s | "
                     f"{r['forward_s']['mitsuba']:.3f} s | {r['forward_ratio']:.2f}x | {fb} |")
    lines += ["", f"First render of the {rows[-1]['faces']:,}-face mesh at 256 px in a fresh process (import, mesh, "
              f"scene, acceleration structure, image): invrender {first['invrender']['seconds']:.2f} s with its "
              f"mesh cache filled by an earlier process ({first['invrender_cold']['seconds']:.2f} s with it empty; "
              f"peak {first['invrender']['peak_rss_mib']:.0f} MiB), Mitsuba {first['mitsuba']['seconds']:.2f} s "
              f"(peak {first['mitsuba']['peak_rss_mib']:.0f} MiB): "
              f"{first['invrender']['seconds'] / first['mitsuba']['seconds']:.2f}x.", ""]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_scale.json").write_text(json.dumps({"machine": machine, "date": date, "args": vars(args),
                                                      "rows": rows, "first_render": first}, indent=1))
    (out / "bench_scale.md").write_text("\n".join(lines))
    plot(rows, out / "bench_scale.png")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
