"""Pixel-for-pixel cross-checks of ir.render against Mitsuba 3 (`direct` integrator) on small scenes.

Both renderers use Mitsuba's radiometric units, a box pixel filter and the same camera (the bridge converts
OpenCV's frame), so the two images of one scene estimate the same expectation; they differ by Monte Carlo
noise only. The measure is the relative RMSE over all pixels and channels,

    rel = ||a - b||_2 / ||b||_2     (a: invrender, b: Mitsuba),

which must stay below TOLERANCE = 3 %. The difference is noise only if it falls as 1/sqrt(spp); the noise comes
mostly from the pixel-filter sampling of silhouettes and shadow edges, from cosine-sampled environment light, and
(in Mitsuba's `direct`, which picks one emitter per sample) from scenes with several lights. Mitsuba renders
with MITSUBA_SPP_FACTOR times invrender's samples (it costs a fraction of a second), so that most of the
budget goes to invrender; the counts keep the total noise under about half the tolerance.
Run `pytest -s` to read the measured numbers.
"""

from __future__ import annotations

import math

import pytest
import torch

import invrender as ir
from invrender.backends.mitsuba import MitsubaUnavailable, load_mitsuba, render_mitsuba
from invrender.models import backdrop, box, icosphere
from invrender.models.scenes import (
    ceiling_panel,
    cornell_box,
    satellite_on_backdrop,
    sphere_in_a_corner,
    sphere_on_backdrop,
)

try:
    load_mitsuba()
except MitsubaUnavailable as exc:
    pytest.skip(f"cross-checks against Mitsuba 3 skipped: {exc}", allow_module_level=True)

TOLERANCE = 0.03
MITSUBA_SPP_FACTOR = 4


def crosscheck(name: str, scene: ir.Scene, spp: int, mitsuba_spp: int | None = None, integrator: str = "direct",
               max_depth: int = 6) -> tuple[float, float]:
    """Render `scene` with invrender at `spp` samples per pixel and with Mitsuba at `mitsuba_spp` (default
    MITSUBA_SPP_FACTOR * spp), both with `integrator` (and `max_depth` for "path"); print and return
    (rel RMSE, max |a - b|)."""
    mitsuba_spp = MITSUBA_SPP_FACTOR * spp if mitsuba_spp is None else mitsuba_spp
    a = ir.render(scene, integrator=integrator, spp=spp, seed=0, max_depth=max_depth).detach()
    b = render_mitsuba(scene, spp=mitsuba_spp, seed=0, integrator=integrator, max_depth=max_depth)
    assert a.shape == b.shape, (a.shape, b.shape)
    assert torch.isfinite(a).all() and torch.isfinite(b).all()
    a64, b64 = a.double(), b.double()
    ref = float(b64.norm())
    assert ref > 0, f"{name}: the Mitsuba image is black"
    rel = float((a64 - b64).norm()) / ref
    max_abs = float((a64 - b64).abs().max())
    print(f"\n[crosscheck] {name:<27s} spp ir/mi = {spp:<4d}/{mitsuba_spp:<5d} rel RMSE = {100 * rel:6.3f} %   "
          f"max |diff| = {max_abs:.4f}   mean ir = {float(a64.mean()):.4f}   mean mitsuba = {float(b64.mean()):.4f}")
    return rel, max_abs


def rot(axis_angle) -> ir.Rotation:
    return ir.Rotation.from_axis_angle(torch.tensor(axis_angle, dtype=torch.float32))


def ground(size: float = 8.0, height: float = 0.0) -> tuple[ir.Mesh, ir.Pose]:
    """A horizontal quad y = height facing +y (the backdrop, turned from +z to +y)."""
    return backdrop(size, 0.0), ir.Pose(rot([-math.pi / 2, 0.0, 0.0]), torch.tensor([0.0, height, 0.0]))


# ---- scenes -----------------------------------------------------------------------------------------------

def scene_sphere() -> ir.Scene:
    """(1) The benchmark: smooth icosphere (20,480 faces) in front of a backdrop, point light, its shadow."""
    return sphere_on_backdrop(48, 48)


def scene_satellite() -> ir.Scene:
    """(2) The benchmark: the flat-shaded satellite (open dish: two-sided shading) and its shadow."""
    return satellite_on_backdrop(48, 48)


