"""Bad input raises a ValueError whose message starts with (or names) the offending argument, and rendering
never modifies what the user handed in."""

import json
import math

import numpy as np
import pytest
import torch

import invrender as ir


def quad(requires_grad: bool = False) -> ir.Mesh:
    v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], requires_grad=requires_grad)
    return ir.Mesh(v, torch.tensor([[0, 1, 2], [0, 2, 3]]))


def camera(width: int = 8, height: int = 8) -> ir.Camera:
    return ir.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=60.0, width=width,
                             height=height)


def scene() -> ir.Scene:
    return ir.Scene([ir.Object(quad())], [ir.PointLight((0, 0, 3), 5.0)], camera())


GOOD_CAMERA = {"fx": 10.0, "fy": 10.0, "cx": 8.0, "cy": 8.0, "width": 16, "height": 16}
EYE3 = [[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]


# ---- meshes ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("vertices, faces, match", [
    ([[0, 0, 0], [1, 0, math.nan], [0, 1, 0]], [[0, 1, 2]], "^vertices"),
    ([[0, 0, 0], [1, 0, math.inf], [0, 1, 0]], [[0, 1, 2]], "^vertices"),
    (torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64), "^vertices"),
    (torch.rand(4, 3), torch.zeros(0, 3, dtype=torch.int64), "^faces"),
    (torch.rand(4, 3), [[0, 1, 4]], "^faces"),
    (torch.rand(4, 3), [[0, -1, 2]], "^faces"),
    (torch.rand(4, 3), torch.tensor([[0.0, 1.0, 2.0]]), "^faces"),
    (torch.rand(4, 3), [[0, 1, 2, 3]], "^faces"),
    (torch.rand(4, 3), [0, 1, 2], "^faces"),
    (torch.rand(4, 2), [[0, 1, 2]], "^vertices"),
    (torch.rand(2, 4, 3), [[0, 1, 2]], "^vertices"),
    ("abc", [[0, 1, 2]], "^vertices"),
], ids=["nan", "inf", "empty", "no-faces", "face-index-too-big", "face-index-negative", "float-faces",
        "quads", "flat-faces", "2d-vertices", "batched-vertices", "string-vertices"])
def test_mesh_bad_geometry(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        ir.Mesh(vertices, faces)


@pytest.mark.parametrize("faces", [[["a", "b", "c"]], "abc"], ids=["strings", "string"])
def test_mesh_non_numeric_faces(faces):
    with pytest.raises(ValueError, match="^faces"):
        ir.Mesh(torch.rand(4, 3), faces)


def test_mesh_bad_attributes():
    with pytest.raises(ValueError, match="^uv"):
        ir.Mesh(torch.rand(4, 3), [[0, 1, 2]], uv=torch.rand(3, 2))
    with pytest.raises(ValueError, match="^normals"):
        ir.Mesh(torch.rand(4, 3), [[0, 1, 2]], normals=torch.rand(4, 2))
    with pytest.raises(ValueError, match="^normals"):
        ir.Mesh(torch.rand(4, 3), [[0, 1, 2]], normals=torch.full((4, 3), math.nan))
    with pytest.raises(ValueError, match="^shading"):
        ir.Mesh(torch.rand(4, 3), [[0, 1, 2]], shading="phong")


def test_load_mesh_bad_paths_and_modes(tmp_path):
    with pytest.raises(ValueError, match="^path"):
        ir.load_mesh(tmp_path / "missing.obj")
    with pytest.raises(ValueError, match="^path"):
        ir.load_mesh(tmp_path)  # a directory
    good = tmp_path / "tri.obj"
    good.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert ir.load_mesh(good).faces.shape == (1, 3)
    with pytest.raises(ValueError, match="^normals"):
        ir.load_mesh(good, normals="phong")
    with pytest.raises(ValueError, match="^normals"):
        ir.load_mesh(good, normals=None)


@pytest.mark.parametrize("name", ["junk.obj", "junk.glb", "junk.ply", "junk.stl"])
def test_load_mesh_corrupt_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 600, dtype=np.uint8).tobytes())
    with pytest.raises(ValueError, match="^path"):
        ir.load_mesh(path)


