"""ExternalCommandBackend with a tiny renderer script, and the image I/O helpers it relies on."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import invrender as ir
from invrender.backends import ExternalCommandBackend, ExternalCommandError, RendererBackend
from invrender.imageio_utils import linear_to_srgb, read_image, srgb_to_linear, write_exr, write_npy, write_png

# draws a disc of radius 4 px at the pinhole projection (f = 50, centre (32, 24)) of each pose's t
RENDERER = """
import json, sys
from pathlib import Path
import numpy as np
sys.path.insert(0, {src!r})
from invrender.imageio_utils import write_png, write_npy
poses = json.loads(Path(sys.argv[1]).read_text())
out = Path(sys.argv[2])
ext = sys.argv[3] if len(sys.argv) > 3 else "png"
count = int(sys.argv[4]) if len(sys.argv) > 4 else len(poses)
size = int(sys.argv[5]) if len(sys.argv) > 5 else 64
for i, p in enumerate(poses[:count]):
    t = np.array(p["t"])
    u, v = 50 * t[0] / t[2] + 32, 50 * t[1] / t[2] + 24
    x, y = np.meshgrid(np.arange(size) + 0.5, np.arange(48) + 0.5)
    img = np.zeros((48, size, 3), np.float32)
    img[(x - u) ** 2 + (y - v) ** 2 < 16] = 0.5
    (write_png if ext == "png" else write_npy)(out / f"{{i:04d}}.{{ext}}", img)
"""


@pytest.fixture
def script(tmp_path):
    path = tmp_path / "renderer.py"
    path.write_text(RENDERER.format(src=str(Path(ir.__file__).parents[1])))
    return str(path)


POSES = [ir.Pose(translation=torch.tensor([0.2, -0.1, 2.0])), ir.Pose(translation=torch.tensor([-0.3, 0.2, 3.0]))]


@pytest.mark.parametrize("ext", ["png", "npy"])
def test_renders_disc_at_projection(script, ext):
    backend = ExternalCommandBackend([sys.executable, script, "{poses}", "{outdir}", ext], timeout_s=60)
    assert isinstance(backend, RendererBackend) and backend.width is None
    imgs = backend.render(POSES)
    assert imgs.shape == (2, 48, 64, 3) and imgs.dtype == torch.float32
    assert (backend.width, backend.height) == (64, 48)
    for img, p in zip(imgs, POSES):
        t = p.translation
        ys, xs = torch.nonzero(img[..., 0] > 0.1, as_tuple=True)
        c = torch.stack([xs.float().mean(), ys.float().mean()]) + 0.5
        expected = torch.stack([50 * t[0] / t[2] + 32, 50 * t[1] / t[2] + 24])
        assert float((c - expected).abs().max()) < 0.6
        assert float(img.max()) == pytest.approx(0.5, abs=3e-3)  # sRGB PNG decoded back to linear


def test_command_string_and_batched_pose(script):
    backend = ExternalCommandBackend(f"{sys.executable} {script} {{poses}} {{outdir}} npy")
    batched = ir.Pose(translation=torch.stack([p.translation for p in POSES]))
    assert torch.equal(backend.render(batched), backend.render(POSES))


def test_errors(script, tmp_path):
    fail = tmp_path / "fail.py"
    fail.write_text("import sys\nprint('bad things happened', file=sys.stderr)\nsys.exit(3)\n")
    with pytest.raises(ExternalCommandError, match=r"exit code 3(.|\n)*bad things happened"):
        ExternalCommandBackend([sys.executable, str(fail), "{poses}", "{outdir}"]).render(POSES)
    sleep = tmp_path / "sleep.py"
    sleep.write_text("import time\ntime.sleep(30)\n")
    with pytest.raises(ExternalCommandError, match="timed out"):
        ExternalCommandBackend([sys.executable, str(sleep), "{poses}", "{outdir}"], timeout_s=0.5).render(POSES)
    with pytest.raises(ExternalCommandError, match="0001"):  # writes only the first image
        ExternalCommandBackend([sys.executable, script, "{poses}", "{outdir}", "png", "1"]).render(POSES)
    with pytest.raises(ExternalCommandError, match="expected 32x48"):
        ExternalCommandBackend([sys.executable, script, "{poses}", "{outdir}"], width=32, height=48).render(POSES)
    with pytest.raises(ExternalCommandError, match="cannot run"):
        ExternalCommandBackend(["/nonexistent/renderer", "{poses}", "{outdir}"]).render(POSES)
    with pytest.raises(ValueError, match="placeholders"):
        ExternalCommandBackend([sys.executable, script, "{poses}"])
    with pytest.raises(ValueError, match="poses"):
        ExternalCommandBackend([sys.executable, script, "{poses}", "{outdir}"]).render(["not a pose"])


def test_srgb_roundtrip():
    x = torch.linspace(0, 1, 1001)
    assert torch.allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-6)
    assert float(srgb_to_linear(torch.tensor(0.5))) == pytest.approx(0.21404, abs=1e-5)
    assert float(linear_to_srgb(torch.tensor(2.0))) == pytest.approx(1.0, abs=1e-6)


def test_png_npy_exr_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.random((5, 7, 3)).astype(np.float32))
    write_png(tmp_path / "a.png", img)
    back = read_image(tmp_path / "a.png")
    assert back.shape == (5, 7, 3)
    assert float((linear_to_srgb(back) - linear_to_srgb(img)).abs().max()) <= 0.5 / 255 + 1e-6
    write_npy(tmp_path / "a.npy", img * 10)
    assert torch.equal(read_image(tmp_path / "a.npy"), img * 10)
    write_exr(tmp_path / "a.exr", img * 10)
    assert torch.equal(read_image(tmp_path / "a.exr"), img * 10)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.npy", "a.png"]  # no temporary files left
    with pytest.raises(ValueError, match="img"):
        write_png(tmp_path / "b.png", torch.zeros(4, 4))
    with pytest.raises(ValueError, match="path"):
        read_image(tmp_path / "missing.png")