def scene_box_sun() -> ir.Scene:
    """(3) A flat-shaded box standing on a ground plane under a directional light, casting a shadow."""
    g, g_pose = ground()
    cam = ir.Camera.look_at(eye=(2.5, 2.2, 3.0), target=(0, 0.2, 0), fov_y_deg=45, width=48, height=48)
    objects = [ir.Object(box((1.2, 0.6, 0.8), center=(0, 0.3, 0)), ir.Diffuse((0.7, 0.5, 0.3)),
                         ir.Pose(rot([0, 0.5, 0]))),
               ir.Object(g, ir.Diffuse(0.6), g_pose)]
    return ir.Scene(objects, [ir.DirectionalLight((-0.4, -1.0, -0.3), 3.0)], cam)


def scene_ambient_occlusion() -> ir.Scene:
    """(4) A smooth sphere close to a backdrop under a constant sky: ambient occlusion on both, the sky seen
    around them. Mitsuba samples the emitter and the BSDF with MIS, invrender cosine-samples the hemisphere."""
    cam = ir.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), fov_y_deg=40, width=48, height=48)
    objects = [ir.Object(icosphere(3, 0.8), ir.Diffuse((0.8, 0.6, 0.4))),
               ir.Object(backdrop(8.0, -1.0), ir.Diffuse(0.7))]
    return ir.Scene(objects, [ir.EnvironmentLight((1.0, 0.9, 0.8))], cam)


def off_centre_camera(width: int = 64, height: int = 48) -> ir.Camera:
    """An oblique world-to-camera extrinsics (a look_at from up-right-front, then rolled 0.4 rad about the
    optical axis) with the principal point 4 px right and 3 px above the image centre; non-square image."""
    cam0 = ir.Camera.look_at(eye=(3.0, 1.5, 4.0), target=(0.2, -0.1, 0.0), up=(0.3, 1.0, 0.0), fov_y_deg=45,
                             width=width, height=height)
    roll = rot([0.0, 0.0, 0.4]).matrix.detach().float()
    E = cam0.extrinsics.detach().clone()
    E[:3, :3] = roll @ E[:3, :3]
    E[:3, 3] = roll @ E[:3, 3]
    return ir.Camera(cam0.fy, cam0.fy, width / 2 + 4.0, height / 2 - 3.0, width, height, E)


def scene_off_centre_camera() -> ir.Scene:
    """(5) A sphere, a tilted box and a backdrop seen by off_centre_camera, lit by a point light."""
    objects = [ir.Object(icosphere(3, 0.7), ir.Diffuse((0.8, 0.45, 0.3)),
                         ir.Pose(translation=torch.tensor([0.3, 0.0, 0.2]))),
               ir.Object(box((1.0, 0.5, 0.8)), ir.Diffuse((0.3, 0.6, 0.8)),
                         ir.Pose(rot([0.2, 0.7, 0.0]), torch.tensor([-1.0, -0.3, -0.5]))),
               ir.Object(backdrop(10.0, -1.5), ir.Diffuse(0.7))]
    return ir.Scene(objects, [ir.PointLight((2.0, 3.0, 4.0), 60.0)], off_centre_camera())


def texture(height: int = 12, width: int = 16) -> torch.Tensor:
    """An asymmetric RGB texture [H, W, 3]: red ramps along u (columns), green along rows, blue a checker, so that
    a flip, a transpose or a half-texel shift of either axis shows."""
    yy, xx = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    checker = ((xx // 4 + yy // 4) % 2).float()
    return torch.stack([xx / (width - 1), yy / (height - 1), 0.1 + 0.8 * checker], -1).float()


def scene_textured_quad(uv_lo: float = 0.0, uv_hi: float = 1.0) -> ir.Scene:
    """(6) A Diffuse quad with a bilinear [H, W, 3] texture, rolled and seen obliquely, under a point light.
    uv from uv_lo to uv_hi on both axes: outside [0, 1] it tests the wrap-around."""
    V = torch.tensor([[-1.0, -0.75, 0.0], [1.0, -0.75, 0.0], [1.0, 0.75, 0.0], [-1.0, 0.75, 0.0]])
    uv = torch.tensor([[uv_lo, uv_lo], [uv_hi, uv_lo], [uv_hi, uv_hi], [uv_lo, uv_hi]])
    mesh = ir.Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3]]), uv=uv)
    cam = ir.Camera.look_at(eye=(0.8, 0.5, 2.8), target=(0, 0, 0), fov_y_deg=45, width=64, height=64)
    obj = ir.Object(mesh, ir.Diffuse(texture()), ir.Pose(rot([0.0, 0.0, 0.3])))
    return ir.Scene([obj], [ir.PointLight((1.0, 1.0, 3.0), 15.0)], cam)


