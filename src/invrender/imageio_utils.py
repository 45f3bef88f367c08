"""Image files <-> linear radiance tensors [H, W, 3] float32, and the writers every output file goes through.

8-bit (or 16-bit) PNG / JPEG files hold sRGB-encoded values and are converted to linear on read; `.npy` holds
linear values as they are (never pickled objects); `.exr` is OpenEXR, read and written by the `openexr` package
(read: every compression, HALF or FLOAT channels; write: uncompressed FLOAT). A damaged or truncated file ends
in a one-line ValueError naming the path and what is wrong with it.

Every writer is atomic: the file is written under a temporary name in the destination folder, flushed to disk,
then renamed over the destination (`atomic_write`), so a reader never sees a half-written file and a failed
write leaves the previous file as it was. `check_out_dir` refuses an output folder that cannot be written or
whose disk is full, before a command starts its work.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

_LDR = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MAX_PIXELS = 1 << 28  # the largest image a loader accepts: 268 M pixels, 3.2 GB as float32 RGB
MIN_FREE_BYTES = 16 << 20  # the free disk space an output folder must have before a command starts


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1 piecewise curve), any shape."""
    x = torch.as_tensor(x)
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """Linear values -> sRGB encoding (IEC 61966-2-1), clamped to [0, 1] first, any shape: V = 12.92 L for
    L ≤ 0.0031308, V = 1.055 L^(1/2.4) − 0.055 above. Differentiable: the power is taken of max(L, 0.0031308), so
    its derivative stays finite on the linear segment."""
    x = torch.as_tensor(x).clamp(0, 1)
    return torch.where(x <= 0.0031308, x * 12.92, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)


# ---- reading ----------------------------------------------------------------------------------------------------

def _reason(exc: BaseException) -> str:
    """The first line of a library's error message (some span several lines)."""
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _check_size(shape: tuple[int, ...], path: Path) -> None:
    if len(shape) >= 2 and shape[0] * shape[1] > MAX_PIXELS:
        raise ValueError(f"path: {str(path)!r} is a {shape[1]}x{shape[0]} image, more than the {MAX_PIXELS} "
                         "pixels a loader accepts")


def _as_rgb(a: np.ndarray, path: Path) -> torch.Tensor:
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[-1] not in (1, 2, 3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"path: {str(path)!r} is not an image [H, W, 1|3|4] (shape {list(a.shape)})")
    if a.shape[-1] in (1, 2):
        a = np.repeat(a[..., :1], 3, -1)
    return torch.from_numpy(np.ascontiguousarray(a[..., :3], dtype=np.float32))


def _read_npy(path: Path) -> np.ndarray:
    """A .npy array of numbers, never unpickled; its header is checked before its data are read."""
    with open(path, "rb") as f:
        is_npy = f.read(len(np.lib.format.MAGIC_PREFIX)) == np.lib.format.MAGIC_PREFIX
    if not is_npy:
        raise ValueError(f"path: {str(path)!r} is not a .npy file (no NumPy header)")
    try:
        a = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"path: {str(path)!r} is not a readable .npy array ({_reason(exc)})") from None
    if a.dtype.kind not in "biuf":
        raise ValueError(f"path: {str(path)!r} holds {a.dtype} values, expected numbers")
    _check_size(a.shape, path)
    return np.array(a, dtype=np.float32)


def _is_16bit_colour_png(path: Path) -> bool:
    """Whether the PNG header says 16 bits per sample and colour (grey + alpha, RGB or RGBA): bit depth and
    colour type are bytes 24 and 25 of every PNG file (its IHDR chunk comes first)."""
    with open(path, "rb") as f:
        head = f.read(26)
    return len(head) == 26 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[24] == 16 and head[25] in (4, 2, 6)


def _read_ldr(path: Path) -> np.ndarray:
    """An 8- or 16-bit PNG / JPEG / BMP / TIFF -> [H, W, C] sRGB-encoded values in [0, 1]."""
    import imageio.v3 as iio
    from PIL import Image, UnidentifiedImageError

    try:
        Image.open(path).close()  # reads the header only
    except (UnidentifiedImageError, OSError):
        raise ValueError(f"path: {str(path)!r} has no complete PNG, JPEG, BMP or TIFF header (not an image, or "
                         "truncated)") from None
    try:
        a = iio.imread(path)  # Pillow: it checks the data stream (truncation, checksums) as it decodes
    except Exception as exc:  # Pillow and imageio raise OSError, SyntaxError, ValueError ... for a damaged file
        raise ValueError(f"path: {str(path)!r} is not a readable image ({_reason(exc)})") from None
    if a.dtype == np.uint8 and _is_16bit_colour_png(path):
        # Pillow decodes 16-bit colour PNGs to 8 bits; OpenCV keeps the 16 (the stream was checked above)
        import cv2

        bgr = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
        if bgr is None:
            raise ValueError(f"path: {str(path)!r} is not a readable 16-bit PNG image")
        a = bgr[..., [2, 1, 0, 3][:bgr.shape[-1]]] if bgr.ndim == 3 and bgr.shape[-1] >= 3 else bgr
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"path: {str(path)!r}: expected an 8- or 16-bit image, got {a.dtype}")
    _check_size(a.shape, path)
    return a.astype(np.float32) / np.iinfo(a.dtype).max


