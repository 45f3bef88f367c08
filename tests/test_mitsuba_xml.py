"""Mitsuba 3 XML scenes (scenefiles/mitsuba_xml.py): a full scene loads and renders, the camera follows Mitsuba's
conventions, the same file renders the same image in Mitsuba itself, and everything outside the subset is refused
with the file's name, the line and the element."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh

import invrender as ir
from invrender.backends.mitsuba import MitsubaUnavailable, load_mitsuba
from invrender.scene.material import F0_PER_SPECULAR
from invrender.scenefiles.mitsuba_xml import UNLIMITED_DEPTH, load_mitsuba_xml

pytestmark = pytest.mark.filterwarnings("ignore::invrender.scene.checks.SceneWarning")  # tiny test scenes
TOLERANCE = 0.05  # relative RMSE ||a - b|| / ||b|| against Mitsuba on the same file


def write(folder: Path, text: str, name: str = "scene.xml") -> Path:
    """Write `text` (dedented; its first line is line 1 of the file) to folder/name."""
    path = folder / name
    path.write_text(textwrap.dedent(text).lstrip("\n"))
    return path


def write_obj(path: Path, V, F, uv=None) -> Path:
    """A Wavefront OBJ by hand: vertices [V, 3], faces [F, 3] (0-based), optional uv [V, 2] (v up)."""
    lines = [f"v {x} {y} {z}" for x, y, z in V]
    if uv is not None:
        lines += [f"vt {u} {v}" for u, v in uv]
    face = (lambda i: f"{i + 1}/{i + 1}") if uv is not None else (lambda i: f"{i + 1}")
    lines += ["f " + " ".join(face(int(i)) for i in f) for f in F]
    path.write_text("\n".join(lines) + "\n")
    return path


PYRAMID = ([[-0.5, 0, -0.5], [0.5, 0, -0.5], [0.5, 0, 0.5], [-0.5, 0, 0.5], [0, 0.8, 0]],
           [[0, 1, 2], [0, 2, 3], [0, 4, 1], [1, 4, 2], [2, 4, 3], [3, 4, 0]])

SENSOR = """
    <sensor type="perspective">
        <float name="fov" value="45"/>
        <string name="fov_axis" value="y"/>
        <transform name="to_world">
            <lookat origin="0, 1.5, 5" target="0, 0.4, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>"""

ROOM = f"""
<scene version="3.0.0">
    <default name="spp" value="4"/>
    <default name="res" value="16"/>
    <integrator type="path">
        <integer name="max_depth" value="3"/>
    </integrator>{textwrap.indent(textwrap.dedent(SENSOR), "    ")}
    <bsdf type="twosided" id="white">
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7"/></bsdf>
    </bsdf>
    <shape type="rectangle">
        <transform name="to_world"><scale value="4"/><rotate x="1" angle="-90"/></transform>
        <ref id="white"/>
    </shape>
    <shape type="obj">
        <string name="filename" value="meshes/pyramid.obj"/>
        <transform name="to_world"><translate x="-0.3" z="1"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.3, 0.8, 0.3"/></bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.4"/><rotate y="1" angle="30"/><translate x="-1.2" y="0.4"/>
        </transform>
        <bsdf type="twosided"><bsdf type="diffuse"><rgb name="reflectance" value="0.8, 0.3, 0.2"/></bsdf></bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="1" y="0.5" z="0"/>
        <float name="radius" value="0.5"/>
        <bsdf type="$sphere_bsdf">
            <string name="distribution" value="ggx"/>
            <rgb name="diffuse_reflectance" value="0.2, 0.4, 0.8"/>
            <float name="alpha" value="0.09"/>
        </bsdf>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale value="0.5"/><rotate x="1" angle="90"/><translate y="3"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0"/></bsdf>
        <emitter type="area"><rgb name="radiance" value="8"/></emitter>
    </shape>
    <emitter type="point">
        <point name="position" x="2" y="3" z="3"/>
        <rgb name="intensity" value="6"/>
    </emitter>
</scene>
"""


@pytest.fixture
def room(tmp_path) -> Path:
    (tmp_path / "meshes").mkdir()
    write_obj(tmp_path / "meshes" / "pyramid.obj", *PYRAMID)
    return write(tmp_path, ROOM.replace("$sphere_bsdf", "roughplastic"))


def rel_rmse(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm())


