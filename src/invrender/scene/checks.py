"""Argument validation shared by the scene model: every bad input raises a ValueError naming the argument.

Besides the value checks (`as_tensor`, `as_rgb`, `as_real`, `read_json`) this module holds the two checks made
before a render: `check_render_memory` (refuse a render whose buffers cannot fit, with the figure) and the
geometric tests behind the scene's warnings (`boxes_in_view`, `winding_number`; see `Scene.warnings`).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch

Number = float | int
FLOAT32_MAX = torch.finfo(torch.float32).max
TensorLike = torch.Tensor | Sequence[float] | Number


def as_tensor(value: TensorLike, name: str, shape: tuple[int | None, ...] | None = None,
              positive: bool = False, nonnegative: bool = False) -> torch.Tensor:
    """Return `value` as a float tensor without copying a float tensor the caller handed in.

    `shape` lists the expected trailing sizes (None = any size); a tensor of the right shape is used as
    given, so that a leaf with requires_grad=True receives its .grad.
    """
    if isinstance(value, torch.Tensor):
        if value.is_complex():
            raise ValueError(f"{name}: expected real numbers, got a complex tensor")
        t = value if value.is_floating_point() else value.to(torch.float32)
    elif isinstance(value, (bool, str, bytes)) or value is None:
        raise ValueError(f"{name}: expected numbers, got {_short(value)}")
    else:
        try:
            t = torch.as_tensor(value, dtype=torch.float32)
        except OverflowError:
            raise ValueError(f"{name}: holds numbers beyond float32's range ({FLOAT32_MAX:.1e})") from None
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{name}: expected numbers, got {_short(value)}") from None
    if shape is not None:
        ok = t.dim() >= len(shape) and all(
            s is None or t.shape[t.dim() - len(shape) + i] == s for i, s in enumerate(shape))
        if not ok:
            want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
            raise ValueError(f"{name}: expected shape {want} (optionally batched), got {list(t.shape)}")
    with torch.no_grad():
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or infinite values (or numbers beyond float32's range, "
                             f"{FLOAT32_MAX:.1e})")
        if positive and not bool((t > 0).all()):
            raise ValueError(f"{name}: must be > 0, got {t.detach().flatten()[:6].tolist()}")
        if nonnegative and not bool((t >= 0).all()):
            raise ValueError(f"{name}: must be >= 0, got {t.detach().flatten()[:6].tolist()}")
    return t


def as_rgb(value: TensorLike, name: str, nonnegative: bool = True, texture: bool = True) -> torch.Tensor:
    """A scalar, an RGB triple [3] or (with `texture`) a texture [H, W, C] with C in {1, 3}; scalars become [3]."""
    given = isinstance(value, torch.Tensor)
    t = as_tensor(value, name, nonnegative=nonnegative)
    if t.dim() == 0 or (t.dim() == 1 and t.shape[0] == 1):
        # a caller's tensor stays connected (its .grad sums the three channels); plain numbers get their own [3]
        return t.reshape(1).expand(3) if given else t.reshape(1).repeat(3)
    if t.dim() == 1 and t.shape[0] == 3:
        return t
    if texture and t.dim() == 3 and t.shape[-1] in (1, 3) and t.shape[0] > 0 and t.shape[1] > 0:
        return t
    wanted = "a number, an RGB triple [3] or a texture [H, W, 1|3]" if texture else "a number or an RGB triple [3]"
    raise ValueError(f"{name}: expected {wanted}, got shape {list(t.shape)}")


def as_channel(value: TensorLike, name: str, low: float, high: float, low_open: bool = False) -> torch.Tensor:
    """A one-channel material value: a number (or [1]) or a texture [H, W, 1], each entry in [low, high]
    ((low, high] with `low_open`). A tensor of the right shape is used as given (see `as_tensor`)."""
    t = as_tensor(value, name)
    if not (t.dim() == 0 or (t.dim() == 1 and t.shape[0] == 1)
            or (t.dim() == 3 and t.shape[-1] == 1 and t.shape[0] > 0 and t.shape[1] > 0)):
        raise ValueError(f"{name}: expected a number or a texture [H, W, 1], got shape {list(t.shape)}")
    with torch.no_grad():
        above = bool((t > low).all()) if low_open else bool((t >= low).all())
        if not above or not bool((t <= high).all()):
            interval = f"({low:g}, {high:g}]" if low_open else f"[{low:g}, {high:g}]"
            raise ValueError(f"{name}: expected values in {interval}, got {t.detach().flatten()[:6].tolist()}")
    return t


def as_real(value, name: str) -> float:
    """A finite real number (a Python number or a one-element tensor; bools refused) as a float."""
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_complex():
        value = float(value.detach())
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name}: expected a number, got {_short(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {_short(value)}")
    return x


def check_settings(settings: object, integers: dict[str, int], numbers: Sequence[str] = (),
                   positive: Sequence[str] = ()) -> None:
    """Raise a ValueError naming the field of a settings dataclass that is not an integer >= its bound in
    `integers` ({name: low}), not a finite number >= 0 (`numbers`), or 0 where it must be > 0 (`positive`)."""
    for name, low in integers.items():
        v = getattr(settings, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
    for name in numbers:
        v = getattr(settings, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
    for name in positive:
        if getattr(settings, name) == 0:
            raise ValueError(f"{name}: expected a value > 0, got 0")


def read_json(path: str | Path, name: str):
    """The parsed content of the JSON file at `path`; any problem reading it raises ValueError(name: ...)."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{name}: {str(p)!r} is a folder, expected a JSON file")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{name}: cannot read JSON file {str(p)!r}: {one_line(exc)}") from None
    except RecursionError:
        raise ValueError(f"{name}: cannot read JSON file {str(p)!r}: nested too deeply") from None


