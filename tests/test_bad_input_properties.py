"""Property-based hostile input (hypothesis): every loader and constructor of the scene model, and the command
line's JSON inputs, either accepts what it is given or refuses it with one line that names the field (a
ValueError; exit code 2 on the command line). Nothing else may escape: no traceback from deep inside torch,
numpy, trimesh or json.

Examples are kept few (FAST) so that the whole file runs in seconds; the strategies aim at the edges
(NaN, infinities, numbers beyond float32, wrong shapes and types, truncated and corrupted files)."""

import contextlib
import io
import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import invrender as ir
import invrender.cli as cli
from invrender.scene import checks
from invrender.scene.light import parse_light

FAST = settings(max_examples=40, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

pytestmark = pytest.mark.filterwarnings("ignore::invrender.scene.checks.SceneWarning")


def refusal(call, *fields: str) -> str | None:
    """Run `call`; None when it succeeds, its message when it raises a one-line ValueError that starts with one
    of `fields` (followed by '.', ':', '[' or ' '). Any other exception fails the test."""
    try:
        call()
    except ValueError as exc:
        msg = str(exc)
        assert "\n" not in msg, msg
        assert "Traceback" not in msg, msg
        pattern = "^(" + "|".join(re.escape(f) for f in fields) + r")[.:\[ ,]"
        assert re.match(pattern, msg), f"{msg!r} names none of {fields}"
        return msg
    return None


# ---- strategies -------------------------------------------------------------------------------------------------

EDGE_FLOATS = st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e-45, 1e-30, 1e30, 3.5e38, -3.5e38, 1e300, math.nan,
                               math.inf, -math.inf])
FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), EDGE_FLOATS,
                   st.integers(-(10**40), 10**40))
JSON_SCALARS = st.one_of(st.none(), st.booleans(), FLOATS, st.text(max_size=4))
JSON_VALUES = st.recursive(JSON_SCALARS, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=10)


def vectors(n: int) -> st.SearchStrategy:
    """Lists of n numbers, edge values included, or a JSON value of any other kind."""
    return st.one_of(st.lists(FLOATS, min_size=n, max_size=n), st.lists(st.floats(-10, 10), min_size=n, max_size=n),
                     JSON_VALUES)


def matrices(n: int) -> st.SearchStrategy:
    return st.one_of(st.lists(st.lists(FLOATS, min_size=n, max_size=n), min_size=n, max_size=n),
                     st.lists(st.lists(st.floats(-2, 2), min_size=n, max_size=n), min_size=n, max_size=n),
                     vectors(n))


def rotation_matrix(wxyz) -> list:
    return ir.Rotation.from_quaternion(torch.tensor(wxyz, dtype=torch.float64)).matrix.tolist()


UNIT_QUATERNIONS = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(x * x for x in q) > 0.1)


# ---- camera JSON ------------------------------------------------------------------------------------------------

GOOD_CAMERA = {"fx": 20.0, "fy": 20.0, "cx": 8.0, "cy": 8.0, "width": 16, "height": 16}
CAMERA_VALUES = {"fx": FLOATS, "fy": FLOATS, "cx": FLOATS, "cy": FLOATS, "width": st.one_of(st.integers(), FLOATS),
                 "height": st.one_of(st.integers(), FLOATS), "extrinsics": matrices(4)}


@st.composite
def camera_json(draw) -> tuple[dict, str | None]:
    """A camera JSON object with one field replaced, removed, or an unknown one added -> (data, changed field)."""
    data = dict(GOOD_CAMERA)
    field = draw(st.sampled_from(sorted(CAMERA_VALUES)))
    action = draw(st.sampled_from(["value", "json", "remove", "extra"]))
    if action == "remove":
        data.pop(field, None)
    elif action == "extra":
        data[draw(st.text(max_size=6))] = draw(JSON_VALUES)
        field = None
    else:
        data[field] = draw(CAMERA_VALUES[field] if action == "value" else JSON_VALUES)
    return data, field


@FAST
@given(camera_json())
def test_camera_json_works_or_names_the_field(case):
    data, field = case
    cam = None

    def load():
        nonlocal cam
        cam = ir.Camera.from_json(data)

    msg = refusal(load, "camera")
    if msg is None:
        assert cam.width >= 1 and cam.height >= 1
        assert all(math.isfinite(float(getattr(cam, k))) for k in ("fx", "fy", "cx", "cy"))
        assert float(cam.fx) > 0 and float(cam.fy) > 0 and bool(torch.isfinite(cam.extrinsics).all())
    elif field is not None and field in data:  # one bad value: the message names it
        assert msg.startswith(f"camera.{field}"), msg


