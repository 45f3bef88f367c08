"""invrender's own scene files (TOML or JSON, one structure), read into an ir.Scene whose `render_settings`
(integrator, spp, seed, max_depth, rr_depth) ir.render takes as keywords.

The format, every table optional but `camera` and `objects` (lengths in metres, angles in degrees):

    [render]     integrator = "path" | "direct", spp, seed, max_depth, rr_depth
    [camera]     eye, target, up (default [0, 1, 0]), fov_y_deg, width, height      (a look-at camera)
                 or fx, fy, cx, cy, width, height, extrinsics (4x4 world-to-camera)  (the camera JSON)
    [[objects]]  mesh = "file.ply" (relative to the scene file) or shape = {type = "box", size, center} |
                 {type = "sphere", radius, center, subdivisions} | {type = "quad", size} (a square facing +z);
                 normals = "file" | "smooth" | "flat"; scale;
                 material = {type = "diffuse", albedo, two_sided} or {type = "microfacet", base_color,
                 roughness, metallic, specular, two_sided}, each value a number, an RGB list or an image file
                 (a texture: 8-bit sRGB images are linearised, EXR / NPY taken as they are);
                 pose = {R, t} | {axis_angle, translation} | {quaternion (w, x, y, z), translation}
    [[lights]]   the light JSON of the commands ({type = "point", position, intensity}, {type = "directional",
                 direction, irradiance}, {type = "environment", radiance: a number, RGB or an image file}) or
                 {type = "area", mesh | shape, radiance, pose}

Files resolve inside the scene file's folder unless `allow_outside` (scenefiles/paths.py). Every problem raises a
ValueError that starts with the file's name and the field, e.g. "room.toml: objects[1].material.albedo: ...".
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ..imageio_utils import read_image
from ..models.primitives import backdrop, box, icosphere
from ..scene.camera import Camera
from ..scene.light import AreaLight, EnvironmentLight, parse_light
from ..scene.material import Diffuse, Microfacet
from ..scene.mesh import Mesh, load_mesh
from ..scene.pose import Pose, Rotation
from ..scene.scene import Object, Scene
from .paths import resolve_inside

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

RENDER_KEYS = {"integrator": str, "spp": int, "seed": int, "max_depth": int, "rr_depth": int}
RENDER_DEFAULTS = {"integrator": "direct", "spp": 16, "seed": 0, "max_depth": 6, "rr_depth": 5}
MATERIAL_KEYS = {"diffuse": ("albedo", "two_sided"),
                 "microfacet": ("base_color", "roughness", "metallic", "specular", "two_sided")}
CHANNELS = {"albedo": 3, "base_color": 3, "roughness": 1, "metallic": 1, "specular": 1}


def load_invrender_scene(path: Path, allow_outside: bool = False, **params) -> Scene:
    """Read an invrender scene file (.toml or .json, the structure above) -> an ir.Scene with
    `render_settings`; params replace values of its [render] table (spp=4)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: no such scene file {str(p)!r}")
    try:
        text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p.name}: cannot parse: {exc}") from None
    try:
        return _scene(data, p.parent, allow_outside, params)
    except ValueError as exc:
        raise ValueError(f"{p.name}: {exc}") from None


def _table(data, name: str, known) -> dict:
    if not isinstance(data, dict):
        raise ValueError(f"{name}: expected a table (a JSON object), got {type(data).__name__}")
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{name}: unknown keys {unknown} (expected some of {sorted(known)})")
    return data


def _scene(data, base: Path, allow_outside: bool, params: dict) -> Scene:
    _table(data, "scene", ("render", "camera", "objects", "lights"))
    for key in ("camera", "objects"):
        if key not in data:
            raise ValueError(f"{key}: the scene file needs a [{key}] table")
    settings = _render_settings(data.get("render", {}), params)
    camera = _camera(data["camera"])
    objects = data["objects"]
    if not isinstance(objects, list) or not objects:
        raise ValueError("objects: expected a non-empty list of objects ([[objects]] tables)")
    objs = [_object(o, f"objects[{i}]", base, allow_outside) for i, o in enumerate(objects)]
    lights_data = data.get("lights", [])
    if not isinstance(lights_data, list):
        raise ValueError("lights: expected a list of lights ([[lights]] tables)")
    lights = [light for i, d in enumerate(lights_data) for light in _light(d, f"lights[{i}]", base, allow_outside)]
    scene = Scene(objs, lights, camera)
    scene.render_settings = settings
    return scene


def _render_settings(data, params: dict) -> dict:
    table = dict(_table(data, "render", RENDER_KEYS))
    unknown = sorted(set(params) - set(RENDER_KEYS))
    if unknown:
        raise ValueError(f"params: unknown settings {unknown} (expected some of {sorted(RENDER_KEYS)})")
    table.update(params)
    out = dict(RENDER_DEFAULTS)
    for key, value in table.items():
        kind = RENDER_KEYS[key]
        if kind is int and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise ValueError(f"render.{key}: expected a non-negative integer, got {value!r}")
        if kind is str and value not in ("direct", "path"):
            raise ValueError(f"render.{key}: expected 'direct' or 'path', got {value!r}")
        out[key] = value
    return out


