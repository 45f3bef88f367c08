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


# ---- degenerate meshes: what is refused and what is legal --------------------------------------------------

@pytest.mark.parametrize("vertices, faces", [
    ([[0, 0, 0], [0, 0, 0], [0, 0, 0]], [[0, 1, 2]]),                       # one point
    ([[0, 0, 0], [1, 1, 1], [2, 2, 2]], [[0, 1, 2], [2, 1, 0]]),            # one line
    ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 2, 2]]),            # repeated corners
], ids=["coincident", "collinear", "repeated-corners"])
def test_mesh_with_only_zero_area_faces_is_refused(vertices, faces):
    with pytest.raises(ValueError, match="^faces: all 2? ?.*zero area"):
        ir.Mesh(vertices, faces)


def test_legal_degenerate_and_non_manifold_meshes_render():
    """Some zero-area faces, a non-manifold edge (three faces on it, as where CAD parts meet), an open boundary
    and unreferenced vertices are legal: the mesh renders."""
    v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1], [5, 5, 5], [2, 2, 2]])
    faces = [[0, 1, 2], [0, 1, 3], [0, 1, 4], [0, 0, 2], [1, 2, 2]]
    mesh = ir.Mesh(v, faces)
    img = ir.render(ir.Scene([ir.Object(mesh)], [ir.PointLight((0, 0, 3), 5.0)], camera()), spp=2)
    assert bool(torch.isfinite(img).all()) and float(img.max()) > 0


def test_load_mesh_wraps_what_mesh_refuses_with_the_path(tmp_path):
    flat = tmp_path / "line.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match=r"^path: '.*line\.obj': faces: all 1 faces have zero area"):
        ir.load_mesh(flat)
    far = tmp_path / "far.obj"
    far.write_text("v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match=r"^path: '.*far\.obj': vertices: non-finite"):
        ir.load_mesh(far)
    good = tmp_path / "tri.obj"
    good.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    for scale in (0.0, math.nan, math.inf, "2"):
        with pytest.raises(ValueError, match="^scale"):
            ir.load_mesh(good, scale=scale)


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl", "glb"])
def test_load_mesh_truncated_file_names_the_path(tmp_path, fmt):
    import trimesh

    data = trimesh.creation.icosphere(2).export(file_type=fmt)
    data = data.encode() if isinstance(data, str) else data
    path = tmp_path / f"half.{fmt}"
    path.write_bytes(data[:len(data) // 2])
    try:
        mesh = ir.load_mesh(path)  # a text format cut between lines is a smaller, valid mesh
    except ValueError as exc:
        assert str(exc).startswith("path: ") and str(path) in str(exc) and "\n" not in str(exc)
    else:
        assert 0 < mesh.num_faces < 320


# ---- JSON edge cases ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ('{"fx": 10, "fy": 10, "cx": 8, "cy": 8, "width": NaN, "height": 16}', r"^camera\.width"),
    ('{"fx": 10, "fy": 10, "cx": 8, "cy": 8, "width": Infinity, "height": 16}', r"^camera\.width"),
    ('{"fx": 1e39, "fy": 10, "cx": 8, "cy": 8, "width": 16, "height": 16}', r"^camera\.fx"),
    ('{"fx": 10, "fy": 10, "cx": 8, "cy": 8, "width": 16, "height": 16, "extrinsics": "eye"}',
     r"^camera\.extrinsics"),
    ('[]', r"^camera: .*empty list"),
    ('[' * 50000 + ']' * 50000, r"^camera: .*nested too deeply"),
], ids=["width-nan", "width-inf", "fx-overflow", "extrinsics-string", "empty-list", "deep"])
def test_camera_json_edge_cases(tmp_path, text, match):
    path = tmp_path / "camera.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        ir.Camera.load(path)


def test_json_unknown_keys_warn_and_are_ignored():
    with pytest.warns(UserWarning, match=r"^camera: ignoring unknown keys \['distortion'\]"):
        ir.Camera.from_json({**GOOD_CAMERA, "distortion": [0.1, 0.0]})
    with pytest.warns(UserWarning, match=r"^init: ignoring unknown keys \['q'\]"):
        ir.Pose.from_json({"R": EYE3, "t": [0, 0, 1], "q": 1}, "init")
    from invrender.scene.light import parse_light

    with pytest.warns(UserWarning, match=r"^light: ignoring unknown keys \['intensty'\]"):
        parse_light({"type": "point", "position": [0, 0, 1], "intensty": 3})


def test_pose_json_must_be_one_pose():
    with pytest.raises(ValueError, match=r"^pose\.R: expected one 3x3"):
        ir.Pose.from_json({"R": [EYE3, EYE3], "t": [0, 0, 1]})
    with pytest.raises(ValueError, match=r"^pose\.t: expected one vector"):
        ir.Pose.from_json({"R": EYE3, "t": [[0, 0, 1]]})
    with pytest.raises(ValueError, match=r"^pose\.t: holds numbers beyond float32"):
        ir.Pose.from_json({"R": EYE3, "t": [0, 0, 10**400]})


@pytest.mark.parametrize("data, match", [
    ({"type": ["point"], "position": [0, 0, 1]}, r"^light\.type"),
    ([[{"type": "point", "position": [0, 0, 1]}]], r"^light: .*list inside the list"),
    ([{"type": "point", "position": [0, 0, 1]}, {"type": "point"}], r"^light\[1\]: a point light needs"),
    ({"type": "point", "position": [0, 0, 1], "intensity": [[[1.0, 1.0, 1.0]]]}, r"^light\.intensity"),
    ({"type": "directional", "direction": [1e-20, 0, 0]}, r"^light\.direction: .*non-zero"),
    ({"type": "environment", "radiance": -1}, r"^light\.radiance: must be >= 0"),
], ids=["type-list", "nested-list", "second-light", "intensity-texture", "direction-tiny", "radiance-negative"])
def test_light_json_rejects(data, match):
    from invrender.scene.light import parse_light

    with pytest.raises(ValueError, match=match):
        parse_light(data)


# ---- materials, objects, scenes, rotations -----------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"roughness": [0.5, 0.5]}, "^roughness"),
    ({"roughness": 0.0}, "^roughness"),
    ({"roughness": torch.rand(4, 4, 3)}, "^roughness"),
    ({"metallic": 1.5}, "^metallic"),
    ({"specular": 13.0}, "^specular"),
    ({"base_color": 1.5}, "^base_color"),
], ids=["roughness-2", "roughness-0", "roughness-rgb-texture", "metallic", "specular", "base-color"])
def test_microfacet_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ir.Microfacet(**kwargs)