def one_line(message: object, limit: int = 300) -> str:
    """`message` (an exception or text) on one line of at most `limit` characters (a library's multi-line
    error text, folded)."""
    text = " ".join(str(message).split()) or type(message).__name__
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _short(value: object, limit: int = 60) -> str:
    """repr(value) cut to `limit` characters (without building the repr of a huge container)."""
    if isinstance(value, (list, tuple, dict)) and len(value) > 8:
        return f"a {type(value).__name__} of {len(value)} items"
    try:
        text = repr(value)
    except Exception:  # a hostile __repr__
        text = f"a {type(value).__name__}"
    return one_line(text, limit)


# ---- memory: refuse a render whose buffers cannot fit ---------------------------------------------------------

# Bytes of a render of S = B H W spp camera samples in chunks of C samples (ir.render's forward pass keeps a
# replay record of every sample; each chunk's working arrays are freed before the next). Measured as the peak
# resident size of renders of 256^2 to 1024^2 pixels at 4 to 64 spp with 1 and 8 point lights on the 2-core
# development machine, within 10 % of this model:
RECORD_BYTES_PER_SAMPLE = 5        # replay record: object (int8) and primitive (int32) of each sample ...
RECORD_BYTES_PER_LIGHT = 1         # ... and one visibility flag (bool) per light
IMAGE_BYTES_PER_PIXEL = 12         # the float32 RGB image (its gradient as much again in a backward pass)
AOV_BYTES_PER_PIXEL = {"depth": 4, "mask": 4, "normal": 12, "albedo": 12, "triangle_id": 8}
CHUNK_BYTES_PER_SAMPLE = 64        # a forward chunk's rays, hits and radiance
REPLAY_CHUNK_BYTES_PER_SAMPLE = 1100  # a backward chunk's autograd graph (the replay of its samples)
MEMO_BYTES_PER_SAMPLE = 40         # samples kept for the replay when they fit in MEMO_CHUNKS chunks
MEMO_CHUNKS = 4
GIB = float(1 << 30)


