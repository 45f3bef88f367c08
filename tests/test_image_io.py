"""Image files through the maintained libraries: OpenEXR in every compression, HALF and FLOAT (the `openexr`
package), 16-bit PNG at full precision, and damaged files (empty, foreign, truncated, corrupt) refused with one
line naming the path and the fault."""

import cv2
import numpy as np
import OpenEXR
import pytest
import torch

from invrender.cli import main
from invrender.imageio_utils import MAX_PIXELS, read_image, srgb_to_linear, write_exr, write_npy, write_png

LOSSLESS = ["NO", "RLE", "ZIPS", "ZIP", "PIZ"]
LOSSY = ["PXR24", "B44", "DWAA"]


def _values(shape=(37, 29, 3), seed=0) -> np.ndarray:
    return (np.random.default_rng(seed).random(shape) * 4).astype(np.float32)


def _write_with_openexr(path, a: np.ndarray, compression: str, dtype) -> None:
    channels = {c: np.ascontiguousarray(a[..., i].astype(dtype)) for i, c in enumerate("RGBA"[:a.shape[-1]])}
    header = {"compression": getattr(OpenEXR, f"{compression}_COMPRESSION"), "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, channels).write(str(path))


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
@pytest.mark.parametrize("compression", LOSSLESS)
def test_exr_every_lossless_compression(tmp_path, compression, dtype):
    a = _values()
    _write_with_openexr(tmp_path / "a.exr", a, compression, dtype)
    assert np.array_equal(read_image(tmp_path / "a.exr").numpy(), a.astype(dtype).astype(np.float32))


@pytest.mark.parametrize("compression", LOSSY)
def test_exr_lossy_compressions_decode_as_the_library_does(tmp_path, compression):
    a = _values()
    _write_with_openexr(tmp_path / "a.exr", a, compression, np.float16)
    with OpenEXR.File(str(tmp_path / "a.exr"), separate_channels=True) as f:
        expected = np.stack([f.channels()[c].pixels for c in "RGB"], -1).astype(np.float32)
    assert np.array_equal(read_image(tmp_path / "a.exr").numpy(), expected)


def test_exr_write_roundtrip_float(tmp_path):
    a = _values((6, 5, 4))
    write_exr(tmp_path / "rgba.exr", torch.from_numpy(a))
    header = OpenEXR.File(str(tmp_path / "rgba.exr"), header_only=True).header()
    assert header["compression"] == OpenEXR.NO_COMPRESSION
    assert sorted(c.name for c in header["channels"]) == ["A", "B", "G", "R"]
    assert np.array_equal(read_image(tmp_path / "rgba.exr").numpy(), a[..., :3])  # alpha dropped
    write_exr(tmp_path / "y.exr", torch.from_numpy(a[..., :1]))
    assert np.array_equal(read_image(tmp_path / "y.exr").numpy(), np.repeat(a[..., :1], 3, -1))


def test_exr_channels_it_cannot_use(tmp_path):
    OpenEXR.File({}, {"Z": np.ones((3, 4), np.uint32)}).write(str(tmp_path / "uint.exr"))
    with pytest.raises(ValueError, match="HALF or FLOAT"):
        read_image(tmp_path / "uint.exr")
    OpenEXR.File({}, {"U": np.ones((3, 4), np.float32), "V": np.ones((3, 4), np.float32)}).write(
        str(tmp_path / "uv.exr"))
    with pytest.raises(ValueError, match=r"channels \['U', 'V'\]"):
        read_image(tmp_path / "uv.exr")


def test_exr_with_an_absurd_size_refused_before_decoding(tmp_path):
    path = tmp_path / "big.exr"
    write_exr(path, torch.ones(4, 4, 3))
    data = bytearray(path.read_bytes())
    at = data.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4  # after the attribute's size
    data[at:at + 16] = np.array([0, 0, 99999, 99999], "<i4").tobytes()
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"100000x100000 image, more than the {MAX_PIXELS} pixels"):
        read_image(path)


