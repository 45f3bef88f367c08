"""Differentiable re-evaluation of ray hits: the visibility query says which triangle; this file recomputes
where, from the vertex tensors, so that the interior term of dR/dtheta flows through autograd.

Two parametrisations of a hit (`surface(attached=...)`):
- spatial: the point where the fixed camera ray meets the moving triangle (x = o + s d, s from the ray-triangle
  test on the differentiable vertices). Every curve of the image that moves (silhouettes, creases, the curves where
  parts cross, shading seams) then carries a boundary term.
- material (attached): the point with fixed barycentric coordinates on the moving triangle, x = sum_k b_k v_k(theta)
  (the material form of Zhang et al. 2020, "Path-space differentiable rendering"). The pixel integral changes
  variables to the surface, I_p = int f(x) |dx_img/dx_0| dx_0, so the sample carries the weight J / stopgrad(J)
  of the pixel-area density J (`pixel_density`), and only the curves that move *relative to the surfaces on
  either side* carry boundary terms: occluding contours, shadow edges, and the pixel borders that the attached
  points cross (boundary.py)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

from ..vecmath import dot, normalize
from .world import World, project, to_camera


def ray_triangle(o: torch.Tensor, d: torch.Tensor, tri: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Moller-Trumbore: rays o + s d [N, 3] against triangles tri [N, 3, 3] -> (s, b1, b2) [N], the hit
    x = (1 - b1 - b2) v0 + b1 v1 + b2 v2 = o + s d, differentiable in o, d and the vertices.

    Evaluated in float64 and returned in the inputs' dtype: in float32 the cross products of a sliver's nearly
    parallel edges lose most of their digits, and the error grows with the ray's length (a CAD sliver 8 mm wide
    and 3 m long seen from 63 m was met 0.5 mm behind its plane, where the shadow ray's eps offset no longer
    clears it)."""
    dtype = torch.promote_types(o.dtype, tri.dtype)
    o, d, tri = o.double(), d.double(), tri.double()
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = torch.linalg.cross(d, e2)
    det = dot(e1, p)
    det = torch.where(det.abs() < 1e-30, torch.full_like(det, 1e-30), det)
    sv = o - v0
    q = torch.linalg.cross(sv, e1)
    return tuple((x / det).to(dtype) for x in (dot(e2, q), dot(sv, p), dot(d, q)))


@dataclass
class Surface:
    """A surface interaction of N rays with one object: points, normals facing the ray, uv, back-side flag."""

    x: torch.Tensor  # [N, 3] world
    ng: torch.Tensor  # [N, 3] geometric normal, flipped towards the incoming ray
    ns: torch.Tensor  # [N, 3] shading normal, flipped towards the incoming ray (see `surface`)
    uv: torch.Tensor | None  # [N, 2]
    back: torch.Tensor  # [N] bool: the ray came from below the (unflipped) shading normal
    bary: torch.Tensor  # [N, 3]
    density: torch.Tensor | None = None  # [N] pixel-area density J of an attached hit (`pixel_density`)
    area: torch.Tensor | None = None  # [N] |e1 x e2| of an attached hit's triangle: surface area per barycentric area

    def at(self, rows: torch.Tensor) -> Surface:
        """The interactions at rows [M] (repeats allowed), gradients kept."""
        return replace(self, **{f.name: getattr(self, f.name)[rows] for f in fields(self)
                                if getattr(self, f.name) is not None})


