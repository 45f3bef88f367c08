"""Bridge to Mitsuba 3: convert an ir.Scene to a Mitsuba scene, render it, and use Mitsuba as a black-box
pose backend.

Conventions carried over (both sides use Mitsuba's radiometric units, so images agree pixel for pixel):

- Camera: ir's OpenCV camera frame has x right, y down, z forward; Mitsuba's sensor frame has x left, y up,
  z forward (the image is its +x to the left, +y to the top). The two differ by a half-turn about the
  optical axis, so `sensor.to_world = E^-1 diag(-1, -1, 1, 1)` with E ir's world-to-camera extrinsics.
- Intrinsics: `fov = 2 atan(H / (2 fy))` about the y axis; Mitsuba's principal point offsets are in units of
  the image size and of the opposite sign to the shift of OpenCV's principal point:
  `principal_point_offset_x = (W/2 - cx) / W`, `..._y = (H/2 - cy) / H` (measured, and checked by
  tests/test_mitsuba_bridge.py). Mitsuba cannot model fx != fy.
- Pixels are box-filtered means of radiance (`box` rfilter, `hdrfilm`, rgb).
"""

from __future__ import annotations

import glob
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..scene.camera import Camera
from ..scene.light import AreaLight, DirectionalLight, EnvironmentLight, PointLight
from ..scene.material import Diffuse, Microfacet
from ..scene.pose import Pose
from ..scene.scene import Object, Scene
from .base import split_poses

INTEGRATORS = ("direct", "path", "direct_projective", "prb_projective")

# OpenCV camera axes (x right, y down) -> Mitsuba sensor axes (x left, y up): a half-turn about z.
_CV_TO_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])


_MIN_LLVM = 17  # the oldest libLLVM that Dr.Jit's LLVM backend runs on


class MitsubaUnavailable(RuntimeError):
    """Mitsuba 3 cannot be imported, or the requested variant cannot be loaded."""


def _llvm_version(path: str) -> int:
    """The major version in a libLLVM file name (`libLLVM.so.19.1`, `libLLVM-15.so`, `llvm-18/lib/libLLVM.so`);
    a link's target is read when the name has none; 99 for an unversioned file (a Homebrew dylib is recent)."""
    names = (Path(path).name, Path(os.path.realpath(path)).name)
    m = next((m for name in names if (m := re.search(r"(\d+)", name.replace("libLLVM", "", 1)))), None)
    m = m or re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else 99


def _find_libllvm() -> str | None:
    """The newest libLLVM (version >= 17) in the usual system locations, or None."""
    patterns = ("/usr/lib/*/libLLVM.so.*", "/usr/lib/*/libLLVM-*.so*", "/usr/lib/llvm-*/lib/libLLVM.so*",
                "/usr/lib/llvm-*/lib/libLLVM-*.so*", "/usr/lib64/libLLVM*.so*", "/usr/local/lib/libLLVM*.so*",
                "/opt/homebrew/opt/llvm/lib/libLLVM.dylib", "/usr/local/opt/llvm/lib/libLLVM.dylib")
    found = [(_llvm_version(path), path) for pattern in patterns for path in glob.glob(pattern)]
    found = [(version, path) for version, path in found if version >= _MIN_LLVM]
    return max(found)[1] if found else None