def test_load_mesh_text_without_triangles(tmp_path):
    path = tmp_path / "words.obj"
    path.write_text("hello world\nthis is not a mesh\n")
    with pytest.raises(ValueError, match="^path"):
        ir.load_mesh(path)


# ---- rotations and poses -----------------------------------------------------------------------------------

@pytest.mark.parametrize("R, match", [
    (torch.eye(2), "^R"),
    (torch.eye(4), "^R"),
    (torch.diag(torch.tensor([1.0, 1.0, -1.0])), "^R"),  # a reflection, det -1
    (-torch.eye(3), "^R"),
    (2 * torch.eye(3), "^R"),
    (torch.tensor([[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]]), "^R"),
    (torch.full((3, 3), math.nan), "^R"),
], ids=["2x2", "4x4", "reflection", "minus-identity", "scaled", "sheared", "nan"])
def test_rotation_from_matrix_rejects(R, match):
    with pytest.raises(ValueError, match=match):
        ir.Rotation.from_matrix(R)


def test_rotation_from_matrix_rejects_one_bad_matrix_in_a_batch():
    R = torch.eye(3).repeat(3, 1, 1)
    R[1, 2, 2] = -1
    with pytest.raises(ValueError, match="^R"):
        ir.Rotation.from_matrix(R)


def test_other_rotation_constructors_reject():
    with pytest.raises(ValueError, match="^wxyz"):
        ir.Rotation.from_quaternion(torch.zeros(4))
    with pytest.raises(ValueError, match="^wxyz"):
        ir.Rotation.from_quaternion([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="^v"):
        ir.Rotation.from_axis_angle([0.0, math.nan, 0.0])
    with pytest.raises(ValueError, match="^q"):
        ir.Rotation.from_gibbs([1.0, 2.0])
    with pytest.raises(ValueError, match="^kind"):
        ir.Rotation("euler", torch.zeros(3))
    with pytest.raises(ValueError, match="^R"):  # 180 degrees: no Gibbs vector
        ir.Rotation.from_matrix(torch.diag(torch.tensor([1.0, -1.0, -1.0]))).as_gibbs()
    with pytest.raises(ValueError, match="^xi"):
        ir.Pose.exp([0.1, 0.2, 0.3])


@pytest.mark.parametrize("kwargs, match", [
    ({"translation": [1.0, 2.0]}, "^translation"),
    ({"translation": [1.0, 2.0, math.nan]}, "^translation"),
    ({"translation": torch.zeros(2, 4)}, "^translation"),
    ({"rotation": torch.eye(2)}, "^R"),
    ({"rotation": 2 * torch.eye(3)}, "^R"),
    ({"rotation": torch.diag(torch.tensor([-1.0, 1.0, 1.0]))}, "^R"),
], ids=["t2", "t-nan", "t-4", "R2x2", "R-scaled", "R-reflection"])
def test_pose_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ir.Pose(**kwargs)


@pytest.mark.parametrize("data, match", [
    ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "t": [0, 0, 1]}, r"^pose\.R"),  # det -1
    ({"R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 1]}, r"^pose\.R"),  # not orthonormal
    ({"R": [[1, 0], [0, 1]], "t": [0, 0, 1]}, r"^pose\.R"),
    ({"R": [[1, 0, 0], [0, math.nan, 0], [0, 0, 1]], "t": [0, 0, 1]}, r"^pose\.R"),
    ({"R": EYE3, "t": [0, math.nan, 1]}, r"^pose\.t"),
    ({"R": EYE3, "t": [0, 1]}, r"^pose\.t"),
    ({"R": EYE3, "t": ["a", 0, 1]}, r"^pose\.t"),
    ({"R": EYE3}, "^pose"),
    ({"t": [0, 0, 1]}, "^pose"),
    ([1, 2], "^pose"),
], ids=["det-1", "scaled", "R2x2", "R-nan", "t-nan", "t2", "t-string", "no-t", "no-R", "list"])
def test_pose_from_json_rejects(data, match):
    with pytest.raises(ValueError, match=match):
        ir.Pose.from_json(data)


def test_pose_from_json_nan_from_real_json_text():
    data = json.loads('{"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, NaN, 1]}')  # Python's json accepts NaN
    with pytest.raises(ValueError, match=r"^init\.t"):
        ir.Pose.from_json(data, name="init")


def test_pose_rotation_and_translation_batch_mismatch():
    pose = ir.Pose(ir.Rotation.from_axis_angle(torch.zeros(2, 3)), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="^pose"):
        _ = pose.batch_size


# ---- cameras -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("args, match", [
    ((0.0, 10.0, 4.0, 4.0, 8, 8), "^fx"),
    ((-5.0, 10.0, 4.0, 4.0, 8, 8), "^fx"),
    ((10.0, 0.0, 4.0, 4.0, 8, 8), "^fy"),
    ((math.nan, 10.0, 4.0, 4.0, 8, 8), "^fx"),
    ((10.0, 10.0, math.inf, 4.0, 8, 8), "^cx"),
    ((torch.tensor([1.0, 2.0]), 10.0, 4.0, 4.0, 8, 8), "^fx"),
    ((10.0, 10.0, 4.0, 4.0, 0, 8), "^width"),
    ((10.0, 10.0, 4.0, 4.0, -8, 8), "^width"),
    ((10.0, 10.0, 4.0, 4.0, 8, 7.5), "^height"),
    ((10.0, 10.0, 4.0, 4.0, 8, 8.0), "^height"),
    ((10.0, 10.0, 4.0, 4.0, 8, True), "^height"),
], ids=["fx0", "fx-neg", "fy0", "fx-nan", "cx-inf", "fx-vector", "width0", "width-neg", "height-float",
        "height-8.0", "height-bool"])
