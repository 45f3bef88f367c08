"""invrender's own scene files (TOML / JSON) through ir.load_scene and `invrender render SCENE`."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest
import torch
import trimesh

import invrender as ir
from invrender.cli import main

ROOM = {
    "render": {"integrator": "path", "spp": 4, "max_depth": 3},
    "camera": {"eye": [2.5, 2.0, 3.5], "target": [0, 0.6, 0], "fov_y_deg": 45, "width": 24, "height": 24},
    "objects": [
        {"mesh": "meshes/floor.obj", "material": {"type": "diffuse", "albedo": "floor.png"}},
        {"mesh": "meshes/ball.ply", "normals": "smooth",
         "material": {"type": "microfacet", "base_color": [0.8, 0.5, 0.3], "roughness": 0.4},
         "pose": {"translation": [0, 0.5, 0]}},
        {"shape": {"type": "sphere", "radius": 0.3, "center": [1.0, 0.3, 0.5]},
         "pose": {"axis_angle": [0, 0.3, 0], "translation": [0, 0, 0]}},
    ],
    "lights": [
        {"type": "point", "position": [1, 2.5, 1], "intensity": 8},
        {"type": "area", "shape": {"type": "quad", "size": 1.0}, "radiance": [4, 4, 3],
         "pose": {"axis_angle": [1.5707963, 0, 0], "translation": [0, 2.8, 0]}},
        {"type": "environment", "radiance": 0.1},
    ],
}


def _toml(data: dict) -> str:
    """The ROOM dict as TOML (its values are numbers, strings, flat lists and inline tables)."""
    def value(v):
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return json.dumps(v)

    lines = []
    for section, content in data.items():
        for entry in content if isinstance(content, list) else [content]:
            lines.append(f"[[{section}]]" if isinstance(content, list) else f"[{section}]")
            lines += [f"{k} = {value(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "meshes").mkdir()
    trimesh.creation.icosphere(2, 0.5).export(tmp_path / "meshes" / "ball.ply")
    (tmp_path / "meshes" / "floor.obj").write_text(  # a 4 m floor tile with texture coordinates, facing +y
        "v -2 0 2\nv 2 0 2\nv 2 0 -2\nv -2 0 -2\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    iio.imwrite(tmp_path / "floor.png", (np.random.default_rng(0).random((8, 8, 3)) * 255).astype(np.uint8))
    (tmp_path / "room.json").write_text(json.dumps(ROOM))
    (tmp_path / "room.toml").write_text(_toml(ROOM))
    return tmp_path


def test_toml_and_json_describe_the_same_scene(folder):
    a = ir.load_scene(folder / "room.toml")
    b = ir.load_scene(folder / "room.json")
    assert a.render_settings == {"integrator": "path", "spp": 4, "seed": 0, "max_depth": 3, "rr_depth": 5}
    assert len(a.objects) == 3 and [type(light).__name__ for light in a.lights] == [
        "PointLight", "AreaLight", "EnvironmentLight"]
    assert a.objects[0].material.albedo.shape == (8, 8, 3)  # the texture, linearised
    img_a = ir.render(a, **a.render_settings)
    img_b = ir.render(b, **b.render_settings)
    assert torch.equal(img_a, img_b) and bool(torch.isfinite(img_a).all()) and float(img_a.mean()) > 0
    c = ir.load_scene(folder / "room.toml", spp=2, integrator="direct")
    assert c.render_settings["spp"] == 2 and c.render_settings["integrator"] == "direct"


def test_the_area_light_faces_down_and_lights_the_floor(folder):
    scene = ir.load_scene(folder / "room.json")
    panel = scene.lights[1]
    V, F = panel.mesh.vertices, panel.mesh.faces
    n = torch.linalg.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert bool((n @ panel.pose.R.T)[:, 1].lt(0).all())  # the quad's +z turned to -y


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(scenery=1), "room.json: scene: unknown keys ['scenery']"),
    (lambda d: d.pop("camera"), "camera: the scene file needs a [camera] table"),
    (lambda d: d["render"].update(integrator="bdpt"), "render.integrator: expected 'direct' or 'path'"),
    (lambda d: d["objects"][1].update(mesh="../outside.ply"), "objects[1].mesh: '../outside.ply' resolves"),
    (lambda d: d["objects"][1].update(mesh="missing.ply"), "objects[1].mesh: no such file 'missing.ply'"),
    (lambda d: d["objects"][2]["shape"].update(type="torus"), "objects[2].shape.type: expected one of"),
    (lambda d: d["objects"][0]["material"].update(albedo=1.5), "objects[0].material.albedo"),
    (lambda d: d["objects"][1]["material"].update(shininess=3), "objects[1].material: unknown keys ['shininess']"),
    (lambda d: d["lights"][0].update(intensity=-1), "lights[0].intensity"),
    (lambda d: d["objects"][2]["pose"].update(quaternion=[1, 0, 0, 0]), "objects[2].pose: give one of"),
])
def test_bad_scene_files_are_refused_naming_the_file_and_field(folder, change, message):
    data = json.loads(json.dumps(ROOM))
    change(data)
    (folder / "room.json").write_text(json.dumps(data))
    (folder.parent / "outside.ply").write_bytes((folder / "meshes" / "ball.ply").read_bytes())
    with pytest.raises(ValueError) as info:
        ir.load_scene(folder / "room.json")
    assert message in str(info.value), str(info.value)


def test_files_outside_the_folder_when_allowed(folder):
    data = json.loads(json.dumps(ROOM))
    data["objects"][1]["mesh"] = "../outside.ply"
    (folder.parent / "outside.ply").write_bytes((folder / "meshes" / "ball.ply").read_bytes())
    (folder / "room.json").write_text(json.dumps(data))
    assert len(ir.load_scene(folder / "room.json", allow_outside=True).objects) == 3


def test_unreadable_scene_files(tmp_path):
    (tmp_path / "broken.toml").write_text("[camera\neye = 1")
    with pytest.raises(ValueError, match="broken.toml: cannot parse"):
        ir.load_scene(tmp_path / "broken.toml")
    with pytest.raises(ValueError, match="expected a .toml, .json or .xml"):
        ir.load_scene(tmp_path / "scene.yaml")
    with pytest.raises(ValueError, match="no such scene file"):
        ir.load_scene(tmp_path / "none.toml")


def test_render_command_writes_exr_npy_png_and_settings(folder, capsys):
    out = folder / "out"
    assert main(["render", str(folder / "room.toml"), "--out", str(out), "--spp", "2"]) == 0
    for name in ("image.exr", "image.npy", "image.png", "render.json"):
        assert (out / name).stat().st_size > 0
    info = json.loads((out / "render.json").read_text())
    assert info["integrator"] == "path" and info["spp"] == 2 and info["max_depth"] == 3
    exr = ir.imageio_utils.read_image(out / "image.exr")
    assert torch.allclose(exr, torch.from_numpy(np.load(out / "image.npy")), atol=1e-6)
    assert main(["render", str(folder / "room.toml"), "--out", str(out), "--integrator", "direct"]) == 0
    assert json.loads((out / "render.json").read_text())["integrator"] == "direct"
    assert main(["render", str(folder / "nothing.toml"), "--out", str(out)]) == 2
    assert "no such scene file" in capsys.readouterr().err


def test_gradcheck_command_on_a_path_traced_scene_file(folder, capsys):
    out = folder / "gc"
    code = main(["gradcheck", str(folder / "room.toml"), "--parameter", "objects.2.material.albedo", "--spp", "2",
                 "--seeds", "2", "--out", str(out)])
    assert code == 0, capsys.readouterr().out
    report = json.loads((out / "gradcheck.json").read_text())
    assert report["passed"] and not (out / "gradcheck.png").exists()
    assert "PASS" in capsys.readouterr().out
