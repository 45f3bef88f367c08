"""Pose-estimation benchmark: success rate, iterations, renders, final errors and time per iteration of each
Jacobian source, over random starts, against targets rendered by Mitsuba 3.

Each trial: the target is a Mitsuba 3 render (direct integrator) of the hidden pose, encoded as an 8-bit sRGB
PNG with Gaussian sensor noise (σ = 2/255 in sRGB), written and read back (so it carries the quantisation of a
real camera file); the solver (invrender's renderer, intensity features, Levenberg-Marquardt, pyramid levels
1 then 0) starts from the hidden pose turned by up to --max-rot-deg about a random axis and moved by up to the
scenario's translation error in a random direction. Variants: "nominal" (the solver's scene equals Mitsuba's),
"sun20" (the solver's sun direction is 20° off) and "albedo30" (the solver's albedo is 30 % off).
Success: final errors within the scenario's thresholds (ISS 0.12 m and 0.12°, Itokawa 2.38 m and 2.11°, the
results of Bhaskara et al. 2022; Bennu as Itokawa, at the same range; the CubeSat at 3 m, where its 1.2 m fill
about as much of the view as the ISS at 190 m, and the procedural satellite at 12 m: 0.02 m and 0.12°).
With --estimate-light the solver fits the sun's direction and an exposure with the pose. Writes
benchmarks/results/NAME.json and NAME.md (--name, default bench_pose).

    python benchmarks/bench_pose.py --trials 3 --scenarios iss,itokawa,cubesat,bennu,satellite,asteroid
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

import invrender as ir
from invrender.backends import render_mitsuba
from invrender.backends.invrender_backend import InvrenderBackend
from invrender.imageio_utils import linear_to_srgb, read_image, srgb_to_linear, write_png
from invrender.models import asteroid, satellite
from invrender.scene.pose import so3_exp
from invrender.tasks.pose import estimate_pose, pose_errors

ROOT = Path(__file__).resolve().parent
DATA = ROOT.parent.parent / "shared" / "data"
VARIANTS = ("nominal", "sun20", "albedo30")


@dataclass(frozen=True)
class Setup:
    """A benchmark scenario: mesh loader, range (m), vertical fov (deg), max initial translation error (m),
    success thresholds (m, deg), albedo and sun direction (camera frame, the direction the light travels)."""

    name: str
    load: object
    distance: float
    fov_deg: float
    max_trans: float
    tol_m: float
    tol_deg: float
    albedo: float = 0.6
    sun: tuple = (0.5, 0.4, 0.75)
    irradiance: float = 4.0
    needs: str | None = None


SETUPS = {
    "iss": Setup("iss", lambda: ir.load_mesh(DATA / "spacecraft" / "iss.glb"), 190.0, 30.0, 5.0, 0.12, 0.12,
                 needs="spacecraft/iss.glb"),
    "itokawa": Setup("itokawa", lambda: ir.load_mesh(DATA / "asteroids" / "itokawa_32.obj", scale=1000.0), 1500.0,
                     30.0, 5.0, 2.38, 2.11, albedo=0.3, irradiance=8.0, needs="asteroids/itokawa_32.obj"),
    "cubesat": Setup("cubesat", lambda: ir.load_mesh(DATA / "spacecraft" / "cubesat.glb"), 3.0, 30.0, 0.1, 0.02,
                     0.12, needs="spacecraft/cubesat.glb"),
    "bennu": Setup("bennu", lambda: ir.load_mesh(DATA / "asteroids" / "bennu.obj", scale=1000.0), 1500.0, 30.0, 5.0,
                   2.38, 2.11, albedo=0.3, irradiance=8.0, needs="asteroids/bennu.obj"),
    "satellite": Setup("satellite", lambda: satellite(0), 12.0, 24.0, 0.25, 0.02, 0.12),
    "asteroid": Setup("asteroid", lambda: asteroid(seed=3), 1500.0, 24.0, 5.0, 2.38, 2.11, albedo=0.3,
                      irradiance=8.0),
}


def centred(mesh: ir.Mesh) -> ir.Mesh:
    """The mesh with its bounding-box centre at the origin (the pose then rotates it about its centre)."""
    V = mesh.vertices
    c = 0.5 * (V.amin(0) + V.amax(0))
    return ir.Mesh(V - c, mesh.faces, mesh.uv, mesh.normals, shading=mesh.shading)


def scene_for(mesh, setup: Setup, size: int, pose: ir.Pose, variant: str = "nominal") -> ir.Scene:
    f = 0.5 * size / math.tan(math.radians(setup.fov_deg) / 2)
    camera = ir.Camera(f, f, size / 2, size / 2, size, size)
    sun = torch.tensor(setup.sun)
    albedo = setup.albedo
    if variant == "sun20":
        axis = torch.linalg.cross(sun, torch.tensor([0.0, 1.0, 0.0]))
        sun = so3_exp(axis / axis.norm() * math.radians(20)) @ sun
    elif variant == "albedo30":
        albedo *= 1.3
    return ir.Scene([ir.Object(mesh, ir.Diffuse(albedo), pose)], [ir.DirectionalLight(sun, setup.irradiance)], camera)


def camera_file(linear: torch.Tensor, path: Path, rng: torch.Generator, sigma_dn: float = 2.0) -> torch.Tensor:
    """The 8-bit sRGB PNG a camera would give of `linear` [H, W, 3] with Gaussian noise of sigma_dn levels,
    written to `path` and read back as linear radiance."""
    noisy = (linear_to_srgb(linear) + sigma_dn / 255.0 * torch.randn(linear.shape, generator=rng)).clamp(0, 1)
    write_png(path, srgb_to_linear(noisy))
    return read_image(path)


def random_truth(setup: Setup, rng: torch.Generator) -> ir.Pose:
    w = torch.randn(3, generator=rng)
    w = w / w.norm() * math.pi * float(torch.rand(1, generator=rng))
    return ir.Pose(ir.Rotation.from_axis_angle(w), torch.tensor([0.0, 0.0, setup.distance]))


def random_start(truth: ir.Pose, setup: Setup, max_rot_deg: float, rng: torch.Generator) -> ir.Pose:
    a, b = torch.randn(3, generator=rng), torch.randn(3, generator=rng)
    s_r, s_t = (0.5 + 0.5 * float(torch.rand(1, generator=rng)) for _ in range(2))
    delta = torch.cat([a / a.norm() * math.radians(max_rot_deg) * s_r, b / b.norm() * setup.max_trans * s_t])
    return truth.retract(delta)


def run(args: argparse.Namespace) -> dict:
    rng = torch.Generator().manual_seed(args.seed)
    rows, skipped = [], []
    with tempfile.TemporaryDirectory(prefix="bench_pose_") as tmp:
        for name in args.scenarios.split(","):
            setup = SETUPS[name]
            if setup.needs and not (DATA / setup.needs).is_file():
                msg = f"{name}: skipped, {DATA / setup.needs} is absent (the shared data folder is not here)"
                print(msg)
                skipped.append(msg)
                continue
            mesh = centred(setup.load())
            for trial in range(args.trials):
                truth = random_truth(setup, rng)
                init = random_start(truth, setup, args.max_rot_deg, rng)
                clean = render_mitsuba(scene_for(mesh, setup, args.size, truth), spp=args.target_spp, seed=trial)
                target = camera_file(clean, Path(tmp) / f"{name}_{trial}.png", rng)
                for variant in args.variants.split(","):
                    backend = InvrenderBackend(scene_for(mesh, setup, args.size, truth, variant), spp=args.spp)
                    for method in args.methods.split(","):
                        try:
                            res = estimate_pose(backend, args.features, target, init, jacobian=method,
                                                max_iters=args.max_iters, total_iters=args.total_iters,
                                                design=args.design, pyramid=(1, 0), truth=truth,
                                                progress=False,
                                                feature_options={"normalize": True} if args.normalize else None,
                                                estimate_light=args.estimate_light,
                                                truth_sun=torch.tensor(setup.sun) / torch.tensor(setup.sun).norm())
                        except ValueError as exc:                 # e.g. a start out of view
                            print(f"{name} trial {trial} {variant} {method}: {exc}")
                            continue
                        e0, e = pose_errors(init, truth), pose_errors(res.pose, truth)
                        row = {"scenario": name, "trial": trial, "variant": variant, "method": method,
                               "iterations": res.iterations, "renders": res.renders,
                               "perturbed_renders": res.perturbed_renders, "seconds": res.seconds,
                               "converged": res.converged, "init_rot_deg": e0["rot_deg"],
                               "init_trans_m": e0["trans_m"], "rot_deg": e["rot_deg"], "trans_m": e["trans_m"],
                               "sun_deg": res.history[-1].get("sun_deg"),
                               "success": e["rot_deg"] <= setup.tol_deg and e["trans_m"] <= setup.tol_m}
                        rows.append(row)
                        print(f"{name:<9} #{trial} {variant:<8} {method:<8} {res.iterations:>3} it "
                              f"{res.renders:>4} renders  rot {e0['rot_deg']:.2f}->{e['rot_deg']:.3f}°  "
                              f"trans {e0['trans_m']:.3f}->{e['trans_m']:.4f}  {res.seconds:.1f} s", flush=True)
    return {"rows": rows, "skipped": skipped}


def summarise(rows: list[dict]) -> list[dict]:
    """Per (scenario, variant, method): success rate, medians of iterations, renders (all, and the perturbed views
    of the Jacobian estimates alone), errors, s/iteration."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["variant"], r["method"]), []).append(r)
    med = statistics.median
    return [{"scenario": s, "variant": v, "method": m, "trials": len(g),
             "success_rate": sum(r["success"] for r in g) / len(g),
             "iterations": med(r["iterations"] for r in g), "renders": med(r["renders"] for r in g),
             "perturbed_renders": med(r["perturbed_renders"] for r in g),
             "trans_m": med(r["trans_m"] for r in g), "rot_deg": med(r["rot_deg"] for r in g),
             "s_per_iter": sum(r["seconds"] for r in g) / max(1, sum(r["iterations"] for r in g)),
             "sun_deg": med(r["sun_deg"] for r in g) if all(r.get("sun_deg") is not None for r in g) else None}
            for (s, v, m), g in groups.items()]


