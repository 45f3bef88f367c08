"""The worker threads that split a batch of independent rows over the cores: Embree's ray queries and the compiled
loops release the GIL, so one pool of Python threads runs them side by side without a second OpenMP pool."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import numpy as np
import torch

MIN_SPLIT = 16384  # below this many rows one thread does it all (the hand-off costs more than it saves)

_POOL: ThreadPoolExecutor | None = None


def threads() -> int:
    """Worker threads: the cores, at most 8."""
    return max(1, min(8, os.cpu_count() or 1))


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=threads())
    return _POOL


def split(n: int) -> list[slice]:
    """Rows 0 .. n-1 cut into one contiguous slice per thread (a single slice below MIN_SPLIT rows)."""
    k = 1 if n < MIN_SPLIT else threads()
    bounds = np.linspace(0, n, k + 1).astype(int)
    return [slice(bounds[i], bounds[i + 1]) for i in range(k)]


def map_rows(fn: Callable[[slice], None], n: int) -> None:
    """fn(rows) for every slice of split(n), run on the pool's threads side by side (fn writes its rows of
    shared output arrays); an exception in any of them is raised here."""
    parts = split(n)
    if len(parts) == 1:
        fn(parts[0])
    else:
        for _ in _pool().map(fn, parts):
            pass


@contextmanager
def torch_serial() -> Iterator[None]:
    """Torch's own operations on one thread for the duration: where the compiled loops split the work over the
    cores themselves, the few tensor operations between them would wake torch's OpenMP pool, whose threads then
    spin (waiting for more work) on the cores the next loop needs. The previous setting is restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
