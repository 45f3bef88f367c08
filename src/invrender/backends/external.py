"""Any renderer as a black box: run the user's program once per batch of poses and read back its images.

Protocol: the backend writes `poses.json`, a JSON list of {"R": [[3x3]], "t": [3]} (object-to-camera, or
object-to-world when the program's camera has extrinsics; X = R X_o + t), into a fresh temporary folder,
substitutes `{poses}` (that file) and `{outdir}` (a folder next to it) in the command, runs it, and expects
one image per pose in `outdir`: `0000.png`, `0001.png`, ... (8-bit sRGB, converted to linear), or
`.npy` / `.exr` (linear). A .npy or .exr is preferred over a .png of the same index.
"""

from __future__ import annotations

import shlex
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import torch

from ..imageio_utils import read_image, write_json
from ..scene.pose import Pose
from .base import split_poses

_EXTENSIONS = (".npy", ".exr", ".png")


class ExternalCommandError(RuntimeError):
    """The external renderer failed, timed out, or wrote missing or mismatched images."""


class ExternalCommandBackend:
    """A RendererBackend that runs an external command.

    command: an argument list, or a string split into one like a shell would; it is run without a shell, so
    pipes, redirections, `;`, `$VARIABLES` and `$(...)` reach the program as literal arguments. `{poses}` and
    `{outdir}` are replaced in every argument. workdir: the command's working folder
    (default: the current one). timeout_s: the limit on one run, in seconds. width, height: the expected
    image size in pixels; when None they are taken from the first batch of images and enforced after.
    """

    def __init__(self, command: Sequence[str] | str, workdir: str | Path | None = None, timeout_s: float = 600.0,
                 width: int | None = None, height: int | None = None):
        args = shlex.split(command) if isinstance(command, str) else list(command)
        if not args or not all(isinstance(a, str) for a in args):
            raise ValueError(f"command: expected a non-empty list of strings or a command line, got {command!r}")
        if not any("{poses}" in a for a in args) or not any("{outdir}" in a for a in args):
            raise ValueError(f"command: must contain the placeholders {{poses}} and {{outdir}}, got {args!r}")
        if workdir is not None and not Path(workdir).is_dir():
            raise ValueError(f"workdir: no such folder: {str(workdir)!r}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: expected a positive number of seconds, got {timeout_s!r}")
        for name, v in (("width", width), ("height", height)):
            if v is not None and (not isinstance(v, int) or v <= 0):
                raise ValueError(f"{name}: expected a positive integer or None, got {v!r}")
        self.command, self.workdir, self.timeout_s = args, workdir, float(timeout_s)
        self._width, self._height = width, height

    @property
    def width(self) -> int | None:
        """Image width in pixels; None until given or learned from the first render."""
        return self._width

    @property
    def height(self) -> int | None:
        """Image height in pixels; None until given or learned from the first render."""
        return self._height

    def render(self, poses: Pose | Sequence[Pose]) -> torch.Tensor:
        """Run the command once for all poses -> linear images [B, H, W, 3] float32."""
        views = split_poses(poses)
        with tempfile.TemporaryDirectory(prefix="invrender_ext_") as tmp:
            pose_file, outdir = Path(tmp) / "poses.json", Path(tmp) / "out"
            outdir.mkdir()
            write_json(pose_file, [{"R": R.tolist(), "t": t.tolist()} for R, t in views])
            args = [a.replace("{poses}", str(pose_file)).replace("{outdir}", str(outdir)) for a in self.command]
            self._run(args)
            images = [self._read(outdir, i) for i in range(len(views))]
        sizes = {tuple(img.shape[:2]) for img in images}
        if len(sizes) > 1:
            raise ExternalCommandError(f"the command wrote images of different sizes (H, W): {sorted(sizes)}")
        H, W = sizes.pop()
        if self._width not in (None, W) or self._height not in (None, H):
            raise ExternalCommandError(f"the command wrote {W}x{H} images, expected {self._width}x{self._height}")
        self._width, self._height = W, H
        return torch.stack(images)

    def _run(self, args: list[str]) -> None:
        try:
            proc = subprocess.run(args, shell=False, cwd=self.workdir, capture_output=True, text=True,
                                  timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            raise ExternalCommandError(f"the command {shlex.join(args)} timed out after {self.timeout_s:g} s") from None
        except OSError as exc:
            raise ExternalCommandError(f"cannot run the command {shlex.join(args)}: {exc}") from None
        if proc.returncode != 0:
            tail = "\n".join(proc.stderr.strip().splitlines()[-20:])
            raise ExternalCommandError(f"the command {shlex.join(args)} failed with exit code {proc.returncode}; "
                                       f"stderr ends with:\n{tail}")

    @staticmethod
    def _read(outdir: Path, index: int) -> torch.Tensor:
        for ext in _EXTENSIONS:
            path = outdir / f"{index:04d}{ext}"
            if path.is_file():
                try:
                    return read_image(path)
                except ValueError as exc:
                    raise ExternalCommandError(f"the command wrote an unreadable image: {exc}") from None
        found = sorted(p.name for p in outdir.iterdir())[:10]
        raise ExternalCommandError(f"the command wrote no image {index:04d}{{{','.join(_EXTENSIONS)}}} for pose "
                                   f"{index}; the output folder holds {found}")