def surface(world: World, j: int, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, prim: torch.Tensor,
            hit: tuple[torch.Tensor, torch.Tensor] | None = None, attached: bool = False,
            above: torch.Tensor | None = None) -> Surface:
    """Re-evaluate the hits of rays (o, d) of views b with primitives prim of object j (differentiable), or,
    given the ray query's own `hit` (s [N], (b1, b2) [N, 2]), take them as found (a forward pass, no gradient).
    `attached`: the re-evaluated point keeps its barycentric coordinates (the material form, module docstring)
    instead of staying on the ray.

    The geometric normal is turned towards the ray; the shading normal n_s too, by its own side: the hit is seen
    from the back (`back`: black for a one-sided material, n_s -> -n_s for a two-sided one) where the ray comes
    from below n_s (Mitsuba 3's convention). With vertex normals that side differs from the geometric one in a
    band beside silhouettes, and the curve n_s . d = 0 inside the faces is a discontinuity of the image
    (shading_horizons.py). `above` [N] bool: take the ray to come from above n_s (True) or below it, whatever d
    says (the two sides of that curve)."""
    ow = world.objects[j]
    density = area = None
    if hit is None:
        tri = ow.triangles(b, prim)
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if attached:
            _, b1, b2 = ray_triangle(o.detach(), d.detach(), tri.detach())  # detach: no forward-mode tangents
            x = barycentric_point(tri, b1[:, None], b2[:, None])
            density = pixel_density(world, b, n, x)
            area = n.norm(dim=-1)
        else:
            s, b1, b2 = ray_triangle(o, d, tri)
            x = o + s[:, None] * d
        ng = normalize(n)
    else:
        s, (b1, b2) = hit[0], hit[1].unbind(-1)
        ng = ow.face_normals(b, prim)
        x = o + s[:, None] * d
    bary = torch.stack([1 - b1 - b2, b1, b2], -1)
    flip = torch.where(dot(ng, d) > 0, -1.0, 1.0)[:, None]
    if ow.vertex_normals is None:
        ns = ng
    else:
        ns = normalize(ow.rotate(b, (ow.vertex_normals[ow.faces[prim]] * bary[..., None]).sum(1)))
    if above is None:
        above = dot(ns, d) <= 0
    back = ~above
    uv = None
    mesh = ow.mesh
    if mesh.uv is not None:
        uv = (mesh.uv[ow.faces[prim]] * bary[..., None]).sum(1)
    return Surface(x, ng * flip, torch.where(back, -1.0, 1.0)[:, None] * ns, uv, back, bary, density, area)


def barycentric_point(tri: torch.Tensor, b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """x = v0 + b1 (v1 - v0) + b2 (v2 - v0) [N, 3] of triangles tri [N, 3, 3], barycentrics b1, b2 [N, 1]."""
    return tri[:, 0] + b1 * (tri[:, 1] - tri[:, 0]) + b2 * (tri[:, 2] - tri[:, 0])


def attached_points(world: World, b: torch.Tensor, obj: torch.Tensor, prim: torch.Tensor, b12: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Points with fixed barycentrics b12 [N, 2] on the triangles prim of objects obj [N] (-1: no surface) in
    views b, differentiable in the objects' vertices and poses -> (X [N, 3] world, 0 where obj < 0; hit [N] bool)."""
    X = torch.zeros(obj.shape[0], 3)
    for r, ow in enumerate(world.objects):
        k = (obj == r).nonzero()[:, 0]
        if k.numel():
            tri = ow.triangles(b[k], prim[k])
            w1, w2 = b12[k, :1].detach().to(tri.dtype), b12[k, 1:].detach().to(tri.dtype)
            X = X.index_copy(0, k, barycentric_point(tri, w1, w2).to(X.dtype))
    return X, obj >= 0


def attached_motion(world: World, b: torch.Tensor, obj: torch.Tensor, prim: torch.Tensor, b12: torch.Tensor
                    ) -> torch.Tensor:
    """x_a(theta) - stopgrad(x_a(theta)) [N, 2]: zero, with the derivative of the image point x_a of the attached
    surface points (`attached_points`), i.e. the image velocity of the surface there; 0 for the sky (obj < 0),
    whose image stays put in the spatial parametrisation."""
    X, hit = attached_points(world, b, obj, prim, b12)
    x = project(world, b, X)[0]
    return torch.where(hit[:, None], x - x.detach(), torch.zeros_like(x))


def pixel_density(world: World, b: torch.Tensor, n: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """J [N]: image-plane area (pixels^2) per unit barycentric area at points x [N, 3] of triangles with edge cross
    products n = e1 x e2 [N, 3] (world) in views b: |det dx_img/d(b1, b2)| = fx fy |(R_c n) . X_c| / z_c^3 for the
    pinhole projection x_img = (fx X/Z + cx, fy Y/Z + cy), X_c = R_c x + t_c. Differentiable in the triangles and
    the camera."""
    Xc = to_camera(world, b, x)
    z = Xc[:, 2].clamp_min(1e-12)
    return world.fx[b] * world.fy[b] * dot(to_camera(world, b, n, translate=False), Xc).abs() / z ** 3
