"""The compiled forward shading (render/compiled/fused.py) against the torch path it replaces in forward passes: the
same radiance and visibility bits for every sample, over the materials, lights, shading modes and pose layouts it
covers; the cases it does not cover take the torch path."""

from __future__ import annotations

import pytest
import torch

import invrender as ir
from invrender.models import backdrop, box, icosphere
from invrender.render.compiled import fused
from invrender.render.render import make_job
from invrender.render.world import camera_rays

pytestmark = pytest.mark.skipif(fused.njit is None, reason="numba is not installed: the torch path renders all")

SIZE, SPP = 24, 4


def _camera():
    return ir.Camera.look_at((0.5, -1.0, 6), (0, 0, 0), (0, 1, 0), 45.0, SIZE, SIZE)


def _radiance(scene: ir.Scene, use_fused: bool):
    job = make_job(scene, "direct", SPP, 3, (), False, "auto", 1 << 20, None)
    world = job.world({k: v.detach() for k, v in scene.parameters().items()})
    with torch.no_grad():
        i, b, _, px = job.samples(world, 0, world.B * SIZE * SIZE * SPP)
        o, d = camera_rays(world, b, px)
        L, (obj, prim, vis), _ = job.radiance_from(world, i, b, o, d, job.seed, fused=use_fused)
    return world, L, obj, vis, (b, o, d, prim.long())


def _assert_same(scene: ir.Scene) -> None:
    world, L_f, obj, vis_f, _ = _radiance(scene, True)
    assert any(fused.supported(world, j) for j in range(len(world.objects)))
    _, L_t, _, vis_t, _ = _radiance(scene, False)
    assert int((obj >= 0).sum()) > SIZE * SIZE, "the scene should fill much of the view"
    assert float(L_t.abs().max()) > 0.05
    torch.testing.assert_close(L_f, L_t, atol=2e-6, rtol=1e-4)  # float32 torch vs float64 loop
    assert torch.equal(vis_f, vis_t)


ROT = ir.Rotation.from_axis_angle(torch.tensor([0.4, -0.5, 0.3]))


@pytest.mark.parametrize("material", [ir.Diffuse((0.7, 0.5, 0.3)),
                                      ir.Microfacet((0.8, 0.6, 0.2), roughness=0.3, metallic=0.4, specular=0.6),
                                      ir.Diffuse(0.6, two_sided=False)], ids=["diffuse", "microfacet", "one_sided"])
@pytest.mark.parametrize("smooth", [False, True], ids=["flat", "smooth"])
def test_fused_matches_torch_materials_and_shading(material, smooth):
    mesh = icosphere(2, 1.0) if smooth else box(1.4)
    lights = [ir.PointLight((2.0, 1.5, 4.0), (20.0, 18.0, 15.0)), ir.DirectionalLight((-0.3, 0.4, -1.0), 1.5)]
    objects = [ir.Object(mesh, material, ir.Pose(ROT, torch.tensor([0.2, 0.1, 0.8]))),
               ir.Object(backdrop(8.0, -1.0), ir.Diffuse(0.5))]
    _assert_same(ir.Scene(objects, lights, _camera()))


def test_fused_matches_torch_for_a_batch_of_poses_and_a_single_object():
    """Per-view poses (the perturbed views of the pose solver: per-object BVHs, rays in the object frame) and a
    pose whose matrix is not a rotation (a finite-difference step): normals through det(R) R^-T."""
    t = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.2, 0.4], [-0.2, 0.1, -0.3]])
    R = ROT.matrix.expand(3, 3, 3).clone()
    R[2, 0, 0] += 0.05
    obj = ir.Object(box(1.6), ir.Diffuse(0.8), ir.Pose(ir.Rotation("matrix", R), t))
    _assert_same(ir.Scene([obj], [ir.PointLight((1.0, 2.0, 5.0), 25.0)], _camera()))


def test_textures_and_environment_light_take_the_torch_path():
    quad = backdrop(4.0, 0.0)
    textured = ir.Scene([ir.Object(ir.Mesh(quad.vertices, quad.faces, uv=quad.vertices[:, :2] / 4 + 0.5),
                                   ir.Diffuse(torch.rand(4, 4, 3)))], [ir.PointLight((0, 0, 3.0), 5.0)], _camera())
    lit = ir.Scene([ir.Object(box(1.0), ir.Diffuse(0.5))], [ir.EnvironmentLight(0.7)], _camera())
    for scene in (textured, lit):
        world = make_job(scene, "direct", 1, 0, (), False, "auto", 1 << 20, None).world(scene.parameters())
        assert not fused.supported(world, 0)


def test_torch_runs_serially_inside_a_compiled_forward_pass_only():
    """parallel.torch_serial: one torch thread while the compiled loops run, the caller's setting restored
    after, also when the body raises; a render leaves the setting as it found it."""
    from invrender.parallel import torch_serial

    before = torch.get_num_threads()
    seen = []
    with pytest.raises(RuntimeError):
        with torch_serial():
            seen.append(torch.get_num_threads())
            raise RuntimeError("inside")
    assert seen == [1] and torch.get_num_threads() == before
    scene = ir.Scene([ir.Object(box(1.0), ir.Diffuse(0.5))], [ir.PointLight((1.0, 2.0, 5.0), 25.0)], _camera())
    ir.render(scene, spp=1)
    assert torch.get_num_threads() == before
