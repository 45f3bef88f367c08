"""Cross-checks of the Mitsuba 3 bridge: camera frame and principal point, radiometric units, textures,
the pose backend, and the benchmark scenes (object and shadow visible)."""

import math

import numpy as np
import pytest
import torch

import invrender as ir
from invrender.backends.mitsuba import MitsubaPoseBackend, MitsubaUnavailable, load_mitsuba, render_mitsuba
from invrender.imageio_utils import read_image, write_exr
from invrender.models import backdrop, icosphere, scenes

try:
    load_mitsuba("llvm_ad_rgb")
except MitsubaUnavailable as exc:
    pytest.skip(f"Mitsuba 3 with the llvm_ad_rgb variant is unavailable: {exc}", allow_module_level=True)


def ball_scene(center, cx=32.0, cy=24.0, width=64, height=48):
    cam0 = ir.Camera.look_at(eye=(0, 0, 5), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=40, width=width,
                             height=height)
    cam = ir.Camera(cam0.fx, cam0.fy, cx, cy, width, height, cam0.extrinsics)
    obj = ir.Object(icosphere(3, 0.2), ir.Diffuse(0.8), ir.Pose(translation=torch.tensor(center)))
    return ir.Scene([obj], [ir.PointLight((0, 0, 5), 20.0)], cam)


def centroid(img, threshold=0.05):
    ys, xs = torch.nonzero(img.sum(-1) > threshold, as_tuple=True)
    assert len(xs) > 0, "nothing visible"
    return torch.stack([xs.double().mean(), ys.double().mean()]) + 0.5  # pixel centres at +0.5


def test_orientation_matches_camera_project():
    """A ball up-right of the centre in world (seen from +z with up +y) is up-right in Mitsuba's image and
    where ir.Camera.project puts it."""
    center = [1.0, 0.6, 0.0]
    scene = ball_scene(center)
    uv, _ = scene.camera.project(torch.tensor(center))
    assert uv[0] > 32 and uv[1] < 24  # up-right in ir's pixel frame (v down)
    c = centroid(render_mitsuba(scene, spp=4))
    assert float((c - uv.double()).abs().max()) < 0.75, (c, uv)


def test_principal_point_offset_moves_image():
    base = centroid(render_mitsuba(ball_scene([0.5, -0.4, 0.0]), spp=4))
    moved = centroid(render_mitsuba(ball_scene([0.5, -0.4, 0.0], cx=40.0, cy=20.0), spp=4))
    assert float((moved - base - torch.tensor([8.0, -4.0], dtype=torch.float64)).abs().max()) < 0.75


def test_units_directional_light():
    """A Lambertian plane facing a sun of irradiance E renders a E / pi."""
    a, E = 0.6, 3.0
    cam = ir.Camera.look_at(eye=(0, 0, 2), target=(0, 0, 0), fov_y_deg=30, width=16, height=16)
    scene = ir.Scene([ir.Object(backdrop(10.0), ir.Diffuse(a))], [ir.DirectionalLight((0, 0, -1), E)], cam)
    img = render_mitsuba(scene, spp=4)
    assert torch.allclose(img, torch.full_like(img, a * E / math.pi), rtol=1e-4)


def test_units_point_light():
    """A point light of intensity I at distance d in front of a plane renders a I / (pi d^2) at the centre."""
    a, I, d = 0.5, 40.0, 3.0
    cam = ir.Camera.look_at(eye=(0, 0, 2), target=(0, 0, 0), fov_y_deg=2, width=9, height=9)
    scene = ir.Scene([ir.Object(backdrop(10.0), ir.Diffuse(a))], [ir.PointLight((0, 0, d), I)], cam)
    img = render_mitsuba(scene, spp=4)
    assert float(img[4, 4].mean()) == pytest.approx(a * I / (math.pi * d * d), rel=1e-3)


def test_texture_orientation_matches_ir():
    """Texture rows run top to bottom with ir's v up, as in ir.scene.material.sample_texture."""
    V = torch.tensor([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]])
    mesh = ir.Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3]]), uv=(V[:, :2] + 1) / 2)
    tex = torch.zeros(4, 4, 3)
    tex[:2, :, 0] = 1.0  # the top rows red
    tex[2:, :, 2] = 1.0  # the bottom rows blue
    cam = ir.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov_y_deg=40, width=32, height=32)
    img = render_mitsuba(ir.Scene([ir.Object(mesh, ir.Diffuse(tex))], [ir.DirectionalLight((0, 0, -1), math.pi)],
                                  cam), spp=4)
    assert img[11, 16, 0] > 0.9 and img[11, 16, 2] < 0.1
    assert img[21, 16, 2] > 0.9 and img[21, 16, 0] < 0.1


