"""`invrender demo`: pose estimation end to end on the project's own procedural models, every Jacobian source
side by side.

For each scenario (a satellite at 12 m, an asteroid at 1.5 km, both lit by the sun) a target image is rendered
at a hidden pose with more samples and another seed than the solver's renders (so it is a different noisy
observation of the scene), the start is the hidden pose turned by `--rot-deg` degrees about a random axis and
moved by `--trans-frac` of the range in a random direction, and Levenberg-Marquardt runs from it with each
Jacobian source: "lstsq" (least squares over 6 perturbed renders), "learned" (the online regressor), "autodiff"
(exact render derivatives, when this build has them) and "central" (12 renders). A table on the terminal and the
report folder (--out) show iterations, renders, final rotation / translation errors and wall time:

    OUT/<scenario>/<method>/{result.json, target.png, initial.png, final.png, difference.png, convergence.png}
    OUT/summary.json, OUT/summary.png
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from ..backends.invrender_backend import InvrenderBackend
from ..imageio_utils import save_figure
from ..models import asteroid, satellite
from ..render.render import render
from ..scene.camera import Camera
from ..scene.light import DirectionalLight
from ..scene.material import Diffuse
from ..scene.mesh import Mesh
from ..scene.pose import Pose, Rotation
from ..scene.scene import Object, Scene
from .pose import estimate_pose, pose_errors, render_pose
from .pose_cli import write_json, write_report

SCENARIOS = ("satellite", "asteroid")
METHODS = ("lstsq", "learned", "autodiff", "central")


@dataclass(frozen=True)
class Scenario:
    """A mesh at a hidden pose in front of a camera (identity extrinsics: poses are object-to-camera)."""

    name: str
    mesh: Mesh
    truth: Pose
    fov_deg: float
    albedo: float
    sun: tuple[float, float, float]       # direction the sunlight travels (camera frame)
    irradiance: float

    def scene(self, size: int) -> Scene:
        f = 0.5 * size / math.tan(math.radians(self.fov_deg) / 2)
        camera = Camera(f, f, size / 2, size / 2, size, size)
        return Scene([Object(self.mesh, Diffuse(self.albedo), self.truth)],
                     [DirectionalLight(self.sun, self.irradiance)], camera)


def scenario(name: str) -> Scenario:
    """"satellite": the procedural satellite (about 3.8 m) at 12 m, 24° fov; "asteroid": a 250 m procedural
    asteroid at 1.5 km, 24° fov. Both are lit by a sun from the upper left behind the camera."""
    if name == "satellite":
        return Scenario(name, satellite(0), Pose(Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1])),
                                                 torch.tensor([0.1, -0.05, 12.0])), 24.0, 0.7, (0.4, 0.5, 1.0), 3.0)
    if name == "asteroid":
        return Scenario(name, asteroid(seed=3, subdivisions=4), Pose(
            Rotation.from_axis_angle(torch.tensor([0.6, 0.2, -0.3])), torch.tensor([10.0, -5.0, 1500.0])),
            24.0, 0.25, (0.6, 0.3, 0.75), 8.0)
    raise ValueError(f"scenarios: expected names from {SCENARIOS}, got {name!r}")


def perturbed(truth: Pose, rot_deg: float, trans_frac: float, seed: int) -> Pose:
    """truth ⊕ (θ a, ε |t| b): turned by rot_deg about a random axis a, moved by trans_frac of the range |t|
    in a random direction b (both drawn from `seed`)."""
    g = torch.Generator().manual_seed(seed)
    a, b = torch.randn(3, generator=g, dtype=torch.float64), torch.randn(3, generator=g, dtype=torch.float64)
    d = float(truth.translation.double().norm())
    delta = torch.cat([a / a.norm() * math.radians(rot_deg), b / b.norm() * trans_frac * d])
    return truth.retract(delta.to(truth.translation.dtype))


def run_case(sc: Scenario, method: str, size: int, spp: int, max_iters: int, pyramid: tuple[int, ...],
             rot_deg: float, trans_frac: float, out: Path, seed: int = 1) -> dict:
    """One solve of one scenario with one Jacobian source; writes its report folder, returns its summary row."""
    scene = sc.scene(size)
    target = render(scene, spp=4 * spp, seed=1000 + seed)
    backend = InvrenderBackend(scene, spp=spp, seed=0)
    init = perturbed(sc.truth, rot_deg, trans_frac, seed)
    start = time.perf_counter()
    result = estimate_pose(backend, "intensity", target, init, jacobian=method, max_iters=max_iters,
                           pyramid=pyramid, truth=sc.truth, progress=False)
    seconds = time.perf_counter() - start
    e0, e = pose_errors(init, sc.truth), pose_errors(result.pose, sc.truth)
    row = {"scenario": sc.name, "method": method, "iterations": result.iterations, "renders": result.renders,
           "perturbed_renders": result.perturbed_renders, "converged": result.converged,
           "stopped": stop_reason(result.message),
           "initial_rot_deg": e0["rot_deg"], "initial_trans_m": e0["trans_m"],
           "rot_deg": e["rot_deg"], "trans_m": e["trans_m"],
           "trans_percent": 100 * e["trans_m"] / float(sc.truth.translation.norm()), "seconds": seconds}
    write_report(out / sc.name / method, result, target, render_pose(backend, init),
                 render_pose(backend, result.pose), title=f"{sc.name}, {method} Jacobian",
                 extra={"truth": sc.truth.to_json(), "init": init.to_json(), "summary": row})
    return row


def stop_reason(message: str) -> str:
    """The solver's stop message in a word or two: "step < eps" and "noise floor" (converged), "max iters" (the
    budget ran out: a learned Jacobian's solve can end so at its noise floor, which only a measured Jacobian may
    declare), "diverged"."""
    if message.startswith("converged at the noise floor"):
        return "noise floor"
    if message.startswith("converged"):
        return "step < eps"
    if message.startswith("reached max_iters"):
        return "max iters"
    return "diverged" if message.startswith("diverged") else message[:20]


def format_table(rows: list[dict]) -> str:
    """The summary rows as an aligned text table."""
    head = f"{'scenario':<10} {'method':<9} {'iters':>5} {'renders':>7} {'perturbed':>9} {'rot err °':>10} " \
           f"{'trans err':>12} {'(% range)':>9} {'time s':>7}  stopped"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['scenario']:<10} {r['method']:<9} {r['iterations']:>5} {r['renders']:>7} "
                     f"{r['perturbed_renders']:>9} {r['rot_deg']:>10.3f} {r['trans_m']:>12.4f} "
                     f"{r['trans_percent']:>9.3f} {r['seconds']:>7.1f}  {r['stopped']}")
    return "\n".join(lines)


def plot_summary(path: Path, rows: list[dict]) -> Path:
    """summary.png: final rotation error, translation error (% of range), renders and wall time per method,
    one group of bars per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    panels = (("rot_deg", "rotation error (deg)", True), ("trans_percent", "translation error (% of range)", True),
              ("renders", "renders", False), ("seconds", "wall time (s)", False))
    fig, axes = plt.subplots(1, len(panels), figsize=(16, 3.8))
    width = 0.8 / max(len(methods), 1)
    for ax, (key, label, log) in zip(axes, panels):
        for j, m in enumerate(methods):
            vals = [next((r[key] for r in rows if r["scenario"] == s and r["method"] == m), float("nan"))
                    for s in scenarios]
            ax.bar([i + (j - (len(methods) - 1) / 2) * width for i in range(len(scenarios))], vals, width, label=m)
        ax.set_xticks(range(len(scenarios)), scenarios)
        ax.set_title(label)
        if log:
            ax.set_yscale("log")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    return save_figure(path, fig)