@pytest.fixture(scope="module")
def mi():
    try:
        return load_mitsuba()
    except MitsubaUnavailable as exc:
        pytest.skip(f"comparison with Mitsuba 3 skipped: {exc}")


def mitsuba_image(mi, path: Path, spp: int, **params) -> torch.Tensor:
    scene = mi.load_file(str(path), spp=spp, **params)
    return torch.from_numpy(np.array(mi.render(scene, spp=spp, seed=1), dtype=np.float32))


# ---- 1. a full scene loads and renders --------------------------------------------------------------------------

def test_room_loads_and_renders(room, one_thread):
    scene = load_mitsuba_xml(room)
    assert scene.render_settings == {"integrator": "path", "spp": 4, "seed": 0, "max_depth": 3, "rr_depth": 5}
    assert len(scene.objects) == 4 and len(scene.lights) == 2
    floor, pyramid, cube, sphere = (o.material for o in scene.objects)
    assert floor.two_sided and cube.two_sided and not pyramid.two_sided and not sphere.two_sided
    assert isinstance(sphere, ir.Microfacet) and float(sphere.metallic) == 0
    assert float(sphere.roughness) == pytest.approx(0.3)
    F0 = ((1.49 - 1.000277) / (1.49 + 1.000277)) ** 2
    assert float(sphere.specular) == pytest.approx(F0 / F0_PER_SPECULAR, rel=1e-5)
    assert isinstance(scene.lights[0], ir.AreaLight) and isinstance(scene.lights[1], ir.PointLight)
    pyramid_mesh = scene.objects[1].mesh
    assert pyramid_mesh.shading == "smooth"  # no normals in the file: Mitsuba computes smooth ones
    assert torch.allclose(pyramid_mesh.vertices[4], torch.tensor([-0.3, 0.8, 1.0]))
    img = ir.render(scene, **scene.render_settings)
    assert img.shape == (16, 16, 3)
    assert bool(torch.isfinite(img).all()) and float(img.mean()) > 0.01


def test_params_override_defaults(room):
    scene = load_mitsuba_xml(room, spp=7, res=12)
    assert scene.render_settings["spp"] == 7
    assert (scene.camera.width, scene.camera.height) == (12, 12)


def test_defaults_of_mitsuba(tmp_path):
    """No integrator: path with unlimited depth; no sampler: 4 spp; no film: 768 x 576; default bsdf: one-sided
    diffuse 0.5; roughconductor's default beckmann warns; material="Au" and eta/k give F0."""
    path = write(tmp_path, """
        <scene version="3.0.0">
            <sensor type="perspective"/>
            <shape type="sphere"><point name="center" x="0" y="0" z="4"/></shape>
            <shape type="cube">
                <transform name="to_world"><translate z="8"/></transform>
                <bsdf type="roughconductor"><string name="material" value="Au"/></bsdf>
            </shape>
            <shape type="cube">
                <transform name="to_world"><translate x="3" z="8"/></transform>
                <bsdf type="roughconductor">
                    <rgb name="eta" value="0.2, 0.9, 1.1"/><rgb name="k" value="3.9, 2.45, 2.14"/>
                    <string name="distribution" value="ggx"/>
                </bsdf>
            </shape>
        </scene>""")
    with pytest.warns(UserWarning, match="beckmann"):
        scene = load_mitsuba_xml(path)
    assert scene.render_settings == {"integrator": "path", "spp": 4, "seed": 0, "max_depth": UNLIMITED_DEPTH,
                                     "rr_depth": 5}
    assert (scene.camera.width, scene.camera.height) == (768, 576)
    diffuse = scene.objects[0].material
    assert isinstance(diffuse, ir.Diffuse) and not diffuse.two_sided and float(diffuse.albedo[0]) == 0.5
    gold, copper = scene.objects[1].material, scene.objects[2].material
    assert float(gold.metallic) == 1 and float(gold.roughness) == pytest.approx(math.sqrt(0.1))
    assert torch.allclose(gold.base_color, torch.tensor([0.967, 0.802, 0.324]))
    n, k = torch.tensor([0.2, 0.9, 1.1]), torch.tensor([3.9, 2.45, 2.14])
    assert torch.allclose(copper.base_color, ((n - 1) ** 2 + k * k) / ((n + 1) ** 2 + k * k))
    f = 0.5 * math.hypot(768, 576) / (math.hypot(36, 24) / (2 * 50))  # focal_length 50mm on the diagonal
    assert float(scene.camera.fx) == pytest.approx(f, rel=1e-6)