def test_png_16_bit_colour_at_full_precision(tmp_path):
    a = (np.random.default_rng(1).random((9, 11, 3)) * 65535).astype(np.uint16)
    assert cv2.imwrite(str(tmp_path / "a.png"), a[..., ::-1])  # OpenCV takes BGR
    expected = srgb_to_linear(torch.from_numpy(a.astype(np.float32) / 65535))
    assert torch.allclose(read_image(tmp_path / "a.png"), expected, atol=1e-6)
    assert cv2.imwrite(str(tmp_path / "g.png"), a[..., 0])
    assert torch.allclose(read_image(tmp_path / "g.png"), expected[..., :1].expand(9, 11, 3), atol=1e-6)


def _files(tmp_path) -> dict[str, bytes]:
    img = torch.from_numpy(_values((40, 30, 3)) / 4)
    write_png(tmp_path / "ok.png", img)
    write_exr(tmp_path / "ok.exr", img)
    write_npy(tmp_path / "ok.npy", img)
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "ok.jpg", (img.numpy() * 255).astype(np.uint8))
    return {ext: (tmp_path / f"ok{ext}").read_bytes() for ext in (".png", ".exr", ".npy", ".jpg")}


def _damaged(data: bytes, fault: str) -> bytes:
    if fault == "empty":
        return b""
    if fault == "foreign":
        return b"<html>not an image</html>\n" * 20
    if fault == "header only":
        return data[:24]
    if fault == "half":
        return data[:len(data) // 2]
    if fault == "last bytes cut":
        return data[:-40]
    raise AssertionError(fault)


FAULTS = ["empty", "foreign", "header only", "half", "last bytes cut"]


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("ext", [".png", ".exr", ".npy", ".jpg"])
def test_damaged_files_end_in_one_line_naming_the_path(tmp_path, ext, fault):
    if (ext, fault) == (".png", "last bytes cut"):
        pytest.skip("only the IEND trailer is cut: the pixels are all there, and the file reads")
    data = _files(tmp_path)[ext]
    path = tmp_path / f"bad{ext}"
    path.write_bytes(_damaged(data, fault))
    with pytest.raises(ValueError) as info:
        read_image(path)
    message = str(info.value)
    assert message.startswith("path: ") and str(path) in message, message
    assert "\n" not in message, message
    assert info.value.__cause__ is None or isinstance(info.value.__cause__, ValueError)


def test_corrupt_png_data_stream(tmp_path):
    data = bytearray(_files(tmp_path)[".png"])
    mid = len(data) // 2
    data[mid:mid + 16] = bytes(16)  # inside the compressed pixels: the checksums no longer match
    (tmp_path / "bad.png").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="is not a readable image"):
        read_image(tmp_path / "bad.png")


def test_cli_refuses_a_truncated_image_in_one_line(tmp_path, capsys):
    import trimesh

    trimesh.creation.box().export(tmp_path / "box.obj")
    (tmp_path / "cam.json").write_text('{"fx": 40, "fy": 40, "cx": 16, "cy": 16, "width": 32, "height": 32}')
    (tmp_path / "pose.json").write_text('{"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 5]}')
    (tmp_path / "light.json").write_text('{"type": "point", "position": [0, 0, 0], "intensity": 10}')
    write_png(tmp_path / "image.png", torch.full((32, 32, 3), 0.5))
    data = (tmp_path / "image.png").read_bytes()
    (tmp_path / "image.png").write_bytes(data[:len(data) // 2])
    code = main(["pose", "--mesh", str(tmp_path / "box.obj"), "--image", str(tmp_path / "image.png"),
                 "--camera", str(tmp_path / "cam.json"), "--init", str(tmp_path / "pose.json"),
                 "--light", str(tmp_path / "light.json"), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "image" in err and "image.png" in err, err
