"""Lights, in Mitsuba 3's radiometric units so that images agree pixel for pixel."""

from __future__ import annotations

import math
from pathlib import Path

import torch

from .checks import TensorLike, as_rgb, as_tensor, warn_unknown_keys
from .mesh import Mesh
from .pose import Pose


class PointLight:
    """Isotropic point light. position [3] (world, metres); intensity: W/sr, a number or RGB [3]."""

    def __init__(self, position: TensorLike, intensity: TensorLike = 1.0):
        self.position = as_tensor(position, "position", (3,))
        if self.position.dim() != 1:
            raise ValueError(f"position: expected [3], got {list(self.position.shape)}")
        self.intensity = as_rgb(intensity, "intensity", texture=False)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"position": self.position, "intensity": self.intensity}


class DirectionalLight:
    """Distant light (the sun). direction [3]: the direction the light travels (as in Mitsuba);
    irradiance: W/m^2 on a surface facing it, a number or RGB [3]."""

    def __init__(self, direction: TensorLike, irradiance: TensorLike = 1.0):
        self.direction = as_tensor(direction, "direction", (3,))
        if self.direction.dim() != 1:
            raise ValueError(f"direction: expected one vector [3], got shape {list(self.direction.shape)}")
        if float(self.direction.detach().double().norm()) < 1e-12:
            raise ValueError(f"direction: expected a non-zero vector [3] (norm >= 1e-12), "
                             f"got {self.direction.detach().tolist()}")
        self.irradiance = as_rgb(irradiance, "irradiance", texture=False)

    @property
    def unit_direction(self) -> torch.Tensor:
        return self.direction / self.direction.norm()

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"direction": self.direction, "irradiance": self.irradiance}


class EnvironmentLight:
    """Light from infinitely far away: a constant radiance (number or RGB [3]) or an equirectangular
    radiance image [H, W, 3] laid out like Mitsuba's `envmap` (y up; see _latlong_lookup). Shading points
    see it through their hemisphere, with visibility."""

    def __init__(self, radiance: TensorLike = 1.0):
        self.radiance = as_rgb(radiance, "radiance")

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"radiance": self.radiance}

    def eval(self, d: torch.Tensor, radiance: torch.Tensor | None = None) -> torch.Tensor:
        """Radiance arriving from world direction d [N, 3] (unit, pointing away from the receiver) -> [N, 3].
        radiance: a tensor replacing self.radiance (the renderer's replay passes fresh leaves)."""
        L = self.radiance if radiance is None else radiance
        if L.dim() == 1:
            return L.expand(d.shape[0], 3)
        return _latlong_lookup(L, d)