def test_camera_rejects_degenerate_intrinsics(args, match):
    with pytest.raises(ValueError, match=match):
        ir.Camera(*args)


def _extrinsics_cases():
    scaled = torch.eye(4)
    scaled[:3, :3] *= 2
    bottom = torch.eye(4)
    bottom[3, 0] = 1
    nan = torch.eye(4)
    nan[0, 3] = math.nan
    return [(scaled, "scaled"), (torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0])), "reflection"), (bottom, "bottom-row"),
            (torch.eye(4)[:3], "3x4"), (torch.eye(4).expand(2, 4, 4), "batched"), (nan, "nan"), ("abc", "string")]


@pytest.mark.parametrize("E", [c[0] for c in _extrinsics_cases()], ids=[c[1] for c in _extrinsics_cases()])
def test_camera_rejects_bad_extrinsics(E):
    with pytest.raises(ValueError, match="^extrinsics"):
        ir.Camera(10.0, 10.0, 4.0, 4.0, 8, 8, extrinsics=E)


@pytest.mark.parametrize("kwargs, match", [
    ({"eye": (0, 0, 3), "target": (0, 0, 3)}, "^target"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "up": (0, 0, 1)}, "^up"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "up": (0, 0, -2)}, "^up"),
    ({"eye": (1, 1, 1), "target": (0, 0, 0), "up": (2, 2, 2)}, "^up"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "up": (0, 0, 0)}, "^up"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "fov_y_deg": 0.0}, "^fov_y_deg"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "fov_y_deg": 180.0}, "^fov_y_deg"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "fov_y_deg": -30.0}, "^fov_y_deg"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "fov_y_deg": math.nan}, "^fov_y_deg"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "width": 0}, "^width"),
    ({"eye": (0, 0, 3), "target": (0, 0, 0), "height": 10.5}, "^height"),
    ({"eye": (0, 3), "target": (0, 0, 0)}, "^eye"),
    ({"eye": (0, 0, 3), "target": (0, 0, math.nan)}, "^target"),
], ids=["eye-is-target", "up-along-view", "up-against-view", "up-diagonal", "up-zero", "fov0", "fov180",
        "fov-neg", "fov-nan", "width0", "height-float", "eye2", "target-nan"])
