"""Boundary terms of dR/dtheta by edge sampling (Li, Aittala, Durand, Lehtinen 2018), in the material form.

The interior term follows each sample's surface point (render/interaction.py), so a curve of the image carries a
term only where it moves relative to the surfaces on its sides: for a curve C between regions A and B (n out of A),
int_C w [f_A (v_C - v_A) - f_B (v_C - v_B)] . n dl in d(sum_p w_p I_p)/dtheta, w = dLoss/dI. Five families
of curves are sampled, each by a Monte Carlo estimator over points spread by stratified arc-length sampling
(edges.py):
- occluding contours (primary_edges.py): projected silhouettes, open boundaries and non-manifold edges, against
  the surface seen past them;
- shadows (shadow_edges.py): shadows cast by the silhouette edges of every point / directional light (an area
  light's soft shadows: those of point lights at stratified points of it, `area_shadow_boundary`), moving
  over their receivers; a point q on such an edge casts the ray light -> q onto a receiver y, seen at x = pi(y),
  with the Jacobian |dx/da| converting edge length to image-plane length;
- pixel borders (pixel_borders.py): the box filter's borders, which the attached surface points cross;
- shading horizons (shading_horizons.py): the curves inside smooth-shaded faces where the view crosses the
  shading normal's horizon, which move over the surface with the camera;
- sky contours (secondary_edges.py): the contours seen from the camera rays' hits, past which the sky shows (the
  environment's visibility; the path tracer carries them, and all other light past contours, at every vertex).
Each gives a scalar whose gradient is the boundary term: sum stopgrad(w . coef) (n . dx(theta)), dx the curve
point relative to the attached surface point seen there.
"""

from __future__ import annotations

import torch

from ..world import World
from .edges import EdgeSamples
from .pixel_borders import pixel_border_samples
from .primary_edges import primary_boundary
from .secondary_edges import sky_contour_loss
from .shading_horizons import horizon_samples
from .shadow_edges import area_shadow_boundary, shadow_boundary


def boundary_loss(world: World, job, grad_img: torch.Tensor) -> torch.Tensor:
    """Scalar whose gradient w.r.t. the world's parameters is the boundary term of sum(grad_img * image)."""
    g = grad_img.reshape(-1, 3)
    total = torch.zeros(())
    for S in all_samples(world, job):
        pix, inside = S.pixels(world)
        w = (g[pix] * S.coef).sum(-1) * inside
        total = total + (w.detach() * S.normal_motion()).sum()
    if job.integrator == "direct" and (job.boundary_samples is None or job.boundary_samples > 0):
        total = total + sky_contour_loss(world, job, grad_img)  # the path tracer's contours carry the sky
    return total


def border_density(job) -> int:
    """Samples per unit pixel-border segment of the pixel-border term: one per 32 pixel samples, at least 1 (on
    the sphere and satellite scenes at 16 spp, 1 to 8 per segment give the same standard error of a pose
    gradient: the border term's variance is not the estimate's)."""
    return max(1, -(-job.spp // 32))


def all_samples(world: World, job) -> list[EdgeSamples]:
    """Every boundary estimator's samples: occluding contours, pixel borders, shading horizons, then the shadow
    edges of each point/directional light and the soft shadows of each area light. For a path-traced job the
    jumps across contours, borders and horizons are paths' estimates, and the shadow edges those of the direct
    light at the camera rays' hits; the contours and shadows seen from the path's later vertices are added by
    path.py's replay (secondary_edges.py, secondary_shadows.py)."""
    M = job.boundary_samples if job.boundary_samples is not None else 4 * job.spp * (world.H + world.W)
    if M == 0:
        return []
    out = (primary_boundary(world, job, M) + pixel_border_samples(world, job, border_density(job))
           + horizon_samples(world, job, M))
    if job.integrator == "path" and job.path.max_depth < 2:  # no light reaches a surface: no shadow to move
        return out
    for l_idx, (kind, _, _) in enumerate(world.lights):
        if kind in ("point", "directional"):
            out += shadow_boundary(world, job, M, l_idx)
        elif kind == "area":
            out += area_shadow_boundary(world, job, M, l_idx)
    return out