def test_several_sensors_make_a_batch(tmp_path):
    sensor = ('<sensor type="perspective"><transform name="to_world"><lookat origin="{x}, 0, -4" target="0, 0, 0" '
              'up="0, 1, 0"/></transform><film type="hdrfilm"><integer name="width" value="8"/>'
              '<integer name="height" value="6"/></film></sensor>')
    path = write(tmp_path, f"""
        <scene version="3.0.0">
            {sensor.format(x=-1)}
            {sensor.format(x=1)}
            <shape type="cube"/>
            <emitter type="constant"/>
        </scene>""")
    scene = load_mitsuba_xml(path)
    assert scene.batched and len(scene.cameras) == 2
    img = ir.render(scene, spp=1)
    assert img.shape == (2, 6, 8, 3) and float(img.min()) >= 0 and float(img.mean()) > 0


# ---- 2. camera conventions --------------------------------------------------------------------------------------

def sensor_xml(film: tuple[int, int], fov: str, transform: str) -> str:
    return f"""
        <scene version="3.0.0">
            <sensor type="perspective">
                {fov}
                <transform name="to_world">{transform}</transform>
                <film type="hdrfilm">
                    <integer name="width" value="{film[0]}"/><integer name="height" value="{film[1]}"/>
                </film>
            </sensor>
            <shape type="sphere"/>
        </scene>"""


def test_lookat_sensor_matches_ir_look_at(tmp_path):
    eye, target, up = (1.0, 2.0, 6.0), (0.2, 0.1, -0.3), (0.1, 1.0, 0.2)
    xml = sensor_xml((40, 30), '<float name="fov" value="37"/><string name="fov_axis" value="y"/>',
                     f'<lookat origin="{", ".join(map(str, eye))}" target="{", ".join(map(str, target))}" '
                     f'up="{", ".join(map(str, up))}"/>')
    cam = load_mitsuba_xml(write(tmp_path, xml)).camera
    ref = ir.Camera.look_at(eye=eye, target=target, up=up, fov_y_deg=37.0, width=40, height=30)
    assert torch.allclose(cam.extrinsics, ref.extrinsics, atol=1e-6)
    for name in ("fx", "fy", "cx", "cy"):
        assert float(getattr(cam, name)) == pytest.approx(float(getattr(ref, name)), rel=1e-6)
    uv = torch.tensor([[0.0, 0.0], [40.0, 0.0], [13.5, 21.25], [20.0, 15.0], [39.0, 29.0]])
    (o1, d1), (o2, d2) = cam.rays(uv), ref.rays(uv)
    assert torch.allclose(o1, o2, atol=1e-5) and torch.allclose(d1, d2, atol=1e-6)


@pytest.mark.parametrize("axis, extent", [("x", 64), ("y", 32), ("smaller", 32), ("larger", 64),
                                          ("diagonal", math.hypot(64, 32))])
def test_fov_axis(tmp_path, axis, extent):
    xml = sensor_xml((64, 32), f'<float name="fov" value="50"/><string name="fov_axis" value="{axis}"/>',
                     '<translate z="-5"/>')
    cam = load_mitsuba_xml(write(tmp_path, xml)).camera
    f = 0.5 * extent / math.tan(math.radians(25))
    assert float(cam.fx) == pytest.approx(f, rel=1e-6) and float(cam.fy) == pytest.approx(f, rel=1e-6)
    assert (float(cam.cx), float(cam.cy)) == (32.0, 16.0)


def test_identity_sensor_frame(tmp_path):
    """Mitsuba's sensor at the identity looks along +z with +y up and +x to the left of the image."""
    cam = load_mitsuba_xml(write(tmp_path, sensor_xml((8, 8), "", ""))).camera
    assert torch.allclose(cam.extrinsics, torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0])))


# ---- 3. against Mitsuba itself ----------------------------------------------------------------------------------

