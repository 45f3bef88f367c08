"""Boundary terms of dR/dtheta by edge sampling (Li, Aittala, Durand, Lehtinen 2018).

The image integral I_p = int_pixel L(x) dx has discontinuities along curves in the image plane; moving with
the parameters they contribute  int_curves w(x) (L- - L+) v_n dl  to d(sum_p w_p I_p)/dtheta, where w = dLoss/dI,
v_n the normal velocity of the curve and L-/L+ the radiance on either side (+ along the curve normal n).

Two families of curves are sampled (primary_edges.py, shadow_edges.py), each by a Monte Carlo estimator over
points of the curve spread by stratified arc-length sampling (edges.py):
- primary: projected mesh edges (silhouettes, open-mesh boundaries, creases of flat-shaded faces) and the curves
  where interpenetrating parts cross (intersections.py). The curve point is x = P0 + a (P1 - P0) with P0, P1 the
  projected (near-clipped) end points;
- shadow: shadows cast by the silhouette edges of every point / directional light: a point q on such an edge
  casts the ray light -> q onto a receiver y, seen at x = pi(y), with the Jacobian |dx/da| converting edge length
  to image-plane length.
Both give a scalar whose gradient is the boundary term: sum stopgrad(w . dL / pdf) (n . x(theta)). The jumps dL are
evaluated exactly on the curve (which face each side shows; whether the light reaches past the edge), so hidden or
inactive edges give dL = 0 by themselves.
"""

from __future__ import annotations

import torch

from .edges import EdgeSamples
from .pixel_borders import pixel_border_samples
from .primary_edges import primary_boundary
from .shadow_edges import shadow_boundary
from .world import World


def boundary_loss(world: World, job, grad_img: torch.Tensor) -> torch.Tensor:
    """Scalar whose gradient w.r.t. the world's parameters is the boundary term of sum(grad_img * image)."""
    g = grad_img.reshape(-1, 3)
    total = torch.zeros(())
    for S in all_samples(world, job):
        pix, inside = S.pixels(world)
        w = (g[pix] * S.coef).sum(-1) * inside
        total = total + (w.detach() * S.normal_motion()).sum()
    return total


def border_density(job) -> int:
    """Samples per unit pixel-border segment of the pixel-border term: one per 32 pixel samples, at least 1 (on
    the sphere and satellite scenes at 16 spp, 1 to 8 per segment give the same standard error of a pose
    gradient: the border term's variance is not the estimate's)."""
    return max(1, -(-job.spp // 32))


def all_samples(world: World, job) -> list[EdgeSamples]:
    """Every boundary estimator's samples: primary edges, then the shadow edges of each point/directional light."""
    M = job.boundary_samples if job.boundary_samples is not None else 4 * job.spp * (world.H + world.W)
    if M == 0:
        return []
    out = primary_boundary(world, job, M) + pixel_border_samples(world, job, border_density(job))
    for l_idx, (kind, _, _) in enumerate(world.lights):
        if kind in ("point", "directional"):
            out += shadow_boundary(world, job, M, l_idx)
    return out
