"""Shadow rays leave the surface point itself and pass the faces whose plane goes through it (issue 12, item 2).

A normal offset would start them inside any part that touches or crosses the surface within the offset: near
where parts cross, those rays see the part from inside, a false dark strip eps / tan(angle) wide.
"""

from __future__ import annotations

import math

import pytest
import torch

import invrender as ir
from invrender.accel.base import make_accel
from invrender.models import backdrop, box

ALPHA, THETA = math.radians(10), math.radians(5)  # the slab's tilt, the sun's elevation (under the tilt)


def _wedge(fov: float = 0.05) -> ir.Scene:
    """A slab (albedo 0.5) whose lower face leaves a floor (albedo 0.8) at 10 degrees, through it, a sun 5 degrees
    above the floor shining into the wedge between them, and a camera in the wedge looking at the crossing line
    through a narrow field of view (the rows next to the line are the floor and the slab within 1e-3 m of it;
    the scene's ray_eps is 1.1e-4 m, so an offset ray from there starts inside the other part)."""
    slab = ir.Object(box((2.0, 1.0, 0.3), (0.0, 0.5, 0.15)), ir.Diffuse(0.5),
                     ir.Pose(ir.Rotation.from_axis_angle([ALPHA, 0.0, 0.0]), [0.0, 0.0, 0.0]))
    floor = ir.Object(backdrop((4.0, 4.0)), ir.Diffuse(0.8))
    sun = ir.DirectionalLight((0.0, -math.cos(THETA), -math.sin(THETA)), 3.0)
    camera = ir.Camera.look_at((0.0, 0.5, 0.06), (0.0, 3e-4, 0.0), (0, 0, 1), fov, 32, 32)
    return ir.Scene([slab, floor], [sun], camera)


@pytest.mark.parametrize("integrator", ["direct", "path"])
def test_no_false_shadow_where_parts_cross(integrator):
    """Both surfaces next to the crossing are lit: the floor with albedo / pi E sin(theta), the slab's lower face
    with albedo / pi E sin(alpha - theta), every pixel one of the two or a mix (with an offset of ray_eps along
    the normal, rows 11-18 of 32 were black)."""
    kw = {"integrator": "path", "max_depth": 2} if integrator == "path" else {}
    image = ir.render(_wedge(), spp=4, seed=0, **kw)[..., 0]
    floor = 0.8 / math.pi * 3.0 * math.sin(THETA)
    face = 0.5 / math.pi * 3.0 * math.sin(ALPHA - THETA)
    assert float(image.min()) >= face * (1 - 1e-3), image.mean(1)
    assert float(image.max()) <= floor * (1 + 1e-3), image.mean(1)
    rows = image.mean(1)
    assert float((rows - floor).abs().min()) < 1e-3 * floor and float((rows - face).abs().min()) < 1e-3 * face


@pytest.mark.parametrize("backend", ["embree", "torch"])
def test_occlusion_queries_pass_the_planes_through_the_origin(backend):
    """Rays leaving the top of a unit square (two triangles, a coplanar twin of part of it, a square 1 above):
    with start_eps the square itself, its twin and the triangle across the diagonal the origin lies on are not
    hits, the square above still is; without it, a ray from 1e-6 above the plane hits it."""
    V = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1],
                      [0.2, 0.2, 0], [0.9, 0.2, 0], [0.2, 0.9, 0]], dtype=torch.float32)
    F = torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10]])
    if backend == "embree":
        pytest.importorskip("embreex")
    accel = make_accel(V, F, backend)
    o = torch.tensor([[0.5, 0.5, 0.0], [0.3, 0.3, 0.0], [0.5, 0.5, 1e-6], [0.7, 0.3, -1e-6]])
    up = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.2, 1.0],
                                                     [-0.1, 0.1, 1.0]]), dim=-1)
    assert accel.occluded(o, up, start_eps=1e-4).tolist() == [True] * 4
    assert accel.occluded(o, -up, start_eps=1e-4).tolist() == [False] * 4
    assert accel.occluded(o, -up).tolist()[2:] == [True, False]  # the last starts below the plane