def test_same_file_same_image_as_mitsuba(mi, tmp_path, one_thread):
    """The room (diffuse and twosided materials only: the microfacet mappings are approximations) by the path
    tracer at depth 3, box filter, 32x32: ir at 256 spp, Mitsuba at 1024. The pyramid is flat-shaded here: smooth
    normals on 6 faces tilt up to 50 degrees from the faces, and there the renderers' one-sided conventions differ
    (Mitsuba's diffuse is black where the view lies below the shading normal's horizon, ir's only on the back of
    the face); its normals are compared with Mitsuba's in test_mesh_normals_as_mitsuba."""
    (tmp_path / "meshes").mkdir()
    write_obj(tmp_path / "meshes" / "pyramid.obj", *PYRAMID)
    text = ROOM.replace('<bsdf type="$sphere_bsdf">', '<bsdf type="diffuse">').replace(
        '<string name="distribution" value="ggx"/>', "").replace('<float name="alpha" value="0.09"/>', "").replace(
        '<string name="filename" value="meshes/pyramid.obj"/>',
        '<string name="filename" value="meshes/pyramid.obj"/><boolean name="face_normals" value="true"/>')
    path = write(tmp_path, text.replace("diffuse_reflectance", "reflectance"))
    scene = load_mitsuba_xml(path, spp=256, res=32)
    a = ir.render(scene, **scene.render_settings).detach()
    b = mitsuba_image(mi, path, spp=1024, res=32)
    rel = rel_rmse(a, b)
    print(f"\n[mitsuba xml] room, path depth 3: rel RMSE = {100 * rel:.2f} %  mean ir {float(a.mean()):.4f} "
          f"mitsuba {float(b.mean()):.4f}")
    assert rel < TOLERANCE


def test_textures_and_envmap_as_mitsuba(mi, tmp_path):
    """Bitmap textures on a rectangle, an obj (v flipped by Mitsuba) and a ply (not flipped), an 8-bit envmap
    (linearised by both) and raw=true: Mitsuba's image, direct integrator."""
    rng = np.random.default_rng(3)
    tex = (rng.random((4, 6, 3)) * 255).astype(np.uint8)
    iio.imwrite(tmp_path / "tex.png", tex)
    iio.imwrite(tmp_path / "sky.png", (rng.random((8, 16, 3)) * 255).astype(np.uint8))
    quad = [[-0.8, -0.6, 0], [0.8, -0.6, 0], [0.8, 0.6, 0], [-0.8, 0.6, 0]]
    uv = [[0, 0], [1, 0], [1, 1], [0, 1]]
    write_obj(tmp_path / "quad.obj", quad, [[0, 1, 2], [0, 2, 3]], uv)
    mesh = trimesh.Trimesh(np.array(quad), np.array([[0, 1, 2], [0, 2, 3]]), process=False,
                           visual=trimesh.visual.TextureVisuals(uv=np.array(uv, dtype=np.float64)))
    mesh.export(tmp_path / "quad.ply")

    def textured(raw: str) -> str:
        return (f'<bsdf type="diffuse"><texture type="bitmap" name="reflectance">'
                f'<string name="filename" value="tex.png"/><boolean name="raw" value="{raw}"/></texture></bsdf>')

    path = write(tmp_path, f"""
        <scene version="3.0.0">
            <integrator type="direct"/>
            <sensor type="perspective">
                <float name="fov" value="40"/>
                <transform name="to_world"><lookat origin="0, 0, 7" target="0, 0, 0" up="0, 1, 0"/></transform>
                <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
                <film type="hdrfilm"><integer name="width" value="48"/><integer name="height" value="32"/>
                    <rfilter type="box"/></film>
            </sensor>
            <shape type="rectangle">
                <transform name="to_world"><scale x="0.9" y="0.7"/><translate x="-1.7" y="0.8"/></transform>
                {textured("false")}
            </shape>
            <shape type="obj">
                <string name="filename" value="quad.obj"/>
                <transform name="to_world"><translate x="0.2" y="0.8"/></transform>
                {textured("true")}
            </shape>
            <shape type="ply">
                <string name="filename" value="quad.ply"/>
                <transform name="to_world"><translate x="-0.8" y="-0.8"/></transform>
                {textured("false")}
            </shape>
            <emitter type="envmap">
                <string name="filename" value="sky.png"/>
                <float name="scale" value="1.5"/>
            </emitter>
        </scene>""")
    scene = load_mitsuba_xml(path, spp=64)
    a = ir.render(scene, **scene.render_settings).detach()
    b = mitsuba_image(mi, path, spp=256)
    rel = rel_rmse(a, b)
    print(f"\n[mitsuba xml] textures + envmap, direct: rel RMSE = {100 * rel:.2f} %")
    assert rel < TOLERANCE


