"""The exact feature Jacobian (render_derivatives, boundary terms included) against central differences of the
same renders, per pose axis: norm ratio |J_exact[:, k]| / |J_fd[:, k]| and cosine, on a pose near the truth.
Both should be 1 for a correct renderer; it tracks the boundary-term accuracy on real CAD models.

    .venv/bin/python benchmarks/bench_jacobian.py [--scenario iss] [--level 1] [--spp 8] [--boundary-samples N]

Scenarios as in bench_pose.py (the ISS and Itokawa read ../shared/data and are skipped where it is absent).
"""

from __future__ import annotations

import argparse
import math

import torch

import invrender as ir
from bench_pose import DATA, SETUPS, centred, random_truth, scene_for
from invrender.backends.invrender_backend import InvrenderBackend
from invrender.features import make_features
from invrender.jacobian import CentralDifferenceJacobian
from invrender.jacobian.autodiff import AutodiffJacobian
from invrender.optim import RenderedProblem, pose_manifold
from invrender.tasks.pose import pixel_steps

AXES = ("rx", "ry", "rz", "tx", "ty", "tz")


def jacobian_columns(scenario: str = "iss", size: int = 256, level: int = 1, spp: int = 8,
                     boundary_samples: int | None = None, seed: int = 0, step_px: float = 1.0,
                     render_seeds: int = 1) -> dict | None:
    """Exact (autodiff) against central-difference feature Jacobian on `scenario`'s seed-`seed` pose scene.

    size: image side (px); level: feature pyramid level; spp: samples per pixel of the renders; step_px: the
    central differences' step, in pixels of image motion at that level; render_seeds: both Jacobians are the
    mean over this many render seeds (each central difference with one seed on both sides): a shorter step's
    FD needs more of them (its noise grows as 1 / step).
    Returns {"axes": AXES, "norm_ratio": [6], "cosine": [6], "angle_deg": [6]} per pose axis (rotation axes in
    rad, translation axes in m, columns of J [features, 6]); None when the scenario's data file is absent.
    """
    setup = SETUPS[scenario]
    if setup.needs and not (DATA / setup.needs).is_file():
        return None
    mesh = centred(setup.load())
    truth = random_truth(setup, torch.Generator().manual_seed(seed))
    scene = scene_for(mesh, setup, size, truth)
    features = make_features("intensity", level=level, blur_sigma=2.0)
    with torch.no_grad():
        features.set_reference(ir.render(scene, spp=4 * spp, seed=99))
    x = truth.retract(torch.tensor([0.002, -0.001, 0.001, 0.05, -0.03, 0.1]) * setup.distance / 190.0)
    J_fd, J_ad = 0.0, 0.0
    for render_seed in range(render_seeds):
        backend = InvrenderBackend(scene, spp=spp, seed=render_seed)
        problem = RenderedProblem(backend.render, features, pose_manifold())
        f0 = problem.features_at(x, torch.zeros(1, 6))[0]
        steps = pixel_steps(x, backend.camera, mesh.vertices.double(), step_px) * 2 ** level
        J_fd = J_fd + CentralDifferenceJacobian(steps)(problem, x, f0).J.double() / render_seeds
        J_ad = J_ad + AutodiffJacobian(scene, features, 0, spp, render_seed,
                                       boundary_samples=boundary_samples)(problem, x, f0).J.double() / render_seeds
    ratios, cosines = [], []
    for k in range(len(AXES)):
        a, c = J_ad[:, k], J_fd[:, k]
        cosines.append(float(a @ c / (a.norm() * c.norm()).clamp_min(1e-300)))
        ratios.append(float(a.norm() / c.norm().clamp_min(1e-300)))
    angles = [math.degrees(math.acos(max(-1.0, min(1.0, c)))) for c in cosines]
    return {"axes": list(AXES), "norm_ratio": ratios, "cosine": cosines, "angle_deg": angles}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="iss", choices=sorted(SETUPS))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--level", type=int, default=1, help="feature pyramid level")
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--boundary-samples", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step-px", type=float, default=1.0, help="FD step: image motion (pixels at --level)")
    ap.add_argument("--render-seeds", type=int, default=1, help="render seeds both Jacobians are averaged over")
    args = ap.parse_args()
    res = jacobian_columns(args.scenario, args.size, args.level, args.spp, args.boundary_samples, args.seed,
                           args.step_px, args.render_seeds)
    if res is None:
        print(f"{args.scenario}: skipped, {DATA / SETUPS[args.scenario].needs} is absent")
        return
    print(f"{args.scenario}, {args.size}x{args.size}, level {args.level}, {args.spp} spp, {args.render_seeds} render "
          f"seeds: exact vs central differences over {args.step_px:g} px")
    for axis, ratio, cos, angle in zip(res["axes"], res["norm_ratio"], res["cosine"], res["angle_deg"]):
        print(f"  {axis}: norm ratio {ratio:.3f}  cosine {cos:.3f}  (angle {angle:.0f} deg)")


if __name__ == "__main__":
    main()
