"""Differentiable re-evaluation of ray hits: the visibility query says which triangle; this file recomputes
where, from the vertex tensors, so that the interior term of dR/dtheta flows through autograd."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..vecmath import dot, normalize
from .world import World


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
    ns: torch.Tensor  # [N, 3] shading normal, flipped with ng
    uv: torch.Tensor | None  # [N, 2]
    back: torch.Tensor  # [N] bool: the ray hit the side opposite to the winding normal
    bary: torch.Tensor  # [N, 3]


def surface(world: World, j: int, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, prim: torch.Tensor,
            hit: tuple[torch.Tensor, torch.Tensor] | None = None) -> Surface:
    """Re-evaluate the hits of rays (o, d) of views b with primitives prim of object j (differentiable), or,
    given the ray query's own `hit` (s [N], (b1, b2) [N, 2]), take them as found (a forward pass, no gradient)."""
    ow = world.objects[j]
    if hit is None:
        tri = ow.triangles(b, prim)
        s, b1, b2 = ray_triangle(o, d, tri)
        ng = normalize(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    else:
        s, (b1, b2) = hit[0], hit[1].unbind(-1)
        ng = ow.face_normals(b, prim)
    bary = torch.stack([1 - b1 - b2, b1, b2], -1)
    x = o + s[:, None] * d
    if ow.vertex_normals is None:
        ns = ng
    else:
        n_obj = (ow.vertex_normals[ow.faces[prim]] * bary[..., None]).sum(1)
        ns = ow.rotate(b, n_obj)
        ns = normalize(ns)
    back = dot(ng, d) > 0
    flip = torch.where(back, -1.0, 1.0)[:, None]
    uv = None
    mesh = ow.mesh
    if mesh.uv is not None:
        uv = (mesh.uv[ow.faces[prim]] * bary[..., None]).sum(1)
    return Surface(x, ng * flip, ns * flip, uv, back, bary)