def available_memory_bytes(meminfo: str | Path = "/proc/meminfo", cgroup: str | Path = "/sys/fs/cgroup"
                           ) -> int | None:
    """Memory a new allocation can get now, in bytes: MemAvailable of `meminfo`, lowered to what the process's
    cgroup (v2: memory.max minus memory.current under `cgroup`) leaves; os.sysconf's free pages where `meminfo`
    is missing; None when neither says."""
    available = None
    try:
        for line in Path(meminfo).read_text().splitlines():
            if line.startswith("MemAvailable:"):
                available = int(line.split()[1]) * 1024  # kB
                break
    except (OSError, ValueError, IndexError):
        available = None
    if available is None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, ValueError, OSError):
            return None
    try:
        limit = (Path(cgroup) / "memory.max").read_text().strip()
        if limit != "max":
            used = int((Path(cgroup) / "memory.current").read_text().strip())
            available = min(available, max(int(limit) - used, 0))
    except (OSError, ValueError):
        pass
    return int(available)


def render_memory_bytes(views: int, height: int, width: int, spp: int, lights: int = 1,
                        aovs: Sequence[str] = (), grad: bool = False, chunk: int = 1 << 20) -> int:
    """Estimated peak bytes of ir.render for `views` images of height x width pixels at `spp` samples per pixel
    with `lights` lights and the AOVs `aovs`; `grad`: a backward pass follows. The model (constants above):
    record S (5 + lights) + pixels (12 (1 + grad) + AOVs) + min(S, C) (64 or 1100 with grad) + memo, where
    S = views height width spp samples and C = `chunk`."""
    pixels = views * height * width
    samples = pixels * spp
    per_pixel = IMAGE_BYTES_PER_PIXEL * (2 if grad else 1)
    per_pixel += sum(AOV_BYTES_PER_PIXEL.get(a, 12) for a in set(aovs) | ({"mask"} if "depth" in aovs else set()))
    working = min(samples, chunk) * (REPLAY_CHUNK_BYTES_PER_SAMPLE if grad else CHUNK_BYTES_PER_SAMPLE)
    memo = MEMO_BYTES_PER_SAMPLE * samples if grad and samples <= MEMO_CHUNKS * chunk else 0
    return (samples * (RECORD_BYTES_PER_SAMPLE + RECORD_BYTES_PER_LIGHT * lights) + pixels * per_pixel
            + working + memo)


def check_render_memory(scene, spp: int, aovs: Sequence[str] = (), grad: bool = False, chunk: int = 1 << 20,
                        available: int | None = None) -> int:
    """Refuse (ValueError) a render of `scene` (an ir.Scene) at `spp` that needs more memory than is available;
    -> the estimated bytes. The message names the camera, or spp when one sample per pixel would fit, and gives
    both figures. available: bytes (default available_memory_bytes()); INVRENDER_MEMORY_CHECK=0 skips the check."""
    cam = scene.cameras[0]
    views = scene.batch_size
    need = render_memory_bytes(views, cam.height, cam.width, spp, len(scene.lights), aovs, grad, chunk)
    if os.environ.get("INVRENDER_MEMORY_CHECK", "1") == "0":
        return need
    available = available_memory_bytes() if available is None else available
    if available is None or need <= available:
        return need
    one_spp = render_memory_bytes(views, cam.height, cam.width, 1, len(scene.lights), aovs, grad, chunk)
    field = "spp" if one_spp <= available else "camera"
    what = f"{cam.width}x{cam.height} pixels" + (f" x {views} views" if views > 1 else "")
    raise ValueError(f"{field}: {what} at {spp} spp needs ~{_gib(need)} GiB, more than the "
                     f"{_gib(available)} GiB available (set INVRENDER_MEMORY_CHECK=0 to try anyway)")


def _gib(n: int) -> str:
    g = n / GIB
    return f"{g:.3g}" if g < 1000 else f"{g:,.0f}"


# ---- geometry behind the scene's warnings ---------------------------------------------------------------------