@FAST
@given(JSON_VALUES)
def test_camera_file_of_any_json_works_or_names_the_camera(tmp_path_factory, value):
    path = tmp_path_factory.mktemp("cam") / "camera.json"
    path.write_text(json.dumps(value))
    refusal(lambda: ir.Camera.load(path), "camera")


# ---- pose JSON ----------------------------------------------------------------------------------------------------

@st.composite
def pose_json(draw) -> tuple[dict, str | None]:
    data = {"R": rotation_matrix(draw(UNIT_QUATERNIONS)), "t": draw(st.lists(st.floats(-5, 5), min_size=3,
                                                                              max_size=3))}
    field = draw(st.sampled_from(["R", "t", None]))
    if field == "R":
        data["R"] = draw(matrices(3))
    elif field == "t":
        data["t"] = draw(vectors(3))
    elif draw(st.booleans()):
        data[draw(st.text(max_size=4))] = draw(JSON_VALUES)
    return data, field


@FAST
@given(pose_json())
def test_pose_json_works_or_names_the_field(case):
    data, field = case
    out = []
    msg = refusal(lambda: out.append(ir.Pose.from_json(data, "init")), "init")
    if msg is None:
        R = out[0].R.double()
        assert torch.allclose(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-3)
        assert bool(torch.isfinite(out[0].translation).all())
    elif field is not None and field in data:
        assert msg.startswith(f"init.{field}"), msg


@FAST
@given(UNIT_QUATERNIONS, st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3))
def test_every_valid_pose_json_loads(wxyz, t):
    pose = ir.Pose.from_json(json.loads(json.dumps({"R": rotation_matrix(wxyz), "t": t})))
    assert torch.allclose(pose.translation, torch.tensor(t, dtype=torch.float32))


# ---- light JSON ---------------------------------------------------------------------------------------------------

LIGHT_FIELDS = {"point": ("position", "intensity"), "directional": ("direction", "irradiance"),
                "environment": ("radiance",)}
GOOD_LIGHTS = {"point": {"type": "point", "position": [0, 0, 3], "intensity": 5.0},
               "directional": {"type": "directional", "direction": [0, 0, -1], "irradiance": 2.0},
               "environment": {"type": "environment", "radiance": [0.1, 0.2, 0.3]}}


@st.composite
def light_json(draw) -> tuple[dict, str | None]:
    kind = draw(st.sampled_from(sorted(GOOD_LIGHTS)))
    data = dict(GOOD_LIGHTS[kind])
    field = draw(st.sampled_from([*LIGHT_FIELDS[kind], "type"]))
    if field == "type":
        data["type"] = draw(st.one_of(JSON_VALUES, st.sampled_from(["spot", "Point", ""])))
    else:
        data[field] = draw(st.one_of(vectors(3), FLOATS, JSON_VALUES))
    return data, field


@FAST
@given(st.lists(light_json(), min_size=1, max_size=3), st.booleans())
def test_light_json_works_or_names_the_field(cases, as_list):
    data = [d for d, _ in cases] if as_list else cases[0][0]
    out = []
    msg = refusal(lambda: out.append(parse_light(data)), "light")
    if msg is None:
        for light in out[0]:
            assert all(bool(torch.isfinite(v).all()) for v in light.parameters().values())
    elif not as_list:
        field = cases[0][1]
        assert msg.startswith(f"light.{field}") or msg.startswith("light: a "), msg


@FAST
@given(JSON_VALUES)
def test_light_json_of_any_shape(value):
    refusal(lambda: parse_light(value), "light")


# ---- meshes -------------------------------------------------------------------------------------------------------

@FAST
@given(st.integers(1, 6), st.integers(0, 6), st.data())
def test_mesh_works_or_names_the_argument(V, F, data):
    vertices = data.draw(st.one_of(
        st.lists(st.lists(st.floats(-3, 3), min_size=3, max_size=3), min_size=V, max_size=V),
        st.lists(st.lists(FLOATS, min_size=3, max_size=3), min_size=V, max_size=V),
        st.just([[0.0, 0.0, 0.0]] * V),                                          # all in one point
        st.just([[float(i), 2.0 * i, -float(i)] for i in range(V)]),            # all on one line
        JSON_VALUES))
    faces = data.draw(st.one_of(st.lists(st.lists(st.integers(-1, V), min_size=3, max_size=3), min_size=F,
                                         max_size=F), JSON_VALUES))
    out = []
    msg = refusal(lambda: out.append(ir.Mesh(vertices, faces)), "vertices", "faces")
    if msg is None:
        mesh = out[0]
        assert mesh.faces.min() >= 0 and mesh.faces.max() < mesh.vertices.shape[0]
        assert bool(torch.isfinite(mesh.vertices).all())
        tri = mesh.vertices.double()[mesh.faces]
        assert float(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1).max()) > 0