def load_mitsuba(variant: str = "llvm_ad_rgb"):
    """Import Mitsuba 3 and select `variant`; return the `mitsuba` module.

    The LLVM variants need libLLVM >= 17 (Debian / Ubuntu: `apt install libllvm19`); when the environment
    variable DRJIT_LIBLLVM_PATH is unset or empty it is pointed at the newest libLLVM >= 17 found on the system.
    With none found the variant is refused here: left to its own search, Dr.Jit loads an older libLLVM
    (Debian's 14 or 15) and aborts the process in the middle of a render.
    Raises MitsubaUnavailable with the reason when the import or the variant fails.
    """
    hint = ("The LLVM variants need libLLVM >= 17: install it (Debian/Ubuntu: `apt install libllvm19`) and set "
            "DRJIT_LIBLLVM_PATH to the library (`dpkg -L libllvm19 | grep libLLVM.so`)")
    if variant.startswith("llvm"):
        path = os.environ.get("DRJIT_LIBLLVM_PATH") or _find_libllvm()
        if path is None:
            raise MitsubaUnavailable(f"no libLLVM >= {_MIN_LLVM} found for the Mitsuba variant {variant!r}. {hint}.")
        if _llvm_version(path) < _MIN_LLVM:
            raise MitsubaUnavailable(f"DRJIT_LIBLLVM_PATH={path!r} is libLLVM {_llvm_version(path)}. {hint}.")
        os.environ["DRJIT_LIBLLVM_PATH"] = path
    try:
        import mitsuba as mi
    except Exception as exc:  # ImportError, or an OSError from a broken drjit install
        raise MitsubaUnavailable(f"cannot import mitsuba ({exc}); install it with `pip install mitsuba`") from exc
    try:
        if mi.variant() != variant:
            mi.set_variant(variant)
    except Exception as exc:
        tail = f" {hint}, currently {os.environ.get('DRJIT_LIBLLVM_PATH')!r}." if variant.startswith("llvm") else ""
        raise MitsubaUnavailable(f"cannot load the Mitsuba variant {variant!r} ({exc}).{tail}") from exc
    return mi


# ---- ir.Scene -> Mitsuba dict -----------------------------------------------------------------------------

def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


def _rgb(value: torch.Tensor) -> dict:
    return {"type": "rgb", "value": _np(value.reshape(-1).expand(3)).tolist()}


def _texture(mi, value: torch.Tensor) -> dict:
    """A constant [3] as an rgb spectrum; a texture [H, W, C] as a raw (linear) bitmap with wrap-around."""
    if value.dim() == 1:
        return _rgb(value)
    data = _np(value).astype(np.float32)
    if data.shape[-1] == 1:
        data = np.repeat(data, 3, -1)
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(data)), "raw": True, "filter_type": "bilinear",
            "wrap_mode": "repeat"}


def _scalar(value: torch.Tensor, name: str) -> float:
    if value.numel() != 1:
        raise NotImplementedError(f"material.{name}: only a constant {name} is supported by the Mitsuba bridge")
    return float(value.detach().reshape(()))


def _bsdf(mi, material: Diffuse | Microfacet) -> dict:
    """Diffuse -> `diffuse`; Microfacet -> `principled` (same GGX lobe, alpha = roughness^2 and dielectric
    F0 = 0.08 specular, but Disney's diffuse lobe instead of a Lambertian one: expect small differences).
    Two-sided materials are wrapped in `twosided`."""
    if isinstance(material, Diffuse):
        inner = {"type": "diffuse", "reflectance": _texture(mi, material.albedo)}
    else:
        inner = {"type": "principled", "base_color": _texture(mi, material.base_color),
                 "roughness": _scalar(material.roughness, "roughness"),
                 "metallic": _scalar(material.metallic, "metallic"),
                 "specular": _scalar(material.specular, "specular")}
    return {"type": "twosided", "material": inner} if material.two_sided else inner