def test_texture_needs_uv():
    with pytest.raises(ValueError, match="^material: its albedo texture needs a mesh with uv"):
        ir.Object(quad(), ir.Diffuse(torch.rand(4, 4, 3)))
    with pytest.raises(ValueError, match="^material: its roughness texture"):
        ir.Object(quad(), ir.Microfacet(0.5, roughness=torch.rand(4, 4, 1) * 0.5 + 0.5))


def test_point_and_sun_light_take_no_texture():
    with pytest.raises(ValueError, match="^intensity"):
        ir.PointLight((0, 0, 1), torch.rand(2, 2, 3))
    with pytest.raises(ValueError, match="^irradiance"):
        ir.DirectionalLight((0, 0, -1), torch.rand(2, 2, 3))


@pytest.mark.parametrize("args, match", [
    ((None, [], camera()), "^objects"),
    (([ir.Object(quad())], None, camera()), "^lights"),
    (([ir.Object(quad())], [], ir.Object(quad())), "^camera"),
    (([ir.Object(quad())], [], None), "^camera"),
], ids=["objects-none", "lights-none", "camera-object", "camera-none"])
def test_scene_rejects_non_lists(args, match):
    with pytest.raises(ValueError, match=match):
        ir.Scene(*args)


def test_rotation_param_shape():
    with pytest.raises(ValueError, match="^param"):
        ir.Rotation("axis_angle", torch.zeros(4))
    with pytest.raises(ValueError, match="^param"):
        ir.Rotation("matrix", [[1, 0, 0], [0, 1, 0], [0, 0, 1]])


def test_look_at_overflow():
    with pytest.raises(ValueError, match="^fov_y_deg: .*too narrow"):
        ir.Camera.look_at((0, 0, 3), (0, 0, 0), fov_y_deg=1e-300)
    with pytest.raises(ValueError, match="^eye: too far"):
        ir.Camera.look_at((3e38, 3e38, 3e38), (0, 0, 0), up=(0, 0, 1))
    with pytest.raises(ValueError, match="^width"):
        ir.Camera.look_at((0, 0, 3), (0, 0, 0), width="256")
    with pytest.raises(ValueError, match="^fov_y_deg"):
        ir.Camera.look_at((0, 0, 3), (0, 0, 0), fov_y_deg="40")
    with pytest.raises(ValueError, match="^near"):
        ir.Camera(10.0, 10.0, 4.0, 4.0, 8, 8, near=math.inf)