def test_flat_and_smooth_shading():
    """A flat-shaded sphere has piecewise-constant shading, a smooth one does not."""
    cam = ir.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov_y_deg=40, width=48, height=48)
    smooth = icosphere(1, 1.0)
    flat = ir.Mesh(smooth.vertices, smooth.faces, shading="flat")
    light = [ir.DirectionalLight((-0.3, -0.2, -1), 3.0)]
    img_s = render_mitsuba(ir.Scene([ir.Object(smooth)], light, cam), spp=4)[..., 0]
    img_f = render_mitsuba(ir.Scene([ir.Object(flat)], light, cam), spp=4)[..., 0]
    levels = lambda im: len(torch.unique((im[16:32, 16:32] * 1e3).round()))
    assert levels(img_f) < levels(img_s) / 3


def test_pose_backend_moves_object():
    scene = ball_scene([0.0, 0.0, 0.0])
    backend = MitsubaPoseBackend(scene, "object_0", spp=4, seed=1)
    assert (backend.width, backend.height) == (64, 48)
    ts = [torch.tensor([0.8, 0.5, 0.0]), torch.tensor([-0.6, 0.3, 0.5])]
    poses = [ir.Pose(translation=t) for t in ts]
    imgs = backend.render(poses)
    assert imgs.shape == (2, 48, 64, 3)
    for img, t in zip(imgs, ts):
        uv, _ = scene.camera.project(t)
        assert float((centroid(img) - uv.double()).abs().max()) < 0.75
    batched = backend.render(ir.Pose(translation=torch.stack(ts)))
    assert torch.equal(batched, imgs)  # same seed, same image
    with pytest.raises(ValueError, match="object_name"):
        MitsubaPoseBackend(scene, "nothing")


def test_pose_backend_from_dict_rotates_normals():
    mi = load_mitsuba()
    d = {"type": "scene", "integrator": {"type": "direct"},
         "sensor": {"type": "perspective", "fov": 30, "fov_axis": "y",
                    "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 5], target=[0, 0, 0], up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}}},
         "plate": {"type": "cube", "bsdf": {"type": "diffuse"}},  # a mesh with vertex normals
         "sun": {"type": "directional", "direction": [0, 0, -1], "irradiance": {"type": "rgb", "value": math.pi}}}
    backend = MitsubaPoseBackend(d, "plate", spp=4)
    tilt = ir.Pose(ir.Rotation.from_axis_angle(torch.tensor([math.radians(30), 0.0, 0.0])))
    img0, img30 = backend.render([ir.Pose(), tilt])
    assert float(img0[16, 16, 0]) == pytest.approx(0.5, rel=1e-3)  # the front face, facing the sun
    assert float(img30[16, 16, 0]) == pytest.approx(0.5 * math.cos(math.radians(30)), rel=1e-3)
    assert (backend.width, backend.height) == (32, 32)


@pytest.mark.parametrize("build", [scenes.sphere_on_backdrop, scenes.satellite_on_backdrop])
def test_benchmark_scene_object_and_shadow_visible(build):
    scene = build(96, 96)
    img = render_mitsuba(scene, spp=4).mean(-1)
    obj = scene.objects[0]
    uv_c, _ = scene.camera.project(obj.pose.apply(obj.mesh.vertices).mean(0))
    L = scene.lights[0].position
    c = obj.pose.translation
    zw = float(scene.objects[1].mesh.vertices[0, 2])
    hit = L + (c - L) * (zw - L[2]) / (c[2] - L[2])
    # the shadow: the ray from the light through the object's centre, followed 40 % further beyond it
    uv_s, _ = scene.camera.project(hit + 0.4 * (hit - c) * torch.tensor([1.0, 1.0, 0.0]))
    lit = float(img[:20, -20:].mean())  # the backdrop, upper right, away from the shadow
    shadow = float(img[int(uv_s[1]), int(uv_s[0])])
    assert lit > 0.2 and shadow < 0.05 * lit, (lit, shadow)
    assert float(img[int(uv_c[1]) - 2:int(uv_c[1]) + 3, int(uv_c[0]) - 2:int(uv_c[0]) + 3].max()) > 0.1
    assert float((img < 0.05 * lit).float().mean()) > 0.05  # a shadow of some size


def test_read_mitsuba_exr(tmp_path):
    """Mitsuba's (PIZ-compressed) EXR files read back, and Mitsuba reads ours."""
    mi = load_mitsuba()
    a = np.random.default_rng(0).random((7, 9, 3)).astype(np.float32)
    mi.Bitmap(a).write(str(tmp_path / "m.exr"))
    assert np.allclose(read_image(tmp_path / "m.exr").numpy(), a)
    write_exr(tmp_path / "i.exr", torch.from_numpy(a))
    assert np.allclose(np.array(mi.Bitmap(str(tmp_path / "i.exr"))), a)