def scene_occlusion() -> ir.Scene:
    """(7) A sphere in front of a tilted cube in front of a backdrop: the sphere hides part of the cube and
    shadows it; a point light and a directional light together."""
    cam = ir.Camera.look_at(eye=(0, 0.5, 5), target=(0, 0, 0), fov_y_deg=35, width=48, height=48)
    objects = [ir.Object(icosphere(3, 0.6), ir.Diffuse((0.9, 0.3, 0.2)),
                         ir.Pose(translation=torch.tensor([0.3, 0.2, 1.0]))),
               ir.Object(box(1.4), ir.Diffuse((0.3, 0.7, 0.4)),
                         ir.Pose(rot([0.4, 0.6, 0.0]), torch.tensor([-0.2, 0.0, -0.5]))),
               ir.Object(backdrop(10.0, -2.0), ir.Diffuse(0.6))]
    lights = [ir.PointLight((1.5, 2.0, 4.0), 40.0), ir.DirectionalLight((0.5, -0.3, -1.0), 1.0)]
    return ir.Scene(objects, lights, cam)


def scene_back_faces(two_sided: bool) -> ir.Scene:
    """Two quads wound to face away from the camera (their back sides seen), lit from the camera's side."""
    V = torch.tensor([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    F = torch.tensor([[0, 2, 1], [0, 3, 2]])  # normal -z
    cam = ir.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), fov_y_deg=50, width=48, height=48)
    objects = [ir.Object(ir.Mesh(V - torch.tensor([1.05, 0, 0]), F), ir.Diffuse(0.7, two_sided=two_sided)),
               ir.Object(ir.Mesh(V + torch.tensor([1.05, 0, 0]), F), ir.Diffuse((0.5, 0.6, 0.3), two_sided=two_sided))]
    return ir.Scene(objects, [ir.PointLight((0.5, 0.5, 3.0), 20.0)], cam)


# name: (scene builder, invrender spp, Mitsuba spp or None for MITSUBA_SPP_FACTOR * spp)
CASES = {
    "1-sphere-on-backdrop": (scene_sphere, 128, None),
    "2-satellite-on-backdrop": (scene_satellite, 128, None),
    "3-box-directional": (scene_box_sun, 128, None),
    "4-ambient-occlusion": (scene_ambient_occlusion, 512, None),
    "5-off-centre-camera": (scene_off_centre_camera, 128, None),
    "6-textured-quad": (scene_textured_quad, 128, None),
    "6b-textured-quad-wrap": (lambda: scene_textured_quad(-0.3, 1.3), 128, None),
    # two lights: Mitsuba's `direct` samples one emitter per sample, ~8x invrender's variance here
    "7-occlusion": (scene_occlusion, 128, 4096),
    "8-back-faces-two-sided": (lambda: scene_back_faces(True), 128, None),
}


@pytest.mark.parametrize("name", list(CASES))
def test_invrender_matches_mitsuba(name):
    build, spp, mitsuba_spp = CASES[name]
    rel, max_abs = crosscheck(name, build(), spp, mitsuba_spp)
    assert rel < TOLERANCE, f"{name}: rel RMSE {rel:.4f} >= {TOLERANCE} (max |diff| {max_abs:.4f})"


def test_one_sided_back_faces_black_in_both():
    """two_sided=False: the back sides render black in both renderers; the rest of the image is background."""
    scene = scene_back_faces(False)
    a = ir.render(scene, spp=16, seed=0)
    b = render_mitsuba(scene, spp=16, integrator="direct")
    print(f"\n[crosscheck] 8b-back-faces-one-sided     max ir = {float(a.max()):.3g}   "
          f"max mitsuba = {float(b.max()):.3g}")
    assert float(a.abs().max()) == 0.0 and float(b.abs().max()) == 0.0


# ---- equirectangular environment maps: known disagreements --------------------------------------------------

def scene_env_image(env: torch.Tensor, eye, up) -> ir.Scene:
    """A small diffuse sphere under an equirectangular sky `env` [H, W, 3], with the sky seen around it."""
    cam = ir.Camera.look_at(eye=eye, target=(0, 0, 0), up=up, fov_y_deg=70, width=48, height=48)
    return ir.Scene([ir.Object(icosphere(3, 0.7), ir.Diffuse(0.8))], [ir.EnvironmentLight(env)], cam)