def test_gradcheck_rejects_bad_steps():
    for step in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="^step"):
            ir.gradcheck(scene(), "objects.0.pose.translation", spp=1, step=step)
    with pytest.raises(ValueError, match="^seeds"):
        ir.gradcheck(scene(), "objects.0.pose.translation", spp=1, seeds=2.5)


# ---- memory: absurd sizes are refused with the figure, before any allocation --------------------------------

def test_render_memory_refused_with_the_figure():
    from invrender.scene.checks import check_render_memory

    big = ir.Scene([ir.Object(quad())], [ir.PointLight((0, 0, 3), 5.0)], camera(100000, 100000))
    with pytest.raises(ValueError, match=r"^camera: 100000x100000 pixels at 16 spp needs ~[\d,]+ GiB, more than "
                                         r"the 8 GiB available"):
        check_render_memory(big, 16, available=8 << 30)
    with pytest.raises(ValueError, match=r"^spp: 8x8 pixels at 10000000000 spp needs ~[\d.,]+ GiB"):
        check_render_memory(scene(), 10**10, available=8 << 30)
    assert check_render_memory(scene(), 16, available=8 << 30) < 1 << 30   # a small render passes


def test_ir_render_refuses_an_absurd_size_before_allocating():
    big = ir.Scene([ir.Object(quad())], [ir.PointLight((0, 0, 3), 5.0)], camera(100000, 100000))
    with pytest.raises(ValueError, match=r"^camera: 100000x100000 pixels at 16 spp needs ~[\d,]+ GiB"):
        ir.render(big, spp=16)


def test_render_memory_model_grows_with_what_is_kept():
    from invrender.scene.checks import render_memory_bytes

    base = render_memory_bytes(1, 512, 512, 16)
    assert render_memory_bytes(1, 512, 512, 64) > base                      # the replay record per sample
    assert render_memory_bytes(2, 512, 512, 16) > base                      # views
    assert render_memory_bytes(1, 512, 512, 16, lights=8) > base            # a visibility flag per light
    assert render_memory_bytes(1, 512, 512, 16, aovs=("normal",)) > base
    assert render_memory_bytes(1, 512, 512, 16, grad=True) > 10 * base      # a backward chunk's graph
    # the model against the peak resident size measured (forward, 1024^2 at 16 spp, one light: 177 MiB)
    assert 150 << 20 < render_memory_bytes(1, 1024, 1024, 16) < 210 << 20


def test_memory_check_can_be_switched_off(monkeypatch):
    from invrender.scene.checks import check_render_memory

    monkeypatch.setenv("INVRENDER_MEMORY_CHECK", "0")
    big = ir.Scene([ir.Object(quad())], [ir.PointLight((0, 0, 3), 5.0)], camera(100000, 100000))
    assert check_render_memory(big, 16, available=1) > 1 << 39


def test_available_memory_from_meminfo_cgroup_and_sysconf(tmp_path):
    from invrender.scene.checks import available_memory_bytes

    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       32000000 kB\nMemFree:  1000 kB\nMemAvailable:   2000000 kB\n")
    none = tmp_path / "no-cgroup"
    assert available_memory_bytes(meminfo, none) == 2000000 * 1024
    cgroup = tmp_path / "cgroup"
    cgroup.mkdir()
    (cgroup / "memory.max").write_text("1073741824\n")
    (cgroup / "memory.current").write_text("536870912\n")
    assert available_memory_bytes(meminfo, cgroup) == 536870912             # the cgroup leaves less
    (cgroup / "memory.max").write_text("max\n")
    assert available_memory_bytes(meminfo, cgroup) == 2000000 * 1024
    fallback = available_memory_bytes(tmp_path / "missing", none)          # os.sysconf's free pages
    assert fallback is None or fallback > 0
    assert (available_memory_bytes() or 1) > 0


# ---- legal but suspicious scenes: a warning, not a silent black image ---------------------------------------

def sphere_scene(eye=(0, 0, 4), light=(0, 2, 4), target=(0, 0, 0), **kw):
    from invrender.models.primitives import icosphere

    cam = ir.Camera.look_at(eye, target, (0, 1, 0), 50.0, 8, 8)
    return ir.Scene([ir.Object(icosphere(2, 1.0), **kw)], [ir.PointLight(light, 5.0)], cam)