def _view(pose: Pose, index: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(R, t) of view `index` of a possibly batched pose."""
    views = split_poses(pose)
    return views[index] if len(views) > 1 else views[0]


def _mesh(mi, obj: Object, name: str, index: int, emitter: dict | None = None, bsdf: dict | None = None):
    """An mi.Mesh holding the object's triangles in world coordinates (pose applied), with vertex normals
    only for smooth shading (Mitsuba then shades flat meshes with their face normals); `emitter`: the dict of
    an `area` emitter that the shape carries; `bsdf`: a Mitsuba BSDF dict used instead of the material's."""
    mesh = obj.mesh
    R, t = _view(obj.pose, index)
    V = _np(mesh.vertices) @ R.numpy().T + t.numpy()
    smooth = mesh.shading == "smooth"
    textured = any(v.dim() == 3 for v in obj.material.parameters().values())
    if textured and mesh.uv is None:
        raise ValueError(f"{name}: a textured material needs a mesh with uv coordinates")
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(_bsdf(mi, obj.material) if bsdf is None else bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    m = mi.Mesh(name, V.shape[0], mesh.num_faces, props=props, has_vertex_normals=smooth,
                has_vertex_texcoords=mesh.uv is not None)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(V.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(mesh.faces.numpy().astype(np.uint32).ravel())
    if smooth:
        N = _np(mesh.normals if mesh.normals is not None else mesh.vertex_normals()) @ R.numpy().T
        N /= np.linalg.norm(N, axis=1, keepdims=True).clip(1e-20)
        params["vertex_normals"] = mi.Float(N.astype(np.float32).ravel())
    if mesh.uv is not None:
        uv = _np(mesh.uv) * [1.0, -1.0] + [0.0, 1.0]  # ir's v points up the texture, Mitsuba's down it
        params["vertex_texcoords"] = mi.Float(uv.astype(np.float32).ravel())
    params.update()
    return m


def _emitter(mi, light) -> dict:
    if isinstance(light, PointLight):
        return {"type": "point", "position": _np(light.position).tolist(), "intensity": _rgb(light.intensity)}
    if isinstance(light, DirectionalLight):
        return {"type": "directional", "direction": _np(light.unit_direction).tolist(),
                "irradiance": _rgb(light.irradiance)}
    if isinstance(light, EnvironmentLight):
        if light.radiance.dim() == 1:
            return {"type": "constant", "radiance": _rgb(light.radiance)}
        return {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(_np(light.radiance).astype(np.float32)))}
    raise ValueError(f"lights: unsupported light type {type(light).__name__}")


def sensor_to_world(camera: Camera) -> np.ndarray:
    """Mitsuba sensor-to-world [4, 4] of an ir camera: E^-1 diag(-1, -1, 1, 1) (see the module docstring)."""
    return np.linalg.inv(_np(camera.extrinsics)) @ _CV_TO_MITSUBA


def _sensor(mi, camera: Camera, spp: int, far_clip: float) -> dict:
    fx, fy = float(camera.fx), float(camera.fy)
    if abs(fx - fy) > 1e-5 * max(fx, fy):
        raise NotImplementedError(f"camera: Mitsuba's perspective sensor needs fx == fy, got fx={fx}, fy={fy}")
    W, H = camera.width, camera.height
    return {"type": "perspective", "fov_axis": "y", "fov": math.degrees(2 * math.atan(H / (2 * fy))),
            "principal_point_offset_x": (W / 2 - float(camera.cx)) / W,
            "principal_point_offset_y": (H / 2 - float(camera.cy)) / H,
            "near_clip": camera.near, "far_clip": far_clip,
            "to_world": mi.ScalarTransform4f(sensor_to_world(camera)),
            "sampler": {"type": "independent", "sample_count": int(spp)},
            "film": {"type": "hdrfilm", "width": W, "height": H, "pixel_format": "rgb",
                     "rfilter": {"type": "box"}}}


def _integrator(name: str, max_depth: int) -> dict:
    if name not in INTEGRATORS:
        raise ValueError(f"integrator: expected one of {INTEGRATORS}, got {name!r}")
    if name in ("path", "prb_projective"):
        return {"type": name, "max_depth": int(max_depth)}
    return {"type": name}


def scene_dict(scene: Scene, spp: int, integrator: str = "direct", camera_index: int = 0,
               max_depth: int = 6, variant: str = "llvm_ad_rgb", bsdfs: dict[int, dict] | None = None) -> dict:
    """A Mitsuba scene dict equivalent to `scene`, for `mi.load_dict`.

    spp: samples per pixel (independent sampler). integrator: one of INTEGRATORS; max_depth for "path"
    and "prb_projective" (Mitsuba's meaning: 2 = direct lighting). camera_index: the view of a batched
    scene (camera i, and element i of batched object poses). Objects are named "object_0", "object_1", ...
    (the shape ids for mi.traverse and MitsubaPoseBackend), lights "light_0", ... bsdfs: Mitsuba BSDF dicts by
    object index, used instead of the conversion of those objects' materials (e.g. a `roughplastic` to render
    observations with a reflectance the solver's model lacks).
    """
    mi = load_mitsuba(variant)
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected an ir.Scene, got {type(scene).__name__}")
    if not isinstance(spp, int) or spp <= 0:
        raise ValueError(f"spp: expected a positive integer, got {spp!r}")
    B = scene.batch_size
    if not 0 <= camera_index < B:
        raise ValueError(f"camera_index: expected an index in [0, {B}), got {camera_index}")
    camera = scene.cameras[camera_index if len(scene.cameras) > 1 else 0]
    out: dict = {"type": "scene", "integrator": _integrator(integrator, max_depth)}
    far = 1.0
    for i, obj in enumerate(scene.objects):
        shape = _mesh(mi, obj, f"object_{i}", camera_index, bsdf=(bsdfs or {}).get(i))
        out[f"object_{i}"] = shape
        box = shape.bbox()
        corners = np.array([[box.min.x, box.min.y, box.min.z], [box.max.x, box.max.y, box.max.z]])
        far = max(far, float(np.linalg.norm(corners - _np(camera.center), axis=1).max()))
    out["sensor"] = _sensor(mi, camera, spp, far_clip=4 * far)
    for i, light in enumerate(scene.lights):
        if isinstance(light, AreaLight):  # a black shape that carries an `area` emitter
            out[f"light_{i}"] = _mesh(mi, Object(light.mesh, Diffuse(0.0), light.pose), f"light_{i}", 0,
                                      {"type": "area", "radiance": _rgb(light.radiance)})
        else:
            out[f"light_{i}"] = _emitter(mi, light)
    return out


def render_mitsuba(scene: Scene, spp: int = 64, seed: int = 0, integrator: str = "direct",
                   max_depth: int = 6, variant: str = "llvm_ad_rgb", bsdfs: dict[int, dict] | None = None,
                   per_light: bool = False) -> torch.Tensor:
    """Render `scene` with Mitsuba 3: linear radiance [H, W, 3] float32 ([B, H, W, 3] for a batched scene);
    bsdfs as in `scene_dict`.

    per_light: render once per light and sum, I = sum_i I_i (light transport is linear in the emitters). The
    expectation is the same; the variance is not: Mitsuba's integrators pick one emitter per sample, so with a
    sun and a sky every sample sees the sun with probability 1/2 (a relative noise of about 1/sqrt(spp) in
    sunlit pixels, 9 % at 128 spp), while each one-light render has only that light's own sampling noise.
    The other lights' area-light shapes stay in each render as black occluders."""
    if per_light and len(scene.lights) > 1:
        return sum(render_mitsuba(one, spp, seed, integrator, max_depth, variant, bsdfs)
                   for one in _one_light_scenes(scene))
    mi = load_mitsuba(variant)
    images = []
    for b in range(scene.batch_size):
        mscene = mi.load_dict(scene_dict(scene, spp, integrator, b, max_depth, variant, bsdfs))
        images.append(torch.from_numpy(np.array(mi.render(mscene, spp=spp, seed=seed), dtype=np.float32)))
    return torch.stack(images) if scene.batched else images[0]


def _one_light_scenes(scene: Scene) -> list[Scene]:
    """One scene per light of `scene`, each lit by that light alone; the shapes of the other area lights are
    kept as black objects (appended after the scene's own, so object indices are unchanged)."""
    return [Scene([*scene.objects, *(Object(other.mesh, Diffuse(0.0), other.pose) for j, other in
                                     enumerate(scene.lights) if j != i and isinstance(other, AreaLight))],
                  [light], scene.camera, check=False) for i, light in enumerate(scene.lights)]


# ---- black-box pose backend -------------------------------------------------------------------------------

class MitsubaPoseBackend:
    """Mitsuba 3 as a black-box renderer of one rigidly moving shape (RendererBackend).

    scene: a Mitsuba scene dict, the path of a Mitsuba XML scene, or an ir.Scene (converted by scene_dict;
    its objects are then named "object_0", ...). object_name: the id of the shape to move. The shape's
    vertices as loaded are its object-frame coordinates (for an ir.Scene: the ir mesh's vertices); a pose
    (R, t) places them at X = R X_o + t in the scene's world frame (normals rotate with R).
    Every render uses the same `seed` (common random numbers across poses, for finite differences).
    """

    def __init__(self, scene: dict | str | Path | Scene, object_name: str = "object_0", spp: int = 16,
                 seed: int = 0, variant: str = "llvm_ad_rgb", integrator: str = "direct", max_depth: int = 6):
        mi = self._mi = load_mitsuba(variant)
        if not isinstance(spp, int) or spp <= 0:
            raise ValueError(f"spp: expected a positive integer, got {spp!r}")
        self.spp, self.seed = spp, int(seed)
        if isinstance(scene, Scene):
            self._scene = mi.load_dict(scene_dict(scene, spp, integrator, 0, max_depth, variant))
        elif isinstance(scene, dict):
            self._scene = mi.load_dict(scene)
        elif isinstance(scene, (str, Path)):
            if not Path(scene).is_file():
                raise ValueError(f"scene: no such Mitsuba XML file: {str(scene)!r}")
            self._scene = mi.load_file(str(scene))
        else:
            raise ValueError(f"scene: expected a Mitsuba dict, an XML path or an ir.Scene, got {type(scene).__name__}")
        self._params = mi.traverse(self._scene)
        self._key = f"{object_name}.vertex_positions"
        if self._key not in self._params:
            names = sorted({k[: -len(".vertex_positions")] for k in self._params.keys()
                            if k.endswith(".vertex_positions")})
            raise ValueError(f"object_name: no mesh {object_name!r} in the scene; meshes: {names}")
        nkey = f"{object_name}.vertex_normals"
        self._nkey = nkey if nkey in self._params and len(self._params[nkey]) > 0 else None
        if isinstance(scene, Scene):
            obj = scene.objects[int(object_name.split("_")[-1])] if object_name.startswith("object_") else None
            if obj is None:
                raise ValueError(f"object_name: an ir.Scene's objects are named 'object_<i>', got {object_name!r}")
            self._v0 = _np(obj.mesh.vertices)
            n = obj.mesh.normals if obj.mesh.normals is not None else obj.mesh.vertex_normals()
            self._n0 = _np(n) if self._nkey else None
        else:
            self._v0 = np.array(self._params[self._key], dtype=np.float64).reshape(-1, 3)
            self._n0 = np.array(self._params[self._nkey], dtype=np.float64).reshape(-1, 3) if self._nkey else None
        self._width, self._height = (int(s) for s in self._scene.sensors()[0].film().crop_size())

    @property
    def width(self) -> int:
        return self._width

    @property
    def height(self) -> int:
        return self._height

    def render(self, poses: Pose | Sequence[Pose]) -> torch.Tensor:
        """Images [B, H, W, C] (linear, float32) of the shape at each object-to-world pose."""
        mi = self._mi
        images = []
        for R, t in split_poses(poses):
            Rn = R.numpy()
            self._params[self._key] = mi.Float((self._v0 @ Rn.T + t.numpy()).astype(np.float32).ravel())
            if self._nkey is not None:
                self._params[self._nkey] = mi.Float((self._n0 @ Rn.T).astype(np.float32).ravel())
            self._params.update()
            img = mi.render(self._scene, spp=self.spp, seed=self.seed)
            images.append(torch.from_numpy(np.array(img, dtype=np.float32)))
        return torch.stack(images)