@pytest.mark.parametrize("kind", ["obj", "ply"])
def test_mesh_normals_as_mitsuba(mi, tmp_path, kind):
    """A mesh file without normals, placed by a non-uniform to_world: the smooth normals ir stores are the ones
    Mitsuba computes (corner-angle weights, on the placed mesh), and the vertices are Mitsuba's."""
    V, F = PYRAMID
    trimesh.Trimesh(np.array(V), np.array(F), process=False).export(tmp_path / f"p.{kind}")
    path = write(tmp_path, f"""
        <scene version="3.0.0">
            <sensor type="perspective"><transform name="to_world"><translate z="-4"/></transform></sensor>
            <shape type="{kind}" id="m">
                <string name="filename" value="p.{kind}"/>
                <transform name="to_world"><scale x="2" y="0.5"/><rotate x="1" angle="30"/></transform>
            </shape>
        </scene>""")
    mesh = load_mitsuba_xml(path).objects[0].mesh
    params = mi.traverse(mi.load_file(str(path)))
    V_mi = np.array(params["m.vertex_positions"]).reshape(-1, 3)
    N_mi = np.array(params["m.vertex_normals"]).reshape(-1, 3)
    assert np.allclose(mesh.vertices.numpy(), V_mi, atol=1e-6)
    assert mesh.shading == "smooth" and np.allclose(mesh.normals.numpy(), N_mi, atol=1e-5)


@pytest.mark.parametrize("fov", [
    '<float name="fov" value="50"/>',
    '<float name="fov" value="30"/><string name="fov_axis" value="y"/>',
    '<float name="fov" value="60"/><string name="fov_axis" value="diagonal"/>',
    '<float name="fov" value="40"/><string name="fov_axis" value="smaller"/>',
    '<string name="focal_length" value="35mm"/>',
    '<float name="fov" value="45"/><float name="principal_point_offset_x" value="0.1"/>'
    '<float name="principal_point_offset_y" value="-0.05"/>',
])
def test_camera_rays_as_mitsuba(mi, tmp_path, fov):
    """Mitsuba's sensor.sample_ray at film positions (u, v) in [0, 1]^2 and ir's camera at pixels (u W, v H)
    give the same rays."""
    xml = sensor_xml((50, 30), fov, '<rotate x="0.6" y="0.8" angle="20"/><lookat origin="1, 2, 3" target="0, 0, 0" '
                                    'up="0, 1, 0"/><translate x="0.5"/>')
    path = write(tmp_path, xml)
    cam = load_mitsuba_xml(path).camera
    sensor = mi.load_file(str(path)).sensors()[0]
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [0.3, 0.8], [0.5, 0.5], [0.9, 0.1]])
    o, d = cam.rays(torch.tensor(pos * [50, 30], dtype=torch.float32))
    for i, (u, v) in enumerate(pos):
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(float(u), float(v)), mi.Point2f(0.5, 0.5))
        d_mi = np.array(ray.d, dtype=np.float64).ravel()
        o_mi = np.array(ray.o, dtype=np.float64).ravel()  # on the ray, moved to the near plane
        assert np.allclose(d[i].numpy(), d_mi, atol=1e-5), (u, v, d[i], d_mi)
        assert np.linalg.norm(np.cross(o_mi - o[i].numpy(), d_mi)) < 1e-5


# ---- 4. refusals ------------------------------------------------------------------------------------------------

def shape_scene(inner: str, outer: str = "") -> str:
    """A scene whose line 4 is `inner` inside a sphere shape (lines 1-3: header, sensor), `outer` after it."""
    return (f'<scene version="3.0.0">\n    <sensor type="perspective"/>\n    <shape type="sphere">\n'
            f"        {inner}\n    </shape>\n{outer}</scene>\n")