def _read_exr(path: Path) -> np.ndarray:
    """Part 0 of an OpenEXR file -> [H, W, C] float32: channels R, G, B (and A), or Y, or its only channel."""
    import OpenEXR

    name = str(path)
    if not OpenEXR.isOpenExrFile(name):
        raise ValueError(f"path: {name!r} is not an OpenEXR file (no OpenEXR magic number)")
    try:
        header = OpenEXR.File(name, header_only=True).header()
    except Exception:  # the bindings raise RuntimeError or ValueError for a header they cannot parse
        raise ValueError(f"path: {name!r}: the OpenEXR file's header is truncated or corrupt") from None
    if header.get("type") in (OpenEXR.deepscanline, OpenEXR.deeptile):
        raise ValueError(f"path: {name!r} is a deep OpenEXR image (several samples per pixel); expected a flat one")
    (x0, y0), (x1, y1) = header["dataWindow"]
    _check_size((int(y1) - int(y0) + 1, int(x1) - int(x0) + 1), path)
    try:
        with OpenEXR.File(name, separate_channels=True) as f:
            channels = {c: ch.pixels for c, ch in f.channels().items()}
    except Exception:  # the library reports the cause on the console; a bare "0 parts" error follows it
        raise ValueError(f"path: {name!r}: the OpenEXR file's pixel data are truncated or corrupt") from None
    names = sorted(channels)
    order = next((o for o in (("R", "G", "B", "A"), ("R", "G", "B"), ("Y",)) if set(o) <= set(names)),
                 tuple(names) if len(names) == 1 else None)
    if order is None:
        raise ValueError(f"path: {name!r} has the OpenEXR channels {names}; expected R, G, B (and A), Y or one")
    planes = [channels[c] for c in order]
    if any(p.dtype not in (np.float16, np.float32) for p in planes):
        raise ValueError(f"path: {name!r}: OpenEXR channels {list(order)} must hold HALF or FLOAT values")
    if len({p.shape for p in planes}) > 1:
        raise ValueError(f"path: {name!r}: OpenEXR channels {list(order)} are sampled at different resolutions")
    return np.stack(planes, -1).astype(np.float32)


def read_image(path: str | Path) -> torch.Tensor:
    """Read an image file as linear radiance [H, W, 3] float32 (alpha dropped, grey expanded to RGB).

    path: a .png / .jpg / .bmp / .tif (8- or 16-bit sRGB, converted to linear), .npy (linear) or .exr (linear)
    file. A missing, damaged, truncated or oversized file, or one with NaN or infinite values, raises ValueError
    naming the path and the fault."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: no such image file: {str(p)!r}")
    if p.stat().st_size == 0:
        raise ValueError(f"path: {str(p)!r} is an empty file")
    ext = p.suffix.lower()
    if ext == ".npy":
        img = _as_rgb(_read_npy(p), p)
    elif ext == ".exr":
        img = _as_rgb(_read_exr(p), p)
    elif ext in _LDR:
        img = srgb_to_linear(_as_rgb(_read_ldr(p), p))
    else:
        raise ValueError(f"path: unsupported image type {ext!r} ({str(p)!r}); expected .png, .jpg, .npy or .exr")
    if not bool(torch.isfinite(img).all()):
        raise ValueError(f"path: {str(p)!r} contains NaN or infinite values")
    return img


# ---- writing ----------------------------------------------------------------------------------------------------

def _check_image(img, name: str = "img") -> np.ndarray:
    a = img.detach().to("cpu", torch.float32).numpy() if isinstance(img, torch.Tensor) else np.asarray(img, np.float32)
    if a.ndim != 3 or a.shape[-1] not in (1, 3, 4):
        raise ValueError(f"{name}: expected an image [H, W, 1|3|4], got shape {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


def check_out_dir(path: str | Path, name: str = "--out", need_bytes: int = MIN_FREE_BYTES) -> Path:
    """The output folder `path`, created if missing, once it is known to take files: a file in its place, a
    folder that cannot be created or written into, or less than `need_bytes` free on its disk raises ValueError
    naming `name`. Call it before the work whose results go there."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{name}: {str(p)!r} is a file, expected a folder for the outputs")
    try:
        p.mkdir(parents=True, exist_ok=True)
        probe = p / f".invrender-write-test.{secrets.token_hex(4)}"
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"{name}: cannot write into the folder {str(p)!r} ({exc.strerror or exc})") from None
    free = shutil.disk_usage(p).free
    if free < need_bytes:
        raise ValueError(f"{name}: the disk of {str(p)!r} has {free / 2**20:.1f} MiB free; the outputs need "
                         f"{need_bytes / 2**20:.0f} MiB")
    return p


