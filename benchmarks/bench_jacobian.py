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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="iss", choices=sorted(SETUPS))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--level", type=int, default=1, help="feature pyramid level")
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--boundary-samples", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    setup = SETUPS[args.scenario]
    if setup.needs and not (DATA / setup.needs).is_file():
        print(f"{args.scenario}: skipped, {DATA / setup.needs} is absent")
        return
    mesh = centred(setup.load())
    truth = random_truth(setup, torch.Generator().manual_seed(args.seed))
    backend = InvrenderBackend(scene_for(mesh, setup, args.size, truth), spp=args.spp)
    features = make_features("intensity", level=args.level, blur_sigma=2.0)
    with torch.no_grad():
        features.set_reference(ir.render(backend.scene, spp=4 * args.spp, seed=99))
    problem = RenderedProblem(backend.render, features, pose_manifold())
    x = truth.retract(torch.tensor([0.002, -0.001, 0.001, 0.05, -0.03, 0.1]) * setup.distance / 190.0)
    f0 = problem.features_at(x, torch.zeros(1, 6))[0]
    steps = pixel_steps(x, backend.camera, mesh.vertices.double(), 1.0) * 2 ** args.level
    J_fd = CentralDifferenceJacobian(steps)(problem, x, f0).J.double()
    J_ad = AutodiffJacobian(backend.scene, features, 0, args.spp, 0,
                            boundary_samples=args.boundary_samples)(problem, x, f0).J.double()
    print(f"{args.scenario}, {args.size}x{args.size}, level {args.level}, {args.spp} spp: exact vs central differences")
    for k, axis in enumerate(AXES):
        a, c = J_ad[:, k], J_fd[:, k]
        cos = float(a @ c / (a.norm() * c.norm()).clamp_min(1e-300))
        print(f"  {axis}: norm ratio {float(a.norm() / c.norm().clamp_min(1e-300)):.3f}  cosine {cos:.3f}  "
              f"(angle {math.degrees(math.acos(max(-1.0, min(1.0, cos)))):.0f} deg)")


if __name__ == "__main__":
    main()