def test_env_image_azimuth_matches_mitsuba():
    """An environment map varying in azimuth only (every row the same: the vertical convention cannot matter),
    seen horizontally along -z."""
    W = 32
    col = torch.arange(W, dtype=torch.float32)
    row = torch.stack([2 * col / (W - 1), 1 - col / (W - 1), 0.3 + 2 * torch.exp(-((col - 8) ** 2) / 8)], -1)
    env = row[None].expand(16, W, 3).contiguous()
    rel, max_abs = crosscheck("9a-env-image-azimuth", scene_env_image(env, (0, 0, 3), (0, 1, 0)), 128)
    assert rel < TOLERANCE, f"rel RMSE {rel:.4f} >= {TOLERANCE} (max |diff| {max_abs:.4f})"


def test_env_image_elevation_matches_mitsuba():
    """An environment map varying in elevation only (every column the same: the azimuth convention cannot
    matter), seen from above looking down towards the -y pole."""
    H = 8
    r = torch.arange(H, dtype=torch.float32) / (H - 1)
    col = torch.stack([0.2 + r, 1.5 * (1 - r), 0.5 + 0.0 * r], -1)
    env = col[:, None].expand(H, 32, 3).contiguous()
    rel, max_abs = crosscheck("9b-env-image-elevation", scene_env_image(env, (0, 2.5, 1.5), (0, 0, -1)), 128)
    assert rel < TOLERANCE, f"rel RMSE {rel:.4f} >= {TOLERANCE} (max |diff| {max_abs:.4f})"


# ---- the path tracer against Mitsuba's `path` -----------------------------------------------------------------

def _sky_map() -> torch.Tensor:
    """An equirectangular sky [8, 16, 3]: a bright patch (a low sun) over a dim gradient."""
    H, W = 8, 16
    r = torch.arange(H, dtype=torch.float32)[:, None, None] / (H - 1)
    sky = (0.15 + 0.25 * (1 - r)) * torch.tensor([0.6, 0.8, 1.0])
    sky = sky.expand(H, W, 3).clone()
    sky[2:4, 3:5] = torch.tensor([6.0, 5.0, 4.0])
    return sky


PATH_CASES = {
    # name: (scene builder, max_depth, invrender spp)
    "p1-corner-diffuse-depth-4": (lambda: sphere_in_a_corner(32, 32), 4, 256),
    "p2-corner-sky-depth-6": (lambda: sphere_in_a_corner(32, 32, sky=0.3), 6, 256),
    # principled with metallic = 1 is the same GGX conductor as Microfacet's (no diffuse lobe to differ in)
    # the sun patch's glints make this one noisier: more samples
    "p3-corner-metal-sphere-sky-map": (lambda: sphere_in_a_corner(24, 24, sky=_sky_map(), sphere_material=ir.Microfacet(
        (0.9, 0.6, 0.3), roughness=0.35, metallic=1.0)), 3, 2048),
}


def _panel_lit(size: int, extra=()) -> ir.Scene:
    """The corner lit by a ceiling panel (an area light, 6 W m^-2 sr^-1), seen from higher up."""
    scene = sphere_in_a_corner(size, size, lights=[ir.AreaLight(ceiling_panel(), (6.0, 5.0, 4.0)), *extra])
    scene.camera = ir.Camera.look_at(eye=(2.5, 2.9, 3.5), target=(0, 0.9, 0), up=(0, 1, 0), fov_y_deg=55.0,
                                     width=size, height=size)
    return scene


PATH_CASES.update({
    "p0-cornell-box-depth-6": (lambda: cornell_box(32, 32), 6, 512),
    "p4-panel-light-depth-2": (lambda: _panel_lit(32), 2, 512),
    "p5-panel-and-point-light-depth-4": (lambda: _panel_lit(32, [ir.PointLight((1.0, 2.5, 1.0), 4.0)]), 4, 512),
})


def test_area_light_direct_matches_mitsuba():
    rel, max_abs = crosscheck("10-panel-light-direct", _panel_lit(32), 512)
    assert rel < TOLERANCE, f"rel RMSE {rel:.4f} >= {TOLERANCE} (max |diff| {max_abs:.4f})"


@pytest.mark.parametrize("name", list(PATH_CASES))
def test_path_tracer_matches_mitsuba(name):
    build, depth, spp = PATH_CASES[name]
    rel, max_abs = crosscheck(name, build(), spp, integrator="path", max_depth=depth)
    assert rel < TOLERANCE, f"{name}: rel RMSE {rel:.4f} >= {TOLERANCE} (max |diff| {max_abs:.4f})"
