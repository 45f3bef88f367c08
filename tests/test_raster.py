"""Primary visibility by triangle binning (render/compiled/raster.py) against the ray query it replaces in forward
passes: the same object and triangle for every camera sample (up to samples that fall on a shared edge), the same hit
distance and barycentrics, for chunks that start mid-pixel, several views with their own poses or cameras, and
triangles that reach behind the camera."""

from __future__ import annotations

import pytest
import torch

import invrender as ir
from invrender.models import backdrop, box, icosphere
from invrender.render.compiled import raster
from invrender.render.render import make_job
from invrender.render.world import camera_rays, trace

pytestmark = pytest.mark.skipif(not raster.njit, reason="numba is not installed: camera rays are traced")

SIZE, SPP = 20, 3


def _compare(scene: ir.Scene, i0: int = 0, i1: int | None = None) -> None:
    job = make_job(scene, "direct", SPP, 1, (), False, "auto", 1 << 20, None)
    world = job.world({k: v.detach() for k, v in scene.parameters().items()})
    i1 = world.B * SIZE * SIZE * SPP if i1 is None else i1
    i, b, pix, px = job.samples(world, i0, i1)
    o, d = camera_rays(world, b, px)
    _assert_same_samples(world, job.seed, i0, i1, SPP, (i, b, pix, px, o, d))
    s_t, obj_t, prim_t, b_t = trace(world, b, o, d, barycentrics=True)
    s_r, obj_r, prim_r, b_r = raster.primary_hits(world, i0, SPP, d)
    same = (obj_t == obj_r) & (prim_t == prim_r)
    assert int((~same).sum()) <= max(2, d.shape[0] // 2000), f"{int((~same).sum())} of {d.shape[0]} differ"
    hit = same & (obj_t >= 0)
    assert int(hit.sum()) > d.shape[0] // 4 and int((obj_t < 0).sum()) + int(hit.sum()) >= d.shape[0] * 0.99
    torch.testing.assert_close(s_r[hit], s_t[hit], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b_r[hit], b_t[hit], rtol=0, atol=2e-3)
    assert bool(torch.isinf(s_r[obj_r < 0]).all())


def _assert_same_samples(world, seed: int, i0: int, i1: int, spp: int, torch_samples) -> None:
    """The compiled samples and camera rays of a forward pass are the torch ones: px, counters, views and pixels
    to the bit (the replays regenerate them in torch), directions to float rounding."""
    compiled = raster.camera_samples(world, seed, i0, i1, spp)
    for name, a, t in zip(("i", "b", "pix", "px"), compiled[:4], torch_samples[:4]):
        assert torch.equal(a, t), name
    torch.testing.assert_close(compiled[4], torch_samples[4].expand_as(compiled[4]), rtol=0, atol=0)
    torch.testing.assert_close(compiled[5], torch_samples[5], rtol=0, atol=3e-7)


@pytest.mark.parametrize("spp", [1, 5, 16])
def test_compiled_camera_samples_are_the_torch_samples(spp):
    scene = ir.Scene([ir.Object(box(1.0), ir.Diffuse(0.5))], [ir.PointLight((0, 0, 5.0), 5.0)], _camera())
    job = make_job(scene, "direct", spp, 7, (), False, "auto", 1 << 20, None)
    world = job.world({k: v.detach() for k, v in scene.parameters().items()})
    i0, i1 = 3 * spp + 1, SIZE * SIZE * spp - 2                            # a chunk that starts and ends mid-pixel
    i, b, pix, px = job.samples(world, i0, i1)
    _assert_same_samples(world, job.seed, i0, i1, spp, (i, b, pix, px, *camera_rays(world, b, px)))
    lean = raster.camera_samples(world, job.seed, i0, i1, spp, ids=False)  # the rays alone: the same rays
    full = raster.camera_samples(world, job.seed, i0, i1, spp)
    assert lean[0] is None and lean[2] is None and lean[3] is None and torch.equal(lean[1], full[1])
    assert torch.equal(lean[4], full[4]) and torch.equal(lean[5], full[5])


def _camera(eye=(0.3, -0.8, 6.0)):
    return ir.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), 50.0, SIZE, SIZE)


ROT = ir.Rotation.from_axis_angle(torch.tensor([0.3, 0.5, -0.2]))


def test_binning_finds_the_traced_hits_of_two_objects_in_a_chunk_that_starts_mid_pixel():
    objects = [ir.Object(icosphere(2, 1.0), ir.Diffuse(0.5), ir.Pose(ROT, torch.tensor([0.4, 0.0, 1.0]))),
               ir.Object(box(1.2), ir.Diffuse(0.5), ir.Pose(ROT, torch.tensor([-1.2, 0.3, 0.0]))),
               ir.Object(backdrop(12.0, -1.5), ir.Diffuse(0.5))]
    scene = ir.Scene(objects, [ir.PointLight((0, 0, 5.0), 5.0)], _camera())
    _compare(scene)
    _compare(scene, i0=SIZE * SPP * 3 + 1, i1=SIZE * SIZE * SPP - 5)


def test_binning_with_a_pose_per_view_and_a_camera_per_view():
    t = torch.tensor([[0.0, 0.0, 0.0], [0.5, -0.3, 0.5], [-0.4, 0.2, -0.5]])
    posed = ir.Scene([ir.Object(box(2.6), ir.Diffuse(0.5), ir.Pose(ROT, t))], [ir.PointLight((0, 0, 5.0), 5.0)],
                     _camera())
    _compare(posed)
    _compare(posed, i0=SIZE * SIZE * SPP - 7, i1=2 * SIZE * SIZE * SPP + 11)   # a chunk across views
    cameras = [_camera((0.3, -0.8, 6.0)), _camera((2.0, 1.0, 5.0))]
    _compare(ir.Scene([ir.Object(box(2.6), ir.Diffuse(0.5), ir.Pose(ROT, torch.zeros(3)))],
                      [ir.PointLight((0, 0, 5.0), 5.0)], cameras))


def test_binning_of_triangles_that_reach_behind_the_camera():
    """A floor that passes under the camera: its projection is unbounded."""
    up = ir.Rotation.from_axis_angle(torch.tensor([-1.5708, 0.0, 0.0]))
    floor = ir.Object(backdrop(40.0, 0.0), ir.Diffuse(0.5), ir.Pose(up, torch.tensor([0, -1.0, 0])))
    cube = ir.Object(box(1.0), ir.Diffuse(0.5), ir.Pose(ROT, torch.tensor([0.0, 0.0, -2.0])))
    _compare(ir.Scene([floor, cube], [ir.PointLight((0, 3.0, 2.0), 5.0)], _camera((0.0, 0.0, 4.0))))
