"""Pinhole camera in OpenCV's convention: x right, y down, z forward; pixel (0, 0) is the top-left corner.

Intrinsics K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels; extrinsics [4, 4] map world to camera.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from pathlib import Path

import torch

from .checks import FLOAT32_MAX, TensorLike, as_real, as_tensor, read_json, warn_unknown_keys

JSON_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


class Camera:
    """A pinhole camera.

    fx, fy, cx, cy: intrinsics in pixels (tensors kept as given, so they can carry gradients).
    width, height: image size in pixels. extrinsics: world-to-camera [4, 4] (identity: world = camera frame).
    """

    def __init__(self, fx: TensorLike, fy: TensorLike, cx: TensorLike, cy: TensorLike, width: int, height: int,
                 extrinsics: TensorLike | None = None, near: float = 1e-4):
        width, height = _pixels(width, "width"), _pixels(height, "height")
        self.fx = as_tensor(fx, "fx", positive=True)
        self.fy = as_tensor(fy, "fy", positive=True)
        self.cx = as_tensor(cx, "cx")
        self.cy = as_tensor(cy, "cy")
        for name, v in (("fx", self.fx), ("fy", self.fy), ("cx", self.cx), ("cy", self.cy)):
            if v.dim() != 0:
                raise ValueError(f"{name}: expected a scalar, got shape {list(v.shape)}")
        self.width, self.height = width, height
        if extrinsics is None:
            extrinsics = torch.eye(4)
        self.extrinsics = as_tensor(extrinsics, "extrinsics", (4, 4))
        if self.extrinsics.dim() != 2:
            raise ValueError(f"extrinsics: expected [4, 4], got {list(self.extrinsics.shape)}")
        with torch.no_grad():
            E = self.extrinsics.detach().double()
            R = E[:3, :3]
            err = (R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max()
            if err > 1e-4 or torch.linalg.det(R) < 0 or (E[3] - torch.tensor([0, 0, 0, 1.0],
                                                                               dtype=torch.float64)).abs().max() > 1e-6:
                raise ValueError("extrinsics: expected a rigid world-to-camera transform [[R, t], [0, 0, 0, 1]] "
                                 f"with orthonormal R (|R^T R - I| = {float(err):.2e})")
        near = as_real(near, "near")
        if not near > 0:
            raise ValueError(f"near: expected > 0, got {near}")
        self.near = near

    # ---- construction -------------------------------------------------------------------------------------
    @staticmethod
    def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0, 1, 0),
                fov_y_deg: float = 40.0, width: int = 256, height: int = 256) -> Camera:
        """Camera at `eye` looking at `target`; `up` is the world direction seen as up in the image.
        fov_y_deg: vertical field of view in degrees; the principal point is the image centre."""
        width, height = _pixels(width, "width"), _pixels(height, "height")
        e = as_tensor(eye, "eye", (3,)).double()
        g = as_tensor(target, "target", (3,)).double()
        u = as_tensor(up, "up", (3,)).double()
        if not 0 < as_real(fov_y_deg, "fov_y_deg") < 180:
            raise ValueError(f"fov_y_deg: expected a field of view in (0, 180) degrees, got {fov_y_deg}")
        z = g - e
        if z.norm() < 1e-12:
            raise ValueError("target: must differ from eye")
        z = z / z.norm()
        x = torch.linalg.cross(z, u)  # camera x (right) = forward x up (y down = forward x right)
        if x.norm() < 1e-9:
            raise ValueError("up: must not be parallel to the viewing direction target - eye")
        x = x / x.norm()
        y = torch.linalg.cross(z, x)  # y down
        R = torch.stack([x, y, z])  # rows: camera axes in world coordinates
        E = torch.eye(4, dtype=torch.float64)
        E[:3, :3] = R
        E[:3, 3] = -R @ e
        if not bool(torch.isfinite(E.float()).all()):
            raise ValueError(f"eye: too far from the origin for float32 extrinsics, got {e.tolist()}")
        fy = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)  # f = (H / 2) / tan(fov / 2)
        if not fy < FLOAT32_MAX:
            raise ValueError(f"fov_y_deg: {fov_y_deg} degrees is too narrow (the focal length overflows float32)")
        return Camera(fy, fy, width / 2, height / 2, width, height, E.float())

    # ---- geometry -----------------------------------------------------------------------------------------
    @property
    def K(self) -> torch.Tensor:
        z, o = torch.zeros_like(self.fx), torch.ones_like(self.fx)
        return torch.stack([torch.stack([self.fx, z, self.cx]), torch.stack([z, self.fy, self.cy]),
                            torch.stack([z, z, o])])

    @property
    def R(self) -> torch.Tensor:
        return self.extrinsics[:3, :3]

    @property
    def t(self) -> torch.Tensor:
        return self.extrinsics[:3, 3]

    @property
    def center(self) -> torch.Tensor:
        """Camera centre in world coordinates, C = -R^T t."""
        return -(self.R.T @ self.t)

    def world_to_camera(self, X: torch.Tensor) -> torch.Tensor:
        return X @ self.R.T + self.t

    def project(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World points X [..., 3] -> (pixels [..., 2] (u right, v down), depth z [...])."""
        Xc = self.world_to_camera(X)
        z = Xc[..., 2]
        zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
        uv = torch.stack([self.fx * Xc[..., 0] / zs + self.cx, self.fy * Xc[..., 1] / zs + self.cy], -1)
        return uv, z

    def unproject(self, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Pixels uv [..., 2] with depth z [...] (along the optical axis) -> world points [..., 3]."""
        d = self.ray_directions_camera(uv)
        Xc = d * depth[..., None]
        return (Xc - self.t) @ self.R

    def ray_directions_camera(self, uv: torch.Tensor) -> torch.Tensor:
        """Un-normalised camera-frame directions ((u - cx)/fx, (v - cy)/fy, 1) for pixels [..., 2]."""
        x = (uv[..., 0] - self.cx) / self.fx
        y = (uv[..., 1] - self.cy) / self.fy
        return torch.stack([x, y, torch.ones_like(x)], -1)

    def rays(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World-space rays through image points uv [N, 2]: origins [N, 3], unit directions [N, 3]."""
        d = self.ray_directions_camera(uv) @ self.R  # R^T d
        d = d / d.norm(dim=-1, keepdim=True)
        return self.center.expand_as(d), d

    # ---- JSON ---------------------------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
                "width": self.width, "height": self.height, "extrinsics": self.extrinsics.detach().tolist()}

    @staticmethod
    def from_json(data: dict, name: str = "camera") -> Camera:
        """Camera JSON (DESIGN): {"fx", "fy", "cx", "cy", "width", "height"} plus an optional "extrinsics"
        (4x4, world-to-camera). Bad values raise ValueError naming the field ("camera.fx: ..."); unknown keys
        are ignored with a warning."""
        if not isinstance(data, dict):
            raise ValueError(f"{name}: expected a JSON object with fx, fy, cx, cy, width, height")
        missing = [k for k in JSON_KEYS if k not in data]
        if missing:
            raise ValueError(f"{name}: missing keys {missing}")
        warn_unknown_keys(data, (*JSON_KEYS, "extrinsics"), name)
        size = {}
        for k in ("width", "height"):
            v = data[k]
            if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                    or float(v) != int(v)):
                raise ValueError(f"{name}.{k}: expected a positive integer number of pixels, got {v!r}")
            size[k] = int(v)
        try:
            return Camera(data["fx"], data["fy"], data["cx"], data["cy"], size["width"], size["height"],
                          data.get("extrinsics"))
        except ValueError as exc:
            raise ValueError(f"{name}.{exc}") from None

    @staticmethod
    def load(path: str | Path) -> Camera | list[Camera]:
        """Read a camera JSON file (one object, or a list of them); problems raise ValueError naming the
        camera ("camera: ...", "camera[2].fx: ...")."""
        data = read_json(path, "camera")
        if isinstance(data, list):
            if not data:
                raise ValueError(f"camera: the file {str(path)!r} holds an empty list")
            return [Camera.from_json(d, f"camera[{i}]") for i, d in enumerate(data)]
        return Camera.from_json(data)

    def __repr__(self) -> str:
        return (f"Camera(fx={float(self.fx):.3f}, fy={float(self.fy):.3f}, cx={float(self.cx):.2f}, "
                f"cy={float(self.cy):.2f}, {self.width}x{self.height})")


MAX_SIDE = 1 << 20  # pixels a side at most (a larger size is a typo, and overflows the pixel arithmetic)


def _pixels(value, name: str) -> int:
    """An image size: a positive integer (bools refused) up to MAX_SIDE, else ValueError(name: ...)."""
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name}: expected a positive integer number of pixels, got {value!r:.60}")
    if value > MAX_SIDE:
        raise ValueError(f"{name}: expected at most {MAX_SIDE:,} pixels, got {value:,}")
    return int(value)
