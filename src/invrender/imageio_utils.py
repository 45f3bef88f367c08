"""Image files <-> linear radiance tensors [H, W, 3] float32.

8-bit (or 16-bit) PNG / JPEG files hold sRGB-encoded values and are converted to linear on read; `.npy`
holds linear values as they are; `.exr` is OpenEXR (read: uncompressed, ZIP or ZIPS scanline files with
HALF or FLOAT channels, other compressions such as PIZ through Mitsuba 3 when it is installed; write:
uncompressed FLOAT RGB). Writes are atomic (temporary file + os.replace).
"""

from __future__ import annotations

import os
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np
import torch

_LDR = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1 piecewise curve), any shape."""
    x = torch.as_tensor(x)
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """Linear values -> sRGB encoding, clamped to [0, 1] first, any shape."""
    x = torch.as_tensor(x).clamp(0, 1)
    return torch.where(x <= 0.0031308, x * 12.92, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


def _as_rgb(a: np.ndarray, path: Path) -> torch.Tensor:
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in (1, 2, 3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"path: {str(path)!r} is not an image [H, W, 1|3|4] (shape {list(a.shape)})")
    if a.shape[-1] in (1, 2):
        a = np.repeat(a[..., :1], 3, -1)
    return torch.from_numpy(np.ascontiguousarray(a[..., :3], dtype=np.float32))


def read_image(path: str | Path) -> torch.Tensor:
    """Read an image file as linear radiance [H, W, 3] float32 (alpha dropped, grey expanded to RGB)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: no such image file: {str(p)!r}")
    ext = p.suffix.lower()
    if ext == ".npy":
        img = _as_rgb(np.load(p, allow_pickle=False).astype(np.float32), p)
    elif ext == ".exr":
        try:
            img = _as_rgb(_read_exr(p), p)
        except _Unsupported:
            img = _as_rgb(_read_exr_mitsuba(p), p)
    elif ext in _LDR:
        import imageio.v3 as iio

        a = iio.imread(p)
        if a.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"path: {str(p)!r}: expected an 8- or 16-bit image, got {a.dtype}")
        img = srgb_to_linear(_as_rgb(a.astype(np.float32) / np.iinfo(a.dtype).max, p))
    else:
        raise ValueError(f"path: unsupported image type {ext!r} ({str(p)!r}); expected .png, .jpg, .npy or .exr")
    if not bool(torch.isfinite(img).all()):
        raise ValueError(f"path: {str(p)!r} contains NaN or infinite values")
    return img


def _check_image(img, name: str = "img") -> np.ndarray:
    a = img.detach().to("cpu", torch.float32).numpy() if isinstance(img, torch.Tensor) else np.asarray(img, np.float32)
    if a.ndim != 3 or a.shape[-1] not in (1, 3, 4):
        raise ValueError(f"{name}: expected an image [H, W, 1|3|4], got shape {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


def atomic_write(path: str | Path, write) -> Path:
    """Call write(tmp_path) on a temporary file next to `path`, then move it into place."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=p.suffix, dir=p.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def write_png(path: str | Path, img: torch.Tensor) -> Path:
    """Write linear radiance [H, W, C] as an 8-bit sRGB PNG (values clamped to [0, 1]), atomically."""
    import imageio.v3 as iio

    a = _check_image(img)
    encoded = (linear_to_srgb(torch.from_numpy(a)).numpy() * 255 + 0.5).astype(np.uint8)
    return atomic_write(path, lambda tmp: iio.imwrite(tmp, encoded[..., 0] if a.shape[-1] == 1 else encoded,
                                                       extension=".png"))


def write_npy(path: str | Path, img: torch.Tensor) -> Path:
    """Write linear radiance [H, W, C] float32 as .npy, atomically."""
    a = _check_image(img)

    def write(tmp):
        with open(tmp, "wb") as f:
            np.save(f, a)

    return atomic_write(path, write)


# ---- OpenEXR (scanline) -----------------------------------------------------------------------------------
_EXR_MAGIC = 20000630
_PIXEL_TYPES = {1: np.float16, 2: np.float32}  # HALF, FLOAT (UINT = 0 not supported)
_LINES_PER_BLOCK = {0: 1, 2: 1, 3: 16}  # NONE, ZIPS, ZIP


class _Unsupported(ValueError):
    """A valid OpenEXR file in a compression or layout the built-in reader does not decode."""


def _read_exr_mitsuba(path: Path) -> np.ndarray:
    """Decode an EXR the built-in reader cannot (e.g. PIZ, Mitsuba's default) with mitsuba.Bitmap."""
    try:
        import mitsuba as mi

        if mi.variant() is None:
            mi.set_variant("scalar_rgb")
        return np.array(mi.Bitmap(str(path)), dtype=np.float32)
    except Exception as exc:
        raise ValueError(f"path: {str(path)!r} uses an OpenEXR compression the built-in reader does not decode "
                         "(it reads uncompressed / ZIP / ZIPS) and Mitsuba 3 could not read it either "
                         f"({exc}); convert it to .npy") from None


def write_exr(path: str | Path, img: torch.Tensor) -> Path:
    """Write linear radiance [H, W, C] as an uncompressed FLOAT OpenEXR file (channels R, G, B[, A]), atomically."""
    a = _check_image(img)
    H, W, C = a.shape
    names = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}[C]
    order = sorted(range(C), key=lambda i: names[i])  # EXR stores channels in alphabetical order
    chlist = b"".join(names[i].encode() + b"\0" + struct.pack("<iBBBBii", 2, 0, 0, 0, 0, 1, 1) for i in order)

    def attr(name: str, kind: str, data: bytes) -> bytes:
        return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(data)) + data

    window = struct.pack("<iiii", 0, 0, W - 1, H - 1)
    header = (struct.pack("<ii", _EXR_MAGIC, 2) + attr("channels", "chlist", chlist + b"\0")
              + attr("compression", "compression", b"\0") + attr("dataWindow", "box2i", window)
              + attr("displayWindow", "box2i", window) + attr("lineOrder", "lineOrder", b"\0")
              + attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + attr("screenWindowCenter", "v2f", struct.pack("<ff", 0, 0))
              + attr("screenWindowWidth", "float", struct.pack("<f", 1.0)) + b"\0")
    line = 8 + W * C * 4
    offsets = len(header) + 8 * H + line * np.arange(H, dtype=np.int64)
    rows = np.ascontiguousarray(a[..., order].transpose(0, 2, 1).astype("<f4")).reshape(H, -1).view(np.uint8)
    prefix = np.zeros((H, 8), np.uint8)
    prefix[:, :4] = np.arange(H, dtype="<i4")[:, None].view(np.uint8)
    prefix[:, 4:] = np.full((H, 1), W * C * 4, dtype="<i4").view(np.uint8)

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(header + offsets.astype("<i8").tobytes() + np.concatenate([prefix, rows], 1).tobytes())

    return atomic_write(path, write)