def markdown(summary: list[dict], meta: dict) -> str:
    lines = [f"# Pose benchmark ({meta['date']}, {meta['machine']})", "",
             f"Settings: {json.dumps(meta['settings'])}", "",
             "Medians over trials; success = final errors within the scenario's thresholds.", "",
             "| scenario | variant | method | trials | success | iterations | renders | perturbed renders "
             "| trans err (m) | rot err (°) | sun err (°) | s / iter |", "|" + "---|" * 12]
    for r in summary:
        lines.append(f"| {r['scenario']} | {r['variant']} | {r['method']} | {r['trials']} | "
                     f"{100 * r['success_rate']:.0f} % | {r['iterations']:g} | {r['renders']:g} | "
                     f"{r['perturbed_renders']:g} | "
                     f"{r['trans_m']:.4f} | {r['rot_deg']:.4f} | "
                     f"{'n/a' if r.get('sun_deg') is None else format(r['sun_deg'], '.2f')} | {r['s_per_iter']:.2f} |")
    lines += [""] + [f"- {m}" for m in meta["skipped"]]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--scenarios", default="iss,itokawa,cubesat,bennu,satellite,asteroid")
    p.add_argument("--methods", default="lstsq,learned,central")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--spp", type=int, default=8, help="samples per pixel of the solver's renders")
    p.add_argument("--target-spp", type=int, default=64, help="samples per pixel of Mitsuba's targets")
    p.add_argument("--max-iters", type=int, default=10, help="LM steps per pyramid level at most")
    p.add_argument("--total-iters", type=int, default=10, help="LM steps over both pyramid levels at most")
    p.add_argument("--design", default="symmetric", help="perturbation design of lstsq / learned")
    p.add_argument("--max-rot-deg", type=float, default=4.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--features", default="intensity", help="dense feature kind (intensity, rgb, gradient, ...)")
    p.add_argument("--normalize", action="store_true",
                   help="standardise each feature vector (f - mean) / std: invariant to a global gain and offset")
    p.add_argument("--estimate-light", action="store_true",
                   help="solve for the sun direction and an exposure with the pose (estimate_light)")
    p.add_argument("--name", default="bench_pose", help="the results' file name (NAME.json, NAME.md)")
    p.add_argument("--out", default=str(ROOT / "results"))
    args = p.parse_args()
    bad = [s for s in args.scenarios.split(",") if s not in SETUPS]
    if bad:
        p.error(f"--scenarios: unknown {bad}; expected names from {sorted(SETUPS)}")
    start = time.perf_counter()
    result = run(args)
    summary = summarise(result["rows"])
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "machine": f"{platform.node()} {platform.machine()} {platform.processor() or ''} "
                       f"torch {torch.__version__}, {torch.get_num_threads()} threads".strip(),
            "settings": {k: v for k, v in vars(args).items() if k != "out"},
            "wall_seconds": time.perf_counter() - start, "skipped": result["skipped"]}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.name}.json").write_text(json.dumps({**meta, "summary": summary, "trials": result["rows"]},
                                                    indent=2) + "\n")
    (out / f"{args.name}.md").write_text(markdown(summary, meta))
    print(markdown(summary, meta))


if __name__ == "__main__":
    main()
