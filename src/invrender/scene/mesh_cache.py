"""An on-disk cache of what is derived from a mesh's content once (its cleaned visible surface), so that a
large model's first render in a new process does not pay for it again.

Entries are keyed by a SHA-256 of the arrays they derive from and of the source of the code that derives them
(an edit to that code starts a new entry), never by a file's path. They live in $INVRENDER_CACHE (default
~/.cache/invrender; "off" turns the cache off) as .npz files without pickled objects, written atomically; one
that cannot be read is recomputed and written again.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch

from ..imageio_utils import write_npz

MIN_FACES = 50_000  # meshes smaller than this are derived again (milliseconds) rather than cached


def cache_dir() -> Path | None:
    """The cache folder, or None when $INVRENDER_CACHE is "off"."""
    where = os.environ.get("INVRENDER_CACHE", "")
    if where.lower() == "off":
        return None
    return Path(where) if where else Path.home() / ".cache" / "invrender"


def content_key(kind: str, arrays: list[torch.Tensor | None], code: list[Path]) -> str:
    """SHA-256 of `kind`, the arrays (dtype, shape and bytes; None counts too) and the source files `code`."""
    h = hashlib.sha256(kind.encode())
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = a.detach().cpu().contiguous()
        h.update(f"{a.dtype}{tuple(a.shape)}".encode())
        h.update(a.numpy().tobytes())
    for path in code:
        h.update(path.read_bytes())
    return h.hexdigest()


def load(kind: str, key: str) -> dict[str, np.ndarray] | None:
    """The arrays stored under `key`, or None (absent, unreadable, or the cache off)."""
    folder = cache_dir()
    if folder is None:
        return None
    path = folder / kind / f"{key}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except (OSError, ValueError, KeyError, EOFError):
        return None


def store(kind: str, key: str, arrays: dict[str, np.ndarray]) -> None:
    """Store arrays under `key`; a cache that cannot be written is skipped (it only saves time)."""
    folder = cache_dir()
    if folder is None:
        return
    try:
        write_npz(folder / kind / f"{key}.npz", arrays)
    except OSError:
        pass