def test_look_at_rejects_degenerate_cameras(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ir.Camera.look_at(**kwargs)


@pytest.mark.parametrize("missing", ["fx", "fy", "cx", "cy", "width", "height"])
def test_camera_from_json_missing_keys(missing):
    data = {k: v for k, v in GOOD_CAMERA.items() if k != missing}
    with pytest.raises(ValueError, match=f"^camera: missing keys.*{missing}"):
        ir.Camera.from_json(data)


def test_camera_from_json_bad_values():
    with pytest.raises(ValueError, match="^camera"):
        ir.Camera.from_json([GOOD_CAMERA])
    with pytest.raises(ValueError, match=r"^camera\.fx"):
        ir.Camera.from_json({**GOOD_CAMERA, "fx": -1.0})
    with pytest.raises(ValueError, match=r"^camera\.width"):
        ir.Camera.from_json({**GOOD_CAMERA, "width": 0})
    with pytest.raises(ValueError, match=r"^cam7\.extrinsics"):
        ir.Camera.from_json({**GOOD_CAMERA, "extrinsics": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
                            name="cam7")
    with pytest.raises(ValueError, match=r"^camera\.extrinsics"):
        ir.Camera.from_json({**GOOD_CAMERA, "extrinsics": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]})


@pytest.mark.parametrize("height", [16.5, None, "abc"], ids=["fraction", "null", "string"])
def test_camera_from_json_non_integer_height(height):
    with pytest.raises(ValueError, match=r"^camera\.height"):
        ir.Camera.from_json({**GOOD_CAMERA, "height": height})


def test_camera_load_missing_and_corrupt(tmp_path):
    with pytest.raises(ValueError, match="^camera"):
        ir.Camera.load(tmp_path / "missing.json")
    bad = tmp_path / "truncated.json"
    bad.write_text('{"fx": 10, "fy": ')
    with pytest.raises(ValueError, match="^camera"):
        ir.Camera.load(bad)
    listed = tmp_path / "list.json"
    listed.write_text(json.dumps([GOOD_CAMERA, {"fx": 1.0}]))
    with pytest.raises(ValueError, match=r"^camera\[1\]"):
        ir.Camera.load(listed)


def test_camera_load_binary_garbage(tmp_path):
    bad = tmp_path / "garbage.json"
    bad.write_bytes(bytes([0x89, 0xFF, 0xFE, 0x00, 0x82]) * 40)
    with pytest.raises(ValueError, match="^camera"):
        ir.Camera.load(bad)


# ---- materials and lights ----------------------------------------------------------------------------------

@pytest.mark.parametrize("albedo", [[0.5, 0.5], torch.rand(2, 2), [0.5, -0.1, 0.2], -1.0, [math.nan, 0.5, 0.5],
                                    torch.rand(0, 4, 3), torch.rand(4, 4, 2), "red"],
                         ids=["rgb2", "2x2", "negative", "negative-scalar", "nan", "empty-texture",
                              "two-channel-texture", "string"])
def test_diffuse_rejects_bad_albedo(albedo):
    with pytest.raises(ValueError, match="^albedo"):
        ir.Diffuse(albedo)


def test_lights_reject():
    with pytest.raises(ValueError, match="^intensity"):
        ir.PointLight((0, 0, 1), math.nan)
    with pytest.raises(ValueError, match="^intensity"):
        ir.PointLight((0, 0, 1), [1.0, math.nan, 1.0])
    with pytest.raises(ValueError, match="^intensity"):
        ir.PointLight((0, 0, 1), -1.0)
    with pytest.raises(ValueError, match="^position"):
        ir.PointLight((0, 1), 1.0)
    with pytest.raises(ValueError, match="^position"):
        ir.PointLight((0, math.inf, 1), 1.0)
    with pytest.raises(ValueError, match="^direction"):
        ir.DirectionalLight((0, 0, 0), 1.0)
    with pytest.raises(ValueError, match="^direction"):
        ir.DirectionalLight(torch.zeros(3), 1.0)
    with pytest.raises(ValueError, match="^direction"):
        ir.DirectionalLight((0, 0, math.nan), 1.0)
    with pytest.raises(ValueError, match="^irradiance"):
        ir.DirectionalLight((0, 0, -1), -2.0)
    with pytest.raises(ValueError, match="^radiance"):
        ir.EnvironmentLight(math.nan)


# ---- scenes and objects ------------------------------------------------------------------------------------

def test_object_rejects():
    with pytest.raises(ValueError, match="^mesh"):
        ir.Object("mesh.obj")
    with pytest.raises(ValueError, match="^material"):
        ir.Object(quad(), material=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="^pose"):
        ir.Object(quad(), pose=torch.eye(4))


def test_scene_rejects():
    obj, cam = ir.Object(quad()), camera()
    with pytest.raises(ValueError, match="^objects"):
        ir.Scene([], [], cam)
    with pytest.raises(ValueError, match="^objects"):
        ir.Scene([quad()], [], cam)
    with pytest.raises(ValueError, match=r"^lights\[1\]"):
        ir.Scene([obj], [ir.PointLight((0, 0, 1)), cam], cam)
    with pytest.raises(ValueError, match="^camera"):
        ir.Scene([obj], [], [camera(8, 8), camera(8, 9)])
    with pytest.raises(ValueError, match="^camera"):
        ir.Scene([obj], [], [])
    with pytest.raises(ValueError, match="^camera"):
        ir.Scene([obj], [], "camera.json")


@pytest.mark.parametrize("case", ["two-objects", "cameras-vs-pose"])
def test_mismatched_batch_sizes(case):
    with pytest.raises(ValueError, match="batch"):
        if case == "two-objects":
            objs = [ir.Object(quad(), pose=ir.Pose(translation=torch.zeros(2, 3))),
                    ir.Object(quad(), pose=ir.Pose(translation=torch.zeros(3, 3)))]
            s = ir.Scene(objs, [ir.PointLight((0, 0, 3))], camera())
        else:
            s = ir.Scene([ir.Object(quad(), pose=ir.Pose(translation=torch.zeros(3, 3)))], [], [camera(), camera()])
        ir.render(s, spp=1)


# ---- render arguments --------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"spp": 0}, "^spp"),
    ({"spp": -4}, "^spp"),
    ({"spp": 1.5}, "^spp"),
    ({"spp": True}, "^spp"),
    ({"seed": -1}, "^seed"),
    ({"seed": 0.5}, "^seed"),
    ({"integrator": "photon_mapping"}, "^integrator"),
    ({"aovs": ("depth", "curvature")}, "^aovs"),
], ids=["spp0", "spp-neg", "spp-float", "spp-bool", "seed-neg", "seed-float", "integrator", "aov"])
def test_render_rejects_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ir.render(scene(), **kwargs)