def _latlong_lookup(L: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of an equirectangular map L [H, W, C] in directions d [N, 3], Mitsuba's envmap layout:
    u = atan2(d_x, -d_z) / 2 pi (mod 1), columns centred at (c + 0.5) / W and wrapping; v = acos(d_y) / pi,
    row r at v = r / (H - 1) (the first and last rows lie on the poles), clamped."""
    H, W, C = L.shape
    u = torch.remainder(torch.atan2(d[:, 0], -d[:, 2]) / (2 * math.pi), 1.0)
    v = torch.acos(d[:, 1].clamp(-1, 1)) / math.pi
    x = u * W - 0.5
    y = (v * (H - 1)).clamp(0, H - 1)
    x0, y0 = torch.floor(x), torch.floor(y).clamp_max(max(H - 2, 0))
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    xi, yi = x0.long(), y0.long()
    flat = L.reshape(-1, C)

    def at(r, c):
        return flat[r.clamp(0, H - 1) * W + torch.remainder(c, W)]

    return ((1 - fy) * ((1 - fx) * at(yi, xi) + fx * at(yi, xi + 1))
            + fy * ((1 - fx) * at(yi + 1, xi) + fx * at(yi + 1, xi + 1)))


class AreaLight:
    """An emissive mesh: every face emits `radiance` (W m^-2 sr^-1, a number or RGB [3]) from its front side,
    the side its winding normal (v1 - v0) x (v2 - v0) points to, and is black and opaque otherwise (as
    Mitsuba's `area` emitter on a shape with a black BSDF). mesh: an ir.Mesh (metres, its own frame); pose: an
    ir.Pose placing it (default identity, one pose: area lights are not batched)."""

    def __init__(self, mesh: Mesh, radiance: TensorLike = 1.0, pose: Pose | None = None):
        if not isinstance(mesh, Mesh):
            raise ValueError(f"mesh: expected an ir.Mesh, got {type(mesh).__name__}")
        pose = Pose() if pose is None else pose
        if not isinstance(pose, Pose):
            raise ValueError(f"pose: expected an ir.Pose, got {type(pose).__name__}")
        if pose.batch_size is not None:
            raise ValueError(f"pose: an area light takes one pose, got a batch of {pose.batch_size}")
        self.mesh, self.pose = mesh, pose
        self.radiance = as_rgb(radiance, "radiance", texture=False)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {"radiance": self.radiance, "mesh.vertices": self.mesh.vertices,
                "pose.rotation": self.pose.rotation.param, "pose.translation": self.pose.translation}


LIGHT_KEYS = {"directional": ("direction", "irradiance"), "point": ("position", "intensity"),
              "environment": ("radiance", "map")}  # per type: the required key, then the optional ones


def parse_light(data, name: str = "light", folder: str | Path | None = None) -> list:
    """Light JSON (DESIGN): {"type": "directional", "direction": [3], "irradiance": E}, {"type": "point",
    "position": [3], "intensity": I}, {"type": "environment", "radiance": L[, "map": file]}, or a list of these
    -> a list of lights. An environment's "map" names an equirectangular radiance image (EXR or NPY linear, PNG
    sRGB; relative to `folder`, the JSON file's folder) that replaces the constant L. Bad values raise ValueError
    naming the field ("light[1].intensity: ..."); unknown keys are ignored with a warning."""
    if isinstance(data, list):
        if not data:
            raise ValueError(f"{name}: expected at least one light")
        if any(isinstance(d, list) for d in data):
            raise ValueError(f"{name}: expected a list of light objects, got a list inside the list")
        return [light for i, d in enumerate(data) for light in parse_light(d, f"{name}[{i}]", folder)]
    if not isinstance(data, dict) or "type" not in data:
        raise ValueError(f"{name}: expected a JSON object with a 'type' (directional, point, environment)")
    kind = data["type"]
    if not isinstance(kind, str) or kind not in LIGHT_KEYS:
        raise ValueError(f"{name}.type: expected one of {sorted(LIGHT_KEYS)}, got {kind!r:.60}")
    missing = [k for k in LIGHT_KEYS[kind][:1] if k not in data]
    if missing:
        raise ValueError(f"{name}: a {kind} light needs {missing}")
    warn_unknown_keys(data, ("type", *LIGHT_KEYS[kind]), name)
    try:
        if kind == "directional":
            return [DirectionalLight(data["direction"], data.get("irradiance", 1.0))]
        if kind == "point":
            return [PointLight(data["position"], data.get("intensity", 1.0))]
        if data.get("map") is not None:
            return [EnvironmentLight(_radiance_map(data["map"], folder))]
        return [EnvironmentLight(data["radiance"])]
    except ValueError as exc:
        raise ValueError(f"{name}.{exc}") from None


def _radiance_map(file, folder: str | Path | None) -> torch.Tensor:
    from ..imageio_utils import read_image

    if not isinstance(file, str) or not file:
        raise ValueError(f"map: expected the name of an image file, got {file!r:.60}")
    path = Path(folder or ".") / file
    try:
        return read_image(path)
    except ValueError as exc:
        raise ValueError(f"map: {exc}") from None


def light_to_json(light, map_file: str | None = None) -> dict:
    """A light as light JSON (the inverse of parse_light): directional, point or environment. An environment
    with a radiance image [H, W, 3] is written as its mean radiance, with `map_file` (the name of the file the
    caller saved the image to) under "map"."""
    def values(t: torch.Tensor):
        v = t.detach().double().cpu().reshape(-1).tolist()
        return v[0] if len(v) == 3 and v[0] == v[1] == v[2] else v

    if isinstance(light, DirectionalLight):
        return {"type": "directional", "direction": light.unit_direction.detach().double().tolist(),
                "irradiance": values(light.irradiance)}
    if isinstance(light, PointLight):
        return {"type": "point", "position": light.position.detach().double().tolist(),
                "intensity": values(light.intensity)}
    if isinstance(light, EnvironmentLight):
        L = light.radiance.detach()
        if L.dim() == 1:
            return {"type": "environment", "radiance": values(L)}
        out = {"type": "environment", "radiance": values(L.reshape(-1, L.shape[-1]).mean(0).expand(3))}
        return {**out, "map": map_file} if map_file else out
    raise ValueError(f"light: no light JSON for {type(light).__name__} (directional, point, environment only)")
