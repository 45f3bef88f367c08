"""Rotations in four parametrisations, rigid poses and the SE(3) exponential / logarithm.

Convention (BOP): an object's pose maps object to camera (or world) coordinates, `X_c = R X_o + t`.
All functions accept a leading batch dimension.
"""

from __future__ import annotations

import math

import torch

from .checks import TensorLike, as_tensor, warn_unknown_keys

_EPS = 1e-8


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix [w]x of w [..., 3] -> [..., 3, 3], so that hat(w) @ v = w x v."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([z, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], z, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: exp([w]x) = I + sin(a)/a [w]x + (1 - cos a)/a^2 [w]x^2, a = |w|; [..., 3] -> [..., 3, 3]."""
    a2 = (w * w).sum(-1, keepdim=True)[..., None]
    a = torch.sqrt(a2 + _EPS**2)
    small = a2 < 1e-8
    s = torch.where(small, 1 - a2 / 6, torch.sin(a) / a)
    c = torch.where(small, 0.5 - a2 / 24, (1 - torch.cos(a)) / (a2 + _EPS**2))
    W = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(W.shape)
    return eye + s * W + c * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Inverse of so3_exp: rotation matrices [..., 3, 3] -> axis-angle vectors [..., 3] (angle in [0, pi])."""
    q = quaternion_from_matrix(R)
    return axis_angle_from_quaternion(q)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) [..., 4] -> rotation matrix [..., 3, 3] (normalised first)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def quaternion_from_matrix(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix [..., 3, 3] -> unit quaternion (w, x, y, z) [..., 4] with w >= 0 (Shepperd's method)."""
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack([
        torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                     m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                     1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)], -2)
    diag = torch.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def axis_angle_from_quaternion(q: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) [..., 4] -> axis-angle [..., 3]."""
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    scale = torch.where(s < 1e-7, 2.0 / q[..., :1].clamp_min(_EPS), angle / s.clamp_min(1e-12))
    return v * scale


def gibbs_to_matrix(g: torch.Tensor) -> torch.Tensor:
    """Gibbs vector g = tan(theta/2) axis [..., 3] -> R = I + 2([g]x + [g]x^2) / (1 + g.g)."""
    G = hat(g)
    eye = torch.eye(3, dtype=g.dtype, device=g.device).expand(G.shape)
    return eye + 2 * (G + G @ G) / (1 + (g * g).sum(-1))[..., None, None]


def gibbs_from_matrix(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> Gibbs vector (undefined at 180 degrees: raises there)."""
    q = quaternion_from_matrix(R)
    if bool((q[..., 0].abs() < 1e-6).any()):
        raise ValueError("R: a 180-degree rotation has no Gibbs vector")
    return q[..., 1:] / q[..., :1]


_KINDS = ("matrix", "quaternion", "axis_angle", "gibbs")
_PARAM_SHAPES = {"matrix": (3, 3), "quaternion": (4,), "axis_angle": (3,), "gibbs": (3,)}


