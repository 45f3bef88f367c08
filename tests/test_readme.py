"""The README's quick starts run as written on a fresh clone.

The Python quick start (every ```python block of README.md) is executed in a fresh temporary folder, then each
`invrender ...` line of the command-line quick start (the ```sh blocks, with backslash continuations joined)
runs in the same folder through `invrender.cli.main`, the function the `invrender` command calls. The test checks
what a user would look at: the images exist, have the shape asked for and show something, and the pose
solver ends nearer the true pose than it started.
"""

from __future__ import annotations

import json
import math
import re
import shlex
from pathlib import Path

import pytest
import torch

from invrender.cli import main
from invrender.imageio_utils import read_image
from invrender.scene.pose import Pose, rotation_error_deg

README = Path(__file__).resolve().parent.parent / "README.md"
FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.MULTILINE | re.DOTALL)


def blocks(language: str) -> list[str]:
    """The README's fenced code blocks of one language, in order."""
    return [body for lang, body in FENCE.findall(README.read_text(encoding="utf-8")) if lang == language]


def command_lines(text: str) -> list[list[str]]:
    """The `invrender ...` commands of a shell block as argument lists (continuations joined, comments dropped)."""
    joined = re.sub(r"\\\n\s*", " ", text)
    return [shlex.split(line, comments=True) for line in joined.splitlines() if line.strip().startswith("invrender ")]


def pose_errors(pose: Pose, truth: Pose) -> tuple[float, float]:
    """(translation error in scene units, rotation error in degrees) of `pose` against `truth`."""
    return float((pose.t - truth.t).norm()), float(rotation_error_deg(pose.R, truth.R))


def test_readme_keeps_its_two_commands_and_stays_short():
    assert "make demo" in README.read_text(encoding="utf-8")
    assert "make test" in README.read_text(encoding="utf-8")
    assert README.stat().st_size < 8000


def test_the_quick_starts_run_as_written(tmp_path, monkeypatch):
    python, shell = blocks("python"), blocks("sh")
    assert python, "README.md has no ```python quick start"
    commands = [c for block in shell for c in command_lines(block)]
    assert commands, "README.md has no ```sh block of invrender commands"
    monkeypatch.chdir(tmp_path)

    # -- Python: run each block as a script would, in this folder
    namespace: dict = {"__name__": "__main__"}
    for code in python:
        exec(compile(code, str(README), "exec"), namespace)
    img = namespace["img"].detach()
    assert img.dim() == 3 and img.shape[-1] == 3
    assert torch.isfinite(img).all() and float(img.max()) > 0 and float((img > 0).float().mean()) > 0.01
    check = namespace["check"]  # what the quick start prints: the user's first gradient check must pass
    assert check.passed, str(check)
    assert all(math.isfinite(g) for g in check.autodiff) and any(g != 0 for g in check.autodiff)
    out = namespace["out"]
    assert out["image"].shape == img.shape and float(out["mask"].sum()) > 0
    for name in ("satellite.ply", "camera.json", "light.json", "truth.json", "init.json"):
        assert (tmp_path / name).is_file(), name

    # -- command line: every invrender line, through the function the command calls
    for argv in commands:
        assert argv[0] == "invrender"
        assert main(argv[1:]) == 0, " ".join(argv)

    outs = {Path(argv[argv.index("--out") + 1]): argv for argv in commands}
    for folder, argv in outs.items():
        if argv[1] != "render":
            continue
        image = read_image(tmp_path / folder / "image.png")
        size = int(argv[argv.index("--size") + 1]) if "--size" in argv else None
        if size is not None:
            assert tuple(image.shape) == (size, size, 3)
        else:
            camera = json.loads((tmp_path / "camera.json").read_text())
            assert tuple(image.shape) == (camera["height"], camera["width"], 3)
        assert float(image.max()) > 0 and float((image > 0).float().mean()) > 0.01, f"{folder}: an empty image"

    pose_runs = [(folder, argv) for folder, argv in outs.items() if argv[1] == "pose"]
    assert pose_runs, "the command-line quick start solves no pose"
    for folder, argv in pose_runs:
        result = json.loads((tmp_path / folder / "result.json").read_text())
        for name in ("final.png", "difference.png", "convergence.png"):
            assert (tmp_path / folder / name).is_file(), name
        found = Pose.from_json(result["pose"])
        truth = Pose.from_json(json.loads((tmp_path / argv[argv.index("--truth") + 1]).read_text()))
        init = Pose.from_json(json.loads((tmp_path / argv[argv.index("--init") + 1]).read_text()))

        (t0, r0), (t1, r1) = pose_errors(init, truth), pose_errors(found, truth)
        assert math.isfinite(t1) and math.isfinite(r1)
        assert t1 < 0.5 * t0 and r1 < 0.5 * r0, f"start {t0:.3f} m / {r0:.2f} deg, end {t1:.3f} m / {r1:.2f} deg"


@pytest.mark.parametrize("text, expected", [
    ("invrender render --a 1 \\\n    --b 2\n", [["invrender", "render", "--a", "1", "--b", "2"]]),
    ("# a comment\ninvrender pose --x y  # why\nls\n", [["invrender", "pose", "--x", "y"]]),
])
def test_command_lines_parse_as_a_shell_would(text, expected):
    assert command_lines(text) == expected


def test_fences_are_found():
    text = "a\n```python\nx = 1\n```\n```sh\ninvrender render\n```\n"
    assert [(lang, body) for lang, body in FENCE.findall(text)] == [("python", "x = 1\n"), ("sh", "invrender render\n")]
