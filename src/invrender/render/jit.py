"""The compiler of the forward pass's loops (numba, a dependency): `compiled` marks a loop for it, and where numba
does not import the loops are not used (`njit` is None) and the torch code renders everything."""

from __future__ import annotations

import numpy as np
import torch

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    njit = None


def compiled(fn):
    """fn compiled serially (a second OpenMP pool would fight torch's) and without the GIL (parallel.map_rows runs
    it over the cores from Python threads), with IEEE division (no zero-division checks inside the loops),
    cached on disk. numba checks a cached loop against its own file only: a loop that calls compiled code of
    another module (fused.py's shading loop calls accel/embree.py's packet helpers) keeps the callee it was
    compiled with until its own file changes, so delete the `*.nbi` / `*.nbc` files after editing such a callee."""
    return fn if njit is None else njit(cache=True, nogil=True, error_model="numpy")(fn)


def as_f32(x: torch.Tensor) -> np.ndarray:
    """A tensor as the float32 array the loops take (no copy when it already is one)."""
    return x.detach().to(torch.float32).numpy()