class Rotation:
    """A 3D rotation held in the parametrisation it was made from (`kind`, `param`), differentiable in `param`.

    `.matrix` gives R [..., 3, 3]. The constructors keep a tensor handed in as it is (no copy), so a leaf
    with requires_grad=True receives gradients.
    """

    def __init__(self, kind: str, param: torch.Tensor):
        if kind not in _KINDS:
            raise ValueError(f"kind: expected one of {_KINDS}, got {kind!r}")
        shape = _PARAM_SHAPES[kind]
        if not isinstance(param, torch.Tensor) or tuple(param.shape[param.dim() - len(shape):]) != shape:
            got = list(param.shape) if isinstance(param, torch.Tensor) else type(param).__name__
            raise ValueError(f"param: a {kind} rotation takes a tensor [..., {', '.join(map(str, shape))}], "
                             f"got {got}")
        self.kind = kind
        self.param = param

    @staticmethod
    def identity(dtype: torch.dtype = torch.float32) -> Rotation:
        return Rotation("axis_angle", torch.zeros(3, dtype=dtype))

    @staticmethod
    def from_matrix(R: TensorLike, check: bool = True) -> Rotation:
        """R [..., 3, 3]; with `check`, R must be orthonormal with det +1 to 1e-4."""
        R = as_tensor(R, "R", (3, 3))
        if check:
            with torch.no_grad():
                Rd = R.detach().double()
                err = (Rd.transpose(-1, -2) @ Rd - torch.eye(3, dtype=torch.float64)).abs().max()
                if err > 1e-4 or bool((torch.linalg.det(Rd) < 0).any()):
                    raise ValueError(f"R: not a rotation matrix (|R^T R - I| = {float(err):.2e}, "
                                     f"det = {torch.linalg.det(Rd).flatten()[:3].tolist()})")
        return Rotation("matrix", R)

    @staticmethod
    def from_quaternion(wxyz: TensorLike) -> Rotation:
        q = as_tensor(wxyz, "wxyz", (4,))
        if bool((q.detach().norm(dim=-1) < 1e-8).any()):
            raise ValueError("wxyz: the zero quaternion is not a rotation")
        return Rotation("quaternion", q)

    @staticmethod
    def from_axis_angle(v: TensorLike) -> Rotation:
        """v = angle * axis [..., 3], angle in radians."""
        return Rotation("axis_angle", as_tensor(v, "v", (3,)))

    @staticmethod
    def from_gibbs(q: TensorLike) -> Rotation:
        """Gibbs (Rodrigues) vector q = tan(theta/2) * axis [..., 3]."""
        return Rotation("gibbs", as_tensor(q, "q", (3,)))

    @property
    def matrix(self) -> torch.Tensor:
        if self.kind == "matrix":
            return self.param
        if self.kind == "quaternion":
            return quaternion_to_matrix(self.param)
        if self.kind == "axis_angle":
            return so3_exp(self.param)
        return gibbs_to_matrix(self.param)

    def as_quaternion(self) -> torch.Tensor:
        return quaternion_from_matrix(self.matrix)

    def as_axis_angle(self) -> torch.Tensor:
        return so3_log(self.matrix)

    def as_gibbs(self) -> torch.Tensor:
        return gibbs_from_matrix(self.matrix)

    def angle_to(self, other: Rotation) -> torch.Tensor:
        """Geodesic angle between two rotations in degrees, [...]."""
        return rotation_error_deg(self.matrix, other.matrix)

    def __repr__(self) -> str:
        return f"Rotation({self.kind}, {self.param.detach().tolist()})"


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """SE(3) exponential of xi = (omega, v) [..., 6] -> 4x4 [..., 4, 4]: R = exp([omega]x), t = V v,
    V = I + (1 - cos a)/a^2 [omega]x + (a - sin a)/a^3 [omega]x^2."""
    w, v = xi[..., :3], xi[..., 3:]
    R = so3_exp(w)
    a2 = (w * w).sum(-1, keepdim=True)[..., None]
    a = torch.sqrt(a2 + _EPS**2)
    small = a2 < 1e-8
    b = torch.where(small, 0.5 - a2 / 24, (1 - torch.cos(a)) / (a2 + _EPS**2))
    c = torch.where(small, 1 / 6 - a2 / 120, (a - torch.sin(a)) / (a2 * a + _EPS**3))
    W = hat(w)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    t = ((eye + b * W + c * (W @ W)) @ v[..., None])[..., 0]
    return _homogeneous(R, t)


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Inverse of se3_exp: [..., 4, 4] -> (omega, v) [..., 6]."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    w = so3_log(R)
    a2 = (w * w).sum(-1, keepdim=True)[..., None]
    a = torch.sqrt(a2 + _EPS**2)
    small = a2 < 1e-8
    coef = torch.where(small, 1 / 12 + a2 / 720,
                       (1 - a * torch.sin(a) / (2 * (1 - torch.cos(a)).clamp_min(1e-12))) / (a2 + _EPS**2))
    W = hat(w)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand(W.shape)
    v = ((eye - 0.5 * W + coef * (W @ W)) @ t[..., None])[..., 0]
    return torch.cat([w, v], -1)