def atomic_write(path: str | Path, write: Callable[[str], object]) -> Path:
    """Call write(tmp) on a temporary file next to `path` (same folder and suffix), flush it to disk, then rename
    it to `path`. On any failure the temporary file is removed and `path` keeps its previous content."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.parent / f".{p.stem}.{secrets.token_hex(4)}.tmp{p.suffix}"
    try:
        # created here (exclusively, with the usual permissions) before the writer opens it by name
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        write(str(tmp))
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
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

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.save(f, a, allow_pickle=False)

    return atomic_write(path, write)


def write_exr(path: str | Path, img: torch.Tensor) -> Path:
    """Write linear radiance [H, W, C] as an uncompressed FLOAT OpenEXR file (channels Y, or R, G, B[, A]),
    atomically. Uncompressed: a noisy float render shrinks by a fifth under ZIP, which takes 3.5x as long to
    write (1024x1024 RGB: 46 ms against 164 ms)."""
    import OpenEXR

    a = _check_image(img)
    names = {1: "Y", 3: "RGB", 4: "RGBA"}[a.shape[-1]]
    channels = {c: np.ascontiguousarray(a[..., i]) for i, c in enumerate(names)}
    header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
    return atomic_write(path, lambda tmp: OpenEXR.File(header, channels).write(tmp))


def write_json(path: str | Path, data) -> Path:
    """Write `data` as indented strict JSON (NaN not allowed), atomically."""
    import json

    text = json.dumps(data, indent=2, allow_nan=False)
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text + "\n"))


def save_figure(path: str | Path, fig, dpi: int = 90) -> Path:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
    finally:
        plt.close(fig)


def write_checkpoint(path: str | Path, state: dict) -> Path:
    """Write a dict of tensors and plain values with torch.save, atomically (a run killed while writing leaves
    the previous file)."""
    return atomic_write(path, lambda tmp: torch.save(state, tmp))


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write named arrays as one uncompressed .npz (no pickled objects), atomically."""
    return atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


def write_ply(path: str | Path, vertices: torch.Tensor, faces: torch.Tensor) -> Path:
    """Write a triangle mesh (vertices [V, 3], faces [F, 3]) as binary PLY, atomically."""
    import trimesh

    mesh = trimesh.Trimesh(vertices.detach().double().cpu().numpy(), faces.cpu().numpy(), process=False)
    return atomic_write(path, lambda tmp: mesh.export(tmp, file_type="ply"))


def append_json_line(path: str | Path, data: dict) -> Path:
    """Append `data` as one line of strict JSON to a JSON-lines file (created if missing), flushed to disk before
    returning: one write of the whole line, so a run killed while writing leaves at most a partial last line
    (`read_json_lines` skips it) and every earlier line intact."""
    import json

    line = (json.dumps(data, allow_nan=False) + "\n").encode()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)
    return p


def read_json_lines(path: str | Path, repair: bool = False) -> list[dict]:
    """The objects of a JSON-lines file, one per complete line; a last line cut short (no newline, or not JSON)
    and whatever follows it is left out, and with `repair` cut from the file (atomically), so that lines
    appended next start on a line of their own."""
    import json

    out, kept = [], 0
    text = Path(path).read_text()
    for line in text.splitlines(keepends=True):
        if not line.endswith("\n"):
            break
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
        kept += len(line)
    if repair and kept < len(text):
        atomic_write(path, lambda tmp: Path(tmp).write_text(text[:kept]))
    return out


def write_gif(path: str | Path, frames: list[torch.Tensor], fps: float = 5.0) -> Path:
    """Write linear radiance frames [H, W, 3] (one size) as a looping animated GIF of their sRGB colours,
    atomically."""
    import imageio.v3 as iio

    encoded = np.stack([(linear_to_srgb(torch.from_numpy(_check_image(f))).numpy() * 255 + 0.5).astype(np.uint8)
                        for f in frames])
    return atomic_write(path, lambda tmp: iio.imwrite(tmp, encoded, extension=".gif", duration=1000.0 / fps,
                                                       loop=0))