def _read_exr(path: Path) -> np.ndarray:
    """Scanline OpenEXR -> [H, W, C] float32, channels in file (alphabetical) order rearranged to R, G, B, A."""
    data = path.read_bytes()
    if len(data) < 8 or struct.unpack_from("<i", data)[0] != _EXR_MAGIC:
        raise ValueError(f"path: {str(path)!r} is not an OpenEXR file")
    bad = _Unsupported(f"path: {str(path)!r} is not a scanline OpenEXR file this reader supports "
                       "(uncompressed / ZIP / ZIPS, HALF / FLOAT)")
    if data[5] & 0x02:
        raise bad
    pos, attrs = 8, {}
    while data[pos] != 0:
        name_end = data.index(b"\0", pos)
        kind_end = data.index(b"\0", name_end + 1)
        size = struct.unpack_from("<i", data, kind_end + 1)[0]
        attrs[data[pos:name_end].decode()] = data[kind_end + 5:kind_end + 5 + size]
        pos = kind_end + 5 + size
    pos += 1
    channels, c = [], 0
    raw = attrs["channels"]
    while raw[c] != 0:
        end = raw.index(b"\0", c)
        ptype = struct.unpack_from("<i", raw, end + 1)[0]
        if ptype not in _PIXEL_TYPES:
            raise bad
        channels.append((raw[c:end].decode(), _PIXEL_TYPES[ptype]))
        c = end + 17
    comp = attrs["compression"][0]
    if comp not in _LINES_PER_BLOCK:
        raise bad
    x0, y0, x1, y1 = struct.unpack("<iiii", attrs["dataWindow"])
    W, H = x1 - x0 + 1, y1 - y0 + 1
    per_block = _LINES_PER_BLOCK[comp]
    blocks = -(-H // per_block)
    offsets = np.frombuffer(data, "<i8", blocks, pos)
    widths = [W * np.dtype(t).itemsize for _, t in channels]
    starts = np.cumsum([0] + widths)
    out = {name: np.empty((H, W), np.float32) for name, _ in channels}
    for off in offsets:  # one step per block of 1 or 16 scanlines
        y, size = struct.unpack_from("<ii", data, int(off))
        n = min(per_block, y1 - y + 1)
        chunk = np.frombuffer(data, np.uint8, size, int(off) + 8)
        if comp != 0 and size < n * starts[-1]:  # ZIP: zlib of a byte-delta predictor over two interleaved halves
            t = np.frombuffer(zlib.decompress(chunk.tobytes()), np.uint8).astype(np.int64)
            d = ((np.cumsum(t) - 128 * np.arange(len(t))) % 256).astype(np.uint8)
            chunk = np.empty_like(d)
            half = (len(d) + 1) // 2
            chunk[0::2], chunk[1::2] = d[:half], d[half:]
        rows = chunk.reshape(n, starts[-1])
        for (name, t), a, b in zip(channels, starts[:-1], starts[1:]):
            out[name][y - y0:y - y0 + n] = np.ascontiguousarray(rows[:, a:b]).view(np.dtype(t).newbyteorder("<"))
    names = [n for n, _ in channels]
    order = [n for n in ("R", "G", "B", "A") if n in names] or names[:1]
    return np.stack([out[n] for n in order], -1)


def write_json(path: str | Path, data) -> Path:
    """Write `data` as indented strict JSON (NaN not allowed), atomically."""
    import json

    text = json.dumps(data, indent=2, allow_nan=False)
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text + "\n"))


def save_figure(path: str | Path, fig, dpi: int = 90) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    out = atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
    plt.close(fig)
    return out