def _mesh_files() -> dict[str, bytes]:
    """A textured box in each format load_mesh reads, as the bytes of a file."""
    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(0).random((len(box.vertices), 2)))
    files = {"box.obj": box.export(file_type="obj"), "ascii.ply": box.export(file_type="ply", encoding="ascii"),
             "binary.ply": box.export(file_type="ply"), "binary.stl": box.export(file_type="stl"),
             "ascii.stl": trimesh.exchange.stl.export_stl_ascii(box), "box.glb": box.export(file_type="glb")}
    return {k: v.encode() if isinstance(v, str) else v for k, v in files.items()}


MESH_FILES = _mesh_files()


@FAST
@given(st.sampled_from(sorted(MESH_FILES)), st.data())
def test_truncated_or_corrupted_mesh_file_works_or_names_the_path(tmp_path_factory, name, data):
    blob = bytearray(MESH_FILES[name])
    cut = data.draw(st.integers(0, len(blob)))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(blob) - 1), st.integers(0, 255)), max_size=6))
    for i, b in flips:
        blob[i] = b
    path = tmp_path_factory.mktemp("mesh") / name
    path.write_bytes(bytes(blob[:cut]))
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        msg = refusal(lambda: out.append(ir.load_mesh(path)), "path")
    if msg is not None:
        assert str(path) in msg, msg
    else:
        assert out[0].num_faces >= 1 and bool(torch.isfinite(out[0].vertices).all())


# ---- cameras, poses, lights and materials from Python -------------------------------------------------------------

@FAST
@given(FLOATS, FLOATS, FLOATS, FLOATS, st.one_of(st.integers(-2, 10**7), FLOATS),
       st.one_of(st.integers(-2, 10**7), FLOATS), st.one_of(st.none(), matrices(4)))
def test_camera_constructor(fx, fy, cx, cy, width, height, extrinsics):
    refusal(lambda: ir.Camera(fx, fy, cx, cy, width, height, extrinsics), "fx", "fy", "cx", "cy", "width",
            "height", "extrinsics")


@FAST
@given(vectors(3), vectors(3), vectors(3), FLOATS, st.one_of(st.integers(-1, 64), JSON_SCALARS))
def test_look_at(eye, target, up, fov, size):
    refusal(lambda: ir.Camera.look_at(eye, target, up, fov, size, size), "eye", "target", "up", "fov_y_deg",
            "width", "height")


@FAST
@given(st.sampled_from(["from_quaternion", "from_axis_angle", "from_gibbs", "from_matrix"]), st.data())
def test_rotation_constructors(kind, data):
    value = data.draw(matrices(3) if kind == "from_matrix" else vectors(4 if kind == "from_quaternion" else 3))
    field = {"from_quaternion": "wxyz", "from_axis_angle": "v", "from_gibbs": "q", "from_matrix": "R"}[kind]
    out = []
    if refusal(lambda: out.append(getattr(ir.Rotation, kind)(value).matrix), field) is None:
        R = out[0].double()
        if bool(torch.isfinite(R).all()):
            assert torch.allclose(R.mT @ R, torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-3)


@FAST
@given(vectors(3), st.one_of(FLOATS, vectors(3), JSON_VALUES), vectors(3), st.one_of(FLOATS, vectors(3)))
def test_light_constructors(position, intensity, direction, radiance):
    refusal(lambda: ir.PointLight(position, intensity), "position", "intensity")
    refusal(lambda: ir.DirectionalLight(direction, intensity), "direction", "irradiance")
    refusal(lambda: ir.EnvironmentLight(radiance), "radiance")


@FAST
@given(st.one_of(FLOATS, vectors(3)), st.one_of(FLOATS, vectors(2)), FLOATS, FLOATS)
def test_material_constructors(color, roughness, metallic, specular):
    refusal(lambda: ir.Diffuse(color), "albedo")
    refusal(lambda: ir.Microfacet(color, roughness, metallic, specular), "base_color", "roughness", "metallic",
            "specular")


# ---- scenes ---------------------------------------------------------------------------------------------------------

def quad() -> ir.Mesh:
    return ir.Mesh(torch.tensor([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]),
                   torch.tensor([[0, 1, 2], [0, 2, 3]]))