REFUSED = {
    "unknown bsdf": (shape_scene('<bsdf type="dielectric"/>'), 4, '<bsdf type="dielectric">'),
    "unknown shape": ('<scene version="3.0.0">\n  <sensor type="perspective"/>\n  <shape type="cylinder"/>\n'
                      "</scene>\n", 3, '<shape type="cylinder">'),
    "include": ('<scene version="3.0.0">\n\n  <include filename="other.xml"/>\n</scene>\n', 3, "<include>"),
    "undefined $name": (shape_scene('<float name="radius" value="$size"/>'), 4, '<float name="radius">'),
    "rotated envmap": (shape_scene("", '  <emitter type="envmap">\n    <string name="filename" value="sky.png"/>\n'
                                       '    <transform name="to_world"><rotate y="1" angle="90"/></transform>\n'
                                       "  </emitter>\n"), 8, "envmap"),
    "unknown parameter": (shape_scene('<bsdf type="diffuse"><float name="roughness" value="0.2"/></bsdf>'), 4,
                          '<float name="roughness">'),
    "wavelength spectrum": (shape_scene('<bsdf type="diffuse"><spectrum name="reflectance" value="400:0.1, '
                                        '700:0.5"/></bsdf>'), 4, '<spectrum name="reflectance">'),
    "scaled sensor": ('<scene version="3.0.0">\n  <sensor type="perspective">\n    <transform name="to_world">\n'
                      '      <scale value="2"/>\n    </transform>\n  </sensor>\n  <shape type="sphere"/>\n</scene>\n',
                      3, '<transform name="to_world">'),
    "other rfilter": ('<scene version="3.0.0">\n  <sensor type="perspective">\n    <film type="hdrfilm">\n'
                      '      <rfilter type="gaussian"/>\n    </film>\n  </sensor>\n</scene>\n', 4,
                      '<rfilter type="gaussian">'),
    "unknown integrator": ('<scene version="3.0.0">\n  <integrator type="volpath"/>\n</scene>\n', 2,
                           '<integrator type="volpath">'),
    "stretched sphere": ('<scene version="3.0.0">\n  <sensor type="perspective"/>\n  <shape type="sphere">\n'
                         '    <transform name="to_world"><scale x="2"/></transform>\n  </shape>\n</scene>\n', 4,
                         '<transform name="to_world">'),
    "alpha above 1": (shape_scene('<bsdf type="roughplastic"><float name="alpha" value="1.5"/></bsdf>'), 4,
                      '<float name="alpha">'),
    "doctype": ('<?xml version="1.0"?>\n<!DOCTYPE scene [<!ENTITY x "y">]>\n<scene version="3.0.0"/>\n', 2,
                "DOCTYPE"),
    "bad xml": ('<scene version="3.0.0">\n  <shape type="sphere">\n</scene>\n', 3, "not well-formed"),
    "old version": ('<scene version="0.5.0">\n</scene>\n', 1, "<scene>"),
    "unknown ref": (shape_scene('<ref id="nope"/>'), 4, "<ref id=\"nope\">"),
}


@pytest.mark.filterwarnings("ignore:.*beckmann")
@pytest.mark.parametrize("case", sorted(REFUSED))
def test_refused_with_file_line_and_element(tmp_path, case):
    text, line, element = REFUSED[case]
    iio.imwrite(tmp_path / "sky.png", np.zeros((4, 8, 3), np.uint8))
    path = write(tmp_path, text)
    with pytest.raises(ValueError) as info:
        load_mitsuba_xml(path)
    message = str(info.value)
    assert message.startswith(f"scene.xml:{line}:"), message
    assert element in message, message


def test_file_outside_the_folder_refused_unless_allowed(tmp_path):
    write_obj(tmp_path / "x.obj", *PYRAMID)
    (tmp_path / "sub").mkdir()
    path = write(tmp_path / "sub", '<scene version="3.0.0">\n  <sensor type="perspective"/>\n'
                                   '  <shape type="obj">\n    <string name="filename" value="../x.obj"/>\n'
                                   "  </shape>\n</scene>\n")
    with pytest.raises(ValueError, match=r'^scene.xml:4: <string name="filename">: .*outside'):
        load_mitsuba_xml(path)
    scene = load_mitsuba_xml(path, allow_outside=True)
    assert scene.objects[0].mesh.num_faces == 6


def test_undefined_and_unused_names_are_named(tmp_path):
    path = write(tmp_path, shape_scene('<float name="radius" value="$size"/>'))
    with pytest.raises(ValueError, match=r"\$size is not defined"):
        load_mitsuba_xml(path)
    with pytest.raises(ValueError, match=r"^scene.xml: params: \$sise not used by the file \(it uses \$size\)"):
        load_mitsuba_xml(path, size=2, sise=3)  # Mitsuba too refuses parameters the file does not use
    assert float(load_mitsuba_xml(path, size=2.0).objects[0].mesh.vertices.norm(dim=1).max()) == pytest.approx(2.0)