@pytest.mark.parametrize("kwargs, match", [
    ({"eye": (0, 0, 0.3), "target": (0, 0, -1)}, r"^camera: the camera centre lies inside object 0"),
    ({"light": (0.2, 0, 0)}, r"^lights\[0\]: the point light lies inside object 0"),
    ({"target": (0, 0, 8)}, r"^camera: sees no object"),
    ({"eye": (0, 0, 4), "target": (40, 0, 4)}, r"^camera: sees no object"),
], ids=["camera-inside", "light-inside", "looking-away", "looking-aside"])
def test_suspicious_scenes_warn(kwargs, match):
    with pytest.warns(UserWarning, match=match):
        s = sphere_scene(**kwargs)
    assert bool(torch.isfinite(ir.render(s, spp=1)).all())                  # legal: it renders


def test_no_light_and_blind_views_warn():
    with pytest.warns(UserWarning, match="^lights: the scene has no light"):
        ir.Scene([ir.Object(quad())], [], camera())
    t = torch.tensor([[0.0, 0, 0], [0, 0, 10], [0, 0, 0]])                # view 1 puts the quad behind the camera
    with pytest.warns(UserWarning, match=r"^camera: views \[1\] of 3 see no object"):
        ir.Scene([ir.Object(quad(), pose=ir.Pose(translation=t))], [ir.PointLight((0, 0, 3), 5.0)], camera())


def test_ordinary_scenes_do_not_warn():
    import warnings

    from invrender.models.scenes import satellite_on_backdrop, sphere_on_backdrop

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = sphere_scene()
        s.with_pose(0, ir.Pose(translation=[0.0, 0.0, 100.0]))             # with_pose does not check
        for make in (satellite_on_backdrop, sphere_on_backdrop):
            assert make(16, 16).warnings() == []
        # an open surface never counts as enclosing: a camera right above the quad
        ir.Scene([ir.Object(quad())], [ir.PointLight((0, 0, 0.01), 1.0)], camera())


def test_cli_prints_warnings_on_one_line(tmp_path, capsys):
    import warnings

    from invrender.cli import main

    (tmp_path / "tri.obj").write_text("v -1 -1 0\nv 1 -1 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "camera.json").write_text(json.dumps({**GOOD_CAMERA, "lens": "fisheye"}))
    (tmp_path / "light.json").write_text(json.dumps({"type": "point", "position": [0, 0, 0.5]}))
    (tmp_path / "pose.json").write_text(json.dumps({"R": EYE3, "t": [0, 0, -3]}))  # behind the camera
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        code = main(["render", "--mesh", str(tmp_path / "tri.obj"), "--camera", str(tmp_path / "camera.json"),
                     "--light", str(tmp_path / "light.json"), "--pose", str(tmp_path / "pose.json"),
                     "--spp", "1", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 0
    assert err == ["invrender render: warning: camera: ignoring unknown keys ['lens'] (expected fx, fy, cx, cy, "
                   "width, height, extrinsics)",
                   "invrender render: warning: camera: sees no object (every object's bounding box lies behind the "
                   "camera or beside the image); the image will show only the background"], err


def test_pose_init_filling_the_view_is_in_view():
    """A close-up in which the object covers the whole image, every vertex outside it, is a legal start."""
    from invrender.tasks.pose import check_in_view

    cam = camera(16, 16)
    big = 50 * quad().vertices.double()                                  # 100 m across, 3 m from the camera
    check_in_view(ir.Pose(), cam, big)
    with pytest.raises(ValueError, match="^init: .*behind"):
        check_in_view(ir.Pose(translation=[0.0, 0.0, 10.0]), cam, big)
    with pytest.raises(ValueError, match="^init: .*out of view"):
        check_in_view(ir.Pose(translation=[500.0, 0.0, 0.0]), cam, big)


@pytest.mark.parametrize("width", [2**64, 1 << 21])
def test_camera_refuses_an_absurd_image_size(width):
    """A size past 2^20 pixels a side (hypothesis found 2^64 as the float 1.8446744073709552e+19 in a camera
    JSON: it passed as an integer and overflowed deep in the scene checks) is refused naming the field."""
    with pytest.raises(ValueError, match=r"^width: expected at most 1,048,576 pixels"):
        ir.Camera(20.0, 20.0, 8.0, 8.0, width, 16)
    with pytest.raises(ValueError, match=r"^camera.width: expected at most"):
        ir.Camera.from_json({"fx": 20.0, "fy": 20.0, "cx": 8.0, "cy": 8.0, "width": float(width), "height": 16},
                            "camera")