def _homogeneous(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


class Pose:
    """Rigid transform `X' = R X + t` (object-to-camera, or object-to-world when the camera has extrinsics).

    rotation: a Rotation (or a rotation matrix [..., 3, 3]); translation [..., 3] in scene units (metres).
    A leading batch dimension B on either renders B views of the object in one call.
    """

    def __init__(self, rotation: Rotation | TensorLike | None = None, translation: TensorLike | None = None):
        if rotation is None:
            rotation = Rotation.identity()
        elif not isinstance(rotation, Rotation):
            rotation = Rotation.from_matrix(rotation)
        self.rotation = rotation
        self.translation = (torch.zeros(3) if translation is None
                            else as_tensor(translation, "translation", (3,)))

    @property
    def R(self) -> torch.Tensor:
        return self.rotation.matrix

    @property
    def t(self) -> torch.Tensor:
        return self.translation

    @property
    def batch_size(self) -> int | None:
        """B for a batched pose, None for a single one."""
        rb = self.R.shape[:-2]
        tb = self.translation.shape[:-1]
        if len(rb) == 0 and len(tb) == 0:
            return None
        sizes = {s for s in (rb[0] if rb else None, tb[0] if tb else None) if s is not None}
        if len(sizes) > 1:
            raise ValueError(f"pose: rotation batch {list(rb)} and translation batch {list(tb)} differ")
        return sizes.pop()

    @property
    def matrix(self) -> torch.Tensor:
        R, t = self.R, self.translation
        if R.dim() != t.dim() + 1:
            shape = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
            R, t = R.expand(*shape, 3, 3), t.expand(*shape, 3)
        return _homogeneous(R, t)

    def apply(self, X: torch.Tensor) -> torch.Tensor:
        """Transform points X [..., N, 3] (batched poses broadcast over the leading dim)."""
        R, t = self.R, self.translation
        return X @ R.transpose(-1, -2) + t[..., None, :]

    def inverse(self) -> Pose:
        Rt = self.R.transpose(-1, -2)
        return Pose(Rotation("matrix", Rt), -(Rt @ self.translation[..., None])[..., 0])

    def compose(self, other: Pose) -> Pose:
        """self o other: first other, then self."""
        R = self.R @ other.R
        return Pose(Rotation("matrix", R), (self.R @ other.translation[..., None])[..., 0] + self.translation)

    def retract(self, delta: torch.Tensor, gibbs: bool = False) -> Pose:
        """Manifold update with delta = (d_omega, d_t) [..., 6]: R <- exp([d_omega]x) R (or the Gibbs-vector
        composition of the seed paper when `gibbs`), t <- t + d_t."""
        dw, dt = delta[..., :3], delta[..., 3:]
        dR = gibbs_to_matrix(dw) if gibbs else so3_exp(dw)
        return Pose(Rotation("matrix", dR @ self.R), self.translation + dt)

    @staticmethod
    def exp(xi: TensorLike) -> Pose:
        """Pose from the SE(3) exponential of xi = (omega, v) [..., 6]."""
        T = se3_exp(as_tensor(xi, "xi", (6,)))
        return Pose(Rotation("matrix", T[..., :3, :3]), T[..., :3, 3])

    def log(self) -> torch.Tensor:
        return se3_log(self.matrix)

    def detach(self) -> Pose:
        return Pose(Rotation("matrix", self.R.detach().clone()), self.translation.detach().clone())

    def to_json(self) -> dict:
        return {"R": self.R.detach().tolist(), "t": self.translation.detach().tolist()}

    @staticmethod
    def from_json(data: dict, name: str = "pose") -> Pose:
        """{"R": [[3x3]], "t": [3]} (object-to-camera); R must be orthonormal with det +1. Bad values raise
        ValueError naming the field ("pose.R: ..."); unknown keys are ignored with a warning."""
        if not isinstance(data, dict) or "R" not in data or "t" not in data:
            got = f"keys {sorted(map(str, data))[:8]}" if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"{name}: expected a JSON object with keys 'R' (3x3) and 't' (3), got {got}")
        warn_unknown_keys(data, ("R", "t"), name)
        R = as_tensor(data["R"], f"{name}.R", (3, 3))
        t = as_tensor(data["t"], f"{name}.t", (3,))
        if R.dim() != 2:
            raise ValueError(f"{name}.R: expected one 3x3 matrix, got shape {list(R.shape)}")
        if t.dim() != 1:
            raise ValueError(f"{name}.t: expected one vector [3], got shape {list(t.shape)}")
        try:
            rot = Rotation.from_matrix(R)
        except ValueError as exc:
            raise ValueError(f"{name}.R: {exc}") from None
        return Pose(rot, t)

    def __repr__(self) -> str:
        return f"Pose(R={self.R.detach().tolist()}, t={self.translation.detach().tolist()})"


def rotation_error_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations in degrees."""
    Rd = R_a.transpose(-1, -2) @ R_b
    c = ((Rd[..., 0, 0] + Rd[..., 1, 1] + Rd[..., 2, 2] - 1) / 2).clamp(-1, 1)
    return torch.acos(c) * (180.0 / math.pi)