def add_demo_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of `invrender demo`."""
    parser.add_argument("--out", default="out/demo", help="report folder (default out/demo)")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated, from {SCENARIOS}")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"Jacobian sources, from {METHODS}")
    parser.add_argument("--size", type=int, default=96, help="image width and height in pixels")
    parser.add_argument("--spp", type=int, default=16, help="samples per pixel of the solver's renders")
    parser.add_argument("--max-iters", type=int, default=10, help="LM trial steps per pyramid level")
    parser.add_argument("--rot-deg", type=float, default=3.5, help="initial rotation error (degrees)")
    parser.add_argument("--trans-frac", type=float, default=0.02, help="initial translation error (fraction of range)")
    parser.add_argument("--quick", action="store_true", help="a tiny run for tests: 48x48, 4 spp, 3 iterations")
    return parser


def run_demo(args: argparse.Namespace) -> int:
    """Run every (scenario, method) pair, print the table, write the report folder; returns 0."""
    scenarios = [s.strip() for s in str(args.scenarios).split(",") if s.strip()]
    methods = [m.strip() for m in str(args.methods).split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ValueError(f"methods: expected names from {METHODS}, got {args.methods!r}")
    cases = [scenario(s) for s in scenarios]
    size, spp, max_iters = (48, 4, 3) if args.quick else (args.size, args.spp, args.max_iters)
    if size < 16 or spp < 1 or max_iters < 0:
        raise ValueError(f"size, spp, max_iters: expected >= 16, >= 1, >= 0, got {size}, {spp}, {max_iters}")
    out = Path(args.out)
    rows = []
    for sc in cases:
        for m in methods:
            rows.append(run_case(sc, m, size, spp, max_iters, (0,), args.rot_deg, args.trans_frac, out))
            print(f"  {sc.name:<10} {m:<9} rot {rows[-1]['rot_deg']:.3f}°  trans {rows[-1]['trans_m']:.4f}  "
                  f"({rows[-1]['seconds']:.1f} s)", flush=True)
    table = format_table(rows)
    print(table)
    settings = {"size": size, "spp": spp, "max_iters": max_iters, "rot_deg": args.rot_deg,
                "trans_frac": args.trans_frac, "features": "intensity"}
    write_json(out / "summary.json", {"settings": settings, "rows": rows})
    plot_summary(out / "summary.png", rows)
    print(f"report: {out}/<scenario>/<method>/, {out}/summary.json, {out}/summary.png")
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m invrender.tasks.demo [--quick] [--out DIR]`."""
    return run_demo(add_demo_arguments(argparse.ArgumentParser(prog="invrender demo")).parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
