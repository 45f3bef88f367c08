"""Checkpoints of long optimisations (fit, reconstruct): written atomically, resumed only by the same run.

A checkpoint is a dict of tensors and plain values saved with torch.save through `atomic_write` (a reader never
sees half a file; a run killed while writing leaves the previous checkpoint), tagged with a format version and
the digest of what the run depends on (`digest`), and read back with torch.load(weights_only=True), which runs
no code from the file.
"""

from __future__ import annotations

import contextlib
import hashlib
import signal
from collections.abc import Iterable
from pathlib import Path

import torch

from ..imageio_utils import write_checkpoint

CHECKPOINT = "checkpoint.pt"
VERSION = 1


class RunInterrupted(Exception):
    """Raised by a long task (fit, reconstruct) after Ctrl-C or SIGTERM, once its checkpoint and a partial result
    (`.result`) are saved."""

    def __init__(self, result):
        super().__init__(f"interrupted after iteration {result.iterations}; checkpoint saved")
        self.result = result


def digest(tensors: Iterable[tuple[str, torch.Tensor]], settings: dict) -> str:
    """sha256 over named tensors (their names, shapes and float64 values) and the repr of `settings` (sorted):
    the identity of a run's inputs, so that a checkpoint resumes only the run that wrote it."""
    h = hashlib.sha256()
    for name, t in tensors:
        h.update(name.encode())
        h.update(repr(tuple(t.shape)).encode())
        h.update(t.detach().double().contiguous().cpu().numpy().tobytes())
    h.update(repr(sorted(settings.items())).encode())
    return h.hexdigest()


def save_checkpoint(path: str | Path, state: dict, run_digest: str) -> Path:
    """Write `state` (tensors, numbers, strings, lists and dicts of them) to `path` atomically."""
    full = {**state, "version": VERSION, "fingerprint": run_digest}
    return write_checkpoint(path, full)


def load_checkpoint(path: str | Path, run_digest: str, command: str) -> dict:
    """The state saved at `path` by the run with digest `run_digest`; a damaged file, another version or another
    run's checkpoint raises ValueError("resume: ...") naming the file (`command` names the command)."""
    try:
        state = torch.load(path, weights_only=True)
    except Exception as exc:  # a damaged file: say which, never a traceback from torch's unpickler
        raise ValueError(f"resume: cannot read the checkpoint {str(path)!r} ({type(exc).__name__}: "
                         f"{str(exc)[:200]})") from None
    if not isinstance(state, dict) or state.get("version") != VERSION:
        raise ValueError(f"resume: {str(path)!r} is not a checkpoint of this version of invrender {command}")
    if state.get("fingerprint") != run_digest:
        raise ValueError(f"resume: the checkpoint {str(path)!r} belongs to a {command} run with other inputs or "
                         "settings; resume with the same ones or write to another --out folder")
    return state


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within: SIGTERM raises KeyboardInterrupt (so a killed run saves its checkpoint as Ctrl-C does)."""
    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave SIGTERM alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def output_folder(out: str | Path, resume: bool, command: str) -> Path:
    """The output folder of a run; one that holds an earlier run's checkpoint is refused unless `resume`, so
    that nothing there is overwritten."""
    p = Path(out)
    if (p / CHECKPOINT).is_file() and not resume:
        raise ValueError(f"out: {str(p)!r} holds the checkpoint of an earlier {command} run; pass --resume to "
                         "continue it, or give another folder (nothing there is overwritten)")
    return p