def _path_scene(folder: Path, spp: int, res: int, depth: int, body: str) -> Path:
    """scene.xml: SENSOR with defaults spp and res, the path integrator at max_depth `depth`, then `body`."""
    return write(folder, f"""
        <scene version="3.0.0">
            <default name="spp" value="{spp}"/>
            <default name="res" value="{res}"/>
            <integrator type="path"><integer name="max_depth" value="{depth}"/></integrator>
            {SENSOR}
            {body.strip()}
        </scene>""")


def test_xml_scene_renders_as_the_equivalent_python_scene(tmp_path):
    """The same scene written as Mitsuba XML and built with the Python API gives the same image (the loader's
    meshes carry their to_world in the vertices, the Python objects in their poses: equal to float rounding)."""
    xml = _path_scene(tmp_path, 8, 20, 4, """
            <shape type="cube">
                <transform name="to_world"><scale value="0.4"/><translate x="0.3" y="0.4" z="0"/></transform>
                <bsdf type="twosided"><bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.5, 0.3"/></bsdf></bsdf>
            </shape>
            <shape type="rectangle">
                <transform name="to_world"><scale value="3"/><rotate x="1" angle="-90"/></transform>
                <bsdf type="twosided"><bsdf type="diffuse"><rgb name="reflectance" value="0.6"/></bsdf></bsdf>
            </shape>
            <shape type="rectangle">
                <transform name="to_world"><scale value="0.5"/><rotate x="1" angle="90"/>
                    <translate y="2.5"/></transform>
                <emitter type="area"><rgb name="radiance" value="8, 7, 6"/></emitter>
            </shape>
            <emitter type="point"><point name="position" x="-1.5" y="2" z="1.5"/>
                <rgb name="intensity" value="5"/></emitter>
            <emitter type="constant"><rgb name="radiance" value="0.1"/></emitter>""")
    loaded = ir.load_scene(xml)
    assert loaded.render_settings["integrator"] == "path" and loaded.render_settings["max_depth"] == 4
    camera = ir.Camera.look_at(eye=(0, 1.5, 5), target=(0, 0.4, 0), up=(0, 1, 0), fov_y_deg=45.0, width=20,
                               height=20)
    box = ir.models.box(0.8)  # Mitsuba's cube is [-1, 1]^3, scaled by 0.4
    quad = ir.Mesh(torch.tensor([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]),
                   torch.tensor([[0, 1, 2], [0, 2, 3]]))
    face_up = ir.Rotation.from_axis_angle(torch.tensor([-math.pi / 2, 0, 0]))  # the quad's +z turned to +y
    face_down = ir.Rotation.from_axis_angle(torch.tensor([math.pi / 2, 0, 0]))  # ... and to -y
    floor = ir.Mesh(quad.vertices * 3, quad.faces)
    panel = ir.Mesh(quad.vertices * 0.5, quad.faces)
    scene = ir.Scene([ir.Object(box, ir.Diffuse((0.7, 0.5, 0.3)), ir.Pose(translation=torch.tensor([0.3, 0.4, 0.0]))),
                      ir.Object(floor, ir.Diffuse(0.6), ir.Pose(face_up))],
                     [ir.AreaLight(panel, (8.0, 7.0, 6.0), ir.Pose(face_down, torch.tensor([0.0, 2.5, 0.0]))),
                      ir.PointLight((-1.5, 2.0, 1.5), 5.0), ir.EnvironmentLight(0.1)], camera)
    a = ir.render(loaded, **loaded.render_settings)
    b = ir.render(scene, **loaded.render_settings)
    assert float(b.mean()) > 0.01
    assert float((a - b).norm() / b.norm()) < 1e-3, float((a - b).norm() / b.norm())


def test_render_command_takes_an_xml_file_and_its_params(tmp_path):
    from invrender.cli import main

    xml = _path_scene(tmp_path, 2, 12, 3, """
            <shape type="sphere"><float name="radius" value="0.5"/><point name="center" x="0" y="0.4" z="0"/>
                <bsdf type="diffuse"/></shape>
            <emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>""")
    out = tmp_path / "out"
    assert main(["render", str(xml), "--param", "res=16", "--out", str(out)]) == 0
    info = json.loads((out / "render.json").read_text())
    assert info["shape"] == [16, 16, 3] and info["integrator"] == "path" and info["max_depth"] == 3
    assert info["spp"] == 2 and (out / "image.exr").stat().st_size > 0
    assert main(["render", str(xml), "--param", "res", "--out", str(out)]) == 2  # not NAME=VALUE