def small_camera(size: int = 8, eye=(0, 0, 3)) -> ir.Camera:
    return ir.Camera.look_at(eye, (0, 0, 0), (0, 1, 0), 60.0, size, size)


THINGS = st.sampled_from(["object", "batched-object", "light", "camera", "camera-9", "mesh", "pose", "none",
                          "string", "number"])


def thing(name: str):
    return {"object": lambda: ir.Object(quad()),
            "batched-object": lambda: ir.Object(quad(), pose=ir.Pose(translation=torch.zeros(2, 3))),
            "light": lambda: ir.PointLight((0, 0, 3), 5.0), "camera": small_camera, "camera-9": lambda: small_camera(9),
            "mesh": quad, "pose": ir.Pose, "none": lambda: None, "string": lambda: "scene.json",
            "number": lambda: 1.0}[name]()


@FAST
@given(st.lists(THINGS, max_size=3), st.lists(THINGS, max_size=3), st.one_of(THINGS, st.lists(THINGS, max_size=3)))
def test_scene_works_or_names_the_part(objects, lights, camera):
    objs, lits = [thing(o) for o in objects], [thing(x) for x in lights]
    cam = [thing(c) for c in camera] if isinstance(camera, list) else thing(camera)
    refusal(lambda: ir.Scene(objs, lits, cam), "objects", "lights", "camera", "scene", "pose")


# ---- the command line's JSON inputs ---------------------------------------------------------------------------------

class Accepted(Exception):
    """Raised in place of rendering: the command accepted its inputs."""


def run_cli(argv: list[str], available: int = 16 << 30) -> tuple[int | str, str]:
    """cli.main(argv) with rendering stubbed out and `available` bytes of memory -> (exit code, or "accepted";
    stderr)."""
    def no_render(*args, **kwargs):
        raise Accepted

    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        mp.setattr(cli, "render", no_render)
        mp.setattr(checks, "available_memory_bytes", lambda: available)
        try:
            code = cli.main(argv)
        except Accepted:
            code = "accepted"
    return code, err.getvalue()