def box_corners(points: torch.Tensor) -> torch.Tensor:
    """The 8 corners [8, 3] of the axis-aligned bounding box of points [N, 3] (float64)."""
    p = points.detach().double()
    lo, hi = p.amin(0), p.amax(0)
    pick = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=torch.bool)
    return torch.where(pick, hi, lo)


BOX_EDGES = torch.tensor([[i, i | 1 << k] for i in range(8) for k in range(3) if not i >> k & 1])  # [12, 2]


def boxes_in_view(camera, corners: torch.Tensor) -> torch.Tensor:
    """Whether the boxes with world-space corners [B, 8, 3] (box_corners' order, moved rigidly) may appear in
    `camera`'s image -> bool [B].

    The part of a box in front of the near plane z = near is a convex polytope whose vertices are the corners
    in front and the points where the box's 12 edges cross the plane; the box is out of view when none is in
    front or when the bounding rectangle of their projections misses the image. Conservative: False only when
    the box certainly does not appear."""
    R = camera.R.detach().double()
    t = camera.t.detach().double()
    Xc = corners @ R.T + t                                              # X_c = R X + t
    near = camera.near
    a, b = Xc[:, BOX_EDGES[:, 0]], Xc[:, BOX_EDGES[:, 1]]               # [B, 12, 3] edge end points
    za, zb = a[..., 2], b[..., 2]
    crosses = (za > near) != (zb > near)
    s = (near - za) / torch.where(crosses, zb - za, torch.ones_like(za))
    points = torch.cat([Xc, a + s[..., None] * (b - a)], 1)             # corners, then crossings at z = near
    valid = torch.cat([Xc[..., 2] > near, crosses], 1)
    z = torch.where(valid, points[..., 2], torch.ones_like(points[..., 2]))
    fx, fy, cx, cy = (float(getattr(camera, k).detach()) for k in ("fx", "fy", "cx", "cy"))
    u = fx * points[..., 0] / z + cx                                    # u = fx x / z + cx
    v = fy * points[..., 1] / z + cy
    inf = torch.tensor(math.inf, dtype=u.dtype)
    beside = ((torch.where(valid, u, -inf).amax(-1) < 0) | (torch.where(valid, u, inf).amin(-1) > camera.width)
              | (torch.where(valid, v, -inf).amax(-1) < 0) | (torch.where(valid, v, inf).amin(-1) > camera.height))
    return valid.any(-1) & ~beside


def winding_number(vertices: torch.Tensor, faces: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Generalised winding number w(p) = (1 / 4 pi) sum_f Omega_f(p) of the triangle mesh (vertices [V, 3],
    faces [F, 3]) at points [P, 3] -> [P] (float64): 1 inside a closed outward-wound surface, 0 outside,
    fractional near an open one. Omega_f, the signed solid angle of triangle (a, b, c) seen from p, by Van
    Oosterom and Strackee: tan(Omega / 2) = a . (b x c) / (|a||b||c| + (a . b)|c| + (b . c)|a| + (c . a)|b|),
    with a, b, c the corners relative to p."""
    tri = vertices.detach().double()[faces]                  # [F, 3, 3]
    out = []
    for p in points.detach().double().reshape(-1, 3):
        a, b, c = (tri - p).unbind(1)
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        num = (a * torch.linalg.cross(b, c)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out.append(2 * torch.atan2(num, den).sum() / (4 * math.pi))
    return torch.stack(out) if out else torch.zeros(0, dtype=torch.float64)


class SceneWarning(UserWarning):
    """Legal input that is probably a mistake: a camera that sees no object or sits inside one, a light inside
    an object, a scene without light, unknown keys in a JSON file."""


def warn_unknown_keys(data: dict, known: Sequence[str], name: str) -> None:
    """Warn (SceneWarning) about the keys of JSON object `data` that are not in `known`: they are ignored."""
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        warnings.warn(f"{name}: ignoring unknown keys {unknown[:8]} (expected {', '.join(known)})", SceneWarning,
                      stacklevel=3)