@pytest.mark.parametrize("not_a_scene", [None, "scene.json", {"objects": []}])
def test_render_rejects_non_scene(not_a_scene):
    with pytest.raises(ValueError, match="^scene"):
        ir.render(not_a_scene)


# ---- render leaves the user's tensors alone ----------------------------------------------------------------

def test_render_does_not_modify_inputs():
    mesh = quad(requires_grad=True)
    t = torch.tensor([0.1, -0.05, 0.2], requires_grad=True)
    w = torch.tensor([0.05, 0.1, -0.02], requires_grad=True)
    albedo = torch.tensor([0.6, 0.4, 0.2], requires_grad=True)
    pos = torch.tensor([0.5, 0.5, 3.0], requires_grad=True)
    cam = camera(12, 12)
    E0 = cam.extrinsics.clone()
    obj = ir.Object(mesh, ir.Diffuse(albedo), ir.Pose(ir.Rotation.from_axis_angle(w), t))
    s = ir.Scene([obj], [ir.PointLight(pos, 8.0)], cam)
    before = {k: v.detach().clone() for k, v in s.parameters().items()}
    faces0 = mesh.faces.clone()
    out = ir.render(s, spp=2, seed=0, aovs=("depth", "mask"))
    (out.image.sum() + 0.1 * out.image.square().sum()).backward()
    for k, v in s.parameters().items():
        assert torch.equal(v.detach(), before[k]), k
    assert torch.equal(mesh.vertices.detach(), before["objects.0.mesh.vertices"])
    assert torch.equal(t.detach(), before["objects.0.pose.translation"])
    assert torch.equal(mesh.faces, faces0) and torch.equal(cam.extrinsics, E0)
    assert mesh.vertices.is_leaf and t.is_leaf and obj.pose.translation is t and obj.mesh.vertices is mesh.vertices
    for leaf in (mesh.vertices, t, w, albedo, pos):
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all()
    # a second render of the unchanged scene gives the same image: nothing hidden was mutated either
    assert torch.equal(ir.render(s, spp=2, seed=0, aovs=("depth", "mask")).image.detach(), out.image.detach())