@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    (d / "tri.obj").write_text("v -1 -1 0\nv 1 -1 0\nv 0 1 0\nf 1 2 3\n")
    (d / "camera.json").write_text(json.dumps(GOOD_CAMERA))
    (d / "light.json").write_text(json.dumps(GOOD_LIGHTS["point"]))
    (d / "pose.json").write_text(json.dumps({"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 3]}))
    return d


CLI_FILES = {"camera": camera_json().map(lambda c: c[0]), "light": light_json().map(lambda c: c[0]),
             "pose": pose_json().map(lambda c: c[0])}


@FAST
@given(st.sampled_from(sorted(CLI_FILES)), st.data())
def test_cli_json_inputs_work_or_exit_2_naming_the_file(cli_dir, tmp_path_factory, which, data):
    content = data.draw(st.one_of(CLI_FILES[which].map(json.dumps), JSON_VALUES.map(json.dumps),
                                  st.binary(max_size=40).map(lambda b: b.decode("latin-1"))))
    path = tmp_path_factory.mktemp("json") / f"{which}.json"
    path.write_text(content, encoding="utf-8")
    files = {k: str(cli_dir / f"{k}.json") for k in CLI_FILES}
    files[which] = str(path)
    argv = ["render", "--mesh", str(cli_dir / "tri.obj"), "--camera", files["camera"], "--light", files["light"],
            "--pose", files["pose"], "--spp", "1", "--out", str(tmp_path_factory.mktemp("out"))]
    code, err = run_cli(argv)
    lines = err.strip().splitlines()
    assert "Traceback" not in err and all(re.match(r"^invrender render: (error|warning): ", x) for x in lines), err
    if code != "accepted":
        errors = [x for x in lines if x.startswith("invrender render: error: ")]
        assert code == 2 and len(errors) == 1, (code, err)
        assert re.match(rf"^invrender render: error: {which}[.:\[ ]", errors[0]), errors[0]


@pytest.mark.parametrize("argv, field", [
    (["render", "--size", "0"], "size"),
    (["render", "--size", "100000"], "camera"),
    (["render", "--size", "8", "--spp", "0"], "spp"),
    (["render", "--size", "8", "--spp", "-3"], "spp"),
    (["render", "--size", "8", "--spp", "1000000000000"], "spp"),
    (["render", "--size", "8", "--seed", "-1"], "seed"),
    (["gradcheck", "--size", "8", "--seeds", "1"], "seeds"),
    (["gradcheck", "--size", "8", "--step", "nan"], "step"),
    (["gradcheck", "--size", "8", "--step", "-0.1"], "step"),
], ids=["size0", "size-huge", "spp0", "spp-neg", "spp-huge", "seed-neg", "seeds1", "step-nan", "step-neg"])
def test_cli_arguments_exit_2_naming_the_option(tmp_path, argv, field):
    code, err = run_cli([*argv, "--out", str(tmp_path)])
    assert code == 2 and len(err.strip().splitlines()) == 1, (code, err)
    assert re.match(rf"^invrender \w+: error: {field}: ", err), err


def test_cli_refuses_a_huge_camera_with_the_figure(cli_dir, tmp_path):
    (tmp_path / "big.json").write_text(json.dumps({**GOOD_CAMERA, "width": 100000, "height": 100000}))
    code, err = run_cli(["render", "--mesh", str(cli_dir / "tri.obj"), "--camera", str(tmp_path / "big.json"),
                         "--light", str(cli_dir / "light.json"), "--out", str(tmp_path / "out")])
    assert code == 2
    assert re.match(r"^invrender render: error: camera: 100000x100000 pixels at 16 spp needs ~[\d,.]+ GiB, "
                    r"more than the 16 GiB available", err), err


# ---- what is accepted renders -----------------------------------------------------------------------------------

WIDE = st.one_of(st.floats(-1e6, 1e6), EDGE_FLOATS)


@FAST
@given(st.lists(WIDE, min_size=4, max_size=4), st.lists(WIDE, min_size=3, max_size=3), UNIT_QUATERNIONS,
       st.lists(WIDE, min_size=3, max_size=3), WIDE, st.sampled_from([1e-6, 1e-3, 1.0, 1e3, 1e6]))
def test_accepted_scenes_render_without_nan(K, t, wxyz, light, intensity, scale):
    """Cameras, poses, lights and mesh sizes that the constructors accept render to an image without NaN
    (an intensity near float32's limit may overflow to inf: that is the radiance asked for)."""
    def build():
        cam = ir.Camera(abs(K[0]), abs(K[1]), K[2], K[3], 8, 8)
        mesh = ir.Mesh(scale * quad().vertices, quad().faces)
        pose = ir.Pose(ir.Rotation.from_quaternion(wxyz), t)
        return ir.Scene([ir.Object(mesh, pose=pose)], [ir.PointLight(light, abs(intensity))], cam)

    scenes = []
    if refusal(lambda: scenes.append(build()), "fx", "fy", "cx", "cy", "vertices", "faces", "translation",
               "position", "intensity") is None:
        image = ir.render(scenes[0], spp=1, aovs=("depth", "mask", "normal"))
        for name, value in image.items():
            assert not bool(torch.isnan(value).any()), name


# ---- the geometry behind the scene's warnings -----------------------------------------------------------------------

@FAST
@given(st.lists(st.floats(-6, 6), min_size=3, max_size=3), UNIT_QUATERNIONS,
       st.lists(st.floats(-3, 3), min_size=3, max_size=3), st.lists(st.floats(0.05, 3), min_size=3, max_size=3))
def test_boxes_in_view_never_misses_a_visible_point(eye, wxyz, centre, half):
    """boxes_in_view is conservative: if any point of the box projects into the image, the box is in view."""
    R = ir.Rotation.from_quaternion(wxyz).matrix.double()
    E = torch.eye(4, dtype=torch.float64)
    E[:3, :3], E[:3, 3] = R, -R @ torch.tensor(eye, dtype=torch.float64)
    cam = ir.Camera(12.0, 12.0, 8.0, 6.0, 16, 12, E.float())
    c, h = torch.tensor(centre, dtype=torch.float64), torch.tensor(half, dtype=torch.float64)
    corners = checks.box_corners(torch.stack([c - h, c + h]))
    inside = c + h * (2 * torch.rand(4000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) - 1)
    uv, z = cam.project(torch.cat([inside, corners]).float())
    seen = (z > cam.near) & (uv[:, 0] >= 0) & (uv[:, 0] <= 16) & (uv[:, 1] >= 0) & (uv[:, 1] <= 12)
    if bool(seen.any()):
        assert bool(checks.boxes_in_view(cam, corners[None])[0])


@FAST
@given(st.lists(st.floats(-2, 2), min_size=3, max_size=3))
def test_winding_number_of_a_closed_sphere(p):
    from invrender.models.primitives import icosphere

    sphere = icosphere(2, 1.0)
    r = float(torch.tensor(p).norm())
    w = float(checks.winding_number(sphere.vertices, sphere.faces, torch.tensor([p]))[0])
    if r < 0.9:
        assert abs(w - 1) < 1e-6
    elif r > 1.1:
        assert abs(w) < 1e-6