def _camera(data) -> Camera:
    if isinstance(data, dict) and "eye" in data:
        _table(data, "camera", ("eye", "target", "up", "fov_y_deg", "width", "height"))
        try:
            return Camera.look_at(data["eye"], data.get("target", (0, 0, 0)), data.get("up", (0, 1, 0)),
                                  data.get("fov_y_deg", 40.0), data.get("width", 256), data.get("height", 256))
        except ValueError as exc:
            raise ValueError(f"camera.{exc}") from None
    return Camera.from_json(data)


def _mesh(data: dict, name: str, base: Path, allow_outside: bool) -> Mesh:
    if ("mesh" in data) == ("shape" in data):
        raise ValueError(f"{name}: expected exactly one of 'mesh' (a file) and 'shape' (a built-in shape)")
    if "mesh" in data:
        try:
            path = resolve_inside(base, data["mesh"], f"{name}.mesh", allow_outside)
            return load_mesh(path, data.get("normals", "file"), data.get("scale", 1.0))
        except ValueError as exc:
            raise ValueError(f"{name}.mesh: {exc}") from None
    shape = data["shape"]
    kind = shape.get("type") if isinstance(shape, dict) else None
    builders = {"box": (box, ("size", "center")), "sphere": (icosphere, ("subdivisions", "radius")),
                "quad": (backdrop, ("size",))}
    if kind not in builders:
        raise ValueError(f"{name}.shape.type: expected one of {sorted(builders)}, got {kind!r}")
    build, keys = builders[kind]
    _table(shape, f"{name}.shape", ("type", *keys, *(("center",) if kind == "sphere" else ())))
    try:
        mesh = build(**{k: shape[k] for k in keys if k in shape})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}.shape: {exc}") from None
    if kind == "sphere" and "center" in shape:
        mesh.vertices = mesh.vertices + torch.as_tensor(shape["center"], dtype=torch.float32)
    return mesh


def _value(value, key: str, name: str, base: Path, allow_outside: bool):
    """A material value: a number or list as given, or an image file read as a texture [H, W, C]."""
    if not isinstance(value, str):
        return value
    texture = read_image(resolve_inside(base, value, f"{name}.{key}", allow_outside))
    return texture if CHANNELS[key] == 3 else texture[..., :1].contiguous()


def _material(data, name: str, base: Path, allow_outside: bool):
    if data is None:
        return Diffuse(0.5)
    kind = data.get("type", "diffuse") if isinstance(data, dict) else None
    if kind not in MATERIAL_KEYS:
        raise ValueError(f"{name}.type: expected one of {sorted(MATERIAL_KEYS)}, got {kind!r}")
    _table(data, name, ("type", *MATERIAL_KEYS[kind]))
    values = {k: (v if k == "two_sided" else _value(v, k, name, base, allow_outside)) for k, v in data.items()
              if k != "type"}
    try:
        return Diffuse(**values) if kind == "diffuse" else Microfacet(**values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}.{exc}") from None


def _pose(data, name: str) -> Pose:
    if data is None:
        return Pose()
    if isinstance(data, dict) and "R" in data:
        return Pose.from_json(data, name)
    _table(data, name, ("axis_angle", "quaternion", "translation"))
    if "axis_angle" in data and "quaternion" in data:
        raise ValueError(f"{name}: give one of axis_angle (radians) and quaternion, not both")
    try:
        rotation = (Rotation.from_quaternion(data["quaternion"]) if "quaternion" in data else
                    Rotation.from_axis_angle(data.get("axis_angle", (0.0, 0.0, 0.0))))
        return Pose(rotation, data.get("translation", (0.0, 0.0, 0.0)))
    except ValueError as exc:
        raise ValueError(f"{name}.{exc}") from None


def _object(data, name: str, base: Path, allow_outside: bool) -> Object:
    _table(data, name, ("mesh", "shape", "normals", "scale", "material", "pose"))
    mesh = _mesh(data, name, base, allow_outside)
    material = _material(data.get("material"), f"{name}.material", base, allow_outside)
    try:
        return Object(mesh, material, _pose(data.get("pose"), f"{name}.pose"))
    except ValueError as exc:
        raise ValueError(f"{name}.{exc}") from None


def _light(data, name: str, base: Path, allow_outside: bool) -> list:
    if isinstance(data, dict) and data.get("type") == "area":
        _table(data, name, ("type", "mesh", "shape", "normals", "scale", "radiance", "pose"))
        mesh = _mesh(data, name, base, allow_outside)
        try:
            return [AreaLight(mesh, data.get("radiance", 1.0), _pose(data.get("pose"), f"{name}.pose"))]
        except ValueError as exc:
            raise ValueError(f"{name}.{exc}") from None
    if isinstance(data, dict) and data.get("type") == "environment" and isinstance(data.get("radiance"), str):
        sky = read_image(resolve_inside(base, data["radiance"], f"{name}.radiance", allow_outside))
        return [EnvironmentLight(sky)]
    return parse_light(data, name)
