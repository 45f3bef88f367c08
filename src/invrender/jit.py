"""The compiler of the CPU loops (numba, a dependency): `compiled` marks a loop for it, and where numba does not
import the loops are not used (`njit` is None) and the torch code does everything. A low-level module like
parallel.py: the renderer's loops (render/) and the ray-query packets (accel/) both build on it."""

from __future__ import annotations

import numpy as np
import torch

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    njit = None

if njit is not None:
    from numba.core import types
    from numba.extending import intrinsic

    @intrinsic
    def borrowed(typingctx, array):
        """The array without its owner reference (a null meminfo), for the hot loops: numba counts a reference
        to every array argument on entry to a compiled function and drops it on exit, two atomic operations per
        array and call (on counters that both threads share); the forward shading loop's occlusion helper, called
        per packet with a dozen arrays, spent a tenth of the loop's time so (a third with one more helper). A
        borrowed view skips the counting; it must not outlive the array it views (use it inside the function
        that holds the array)."""
        def codegen(context, builder, signature, args):
            view = context.make_array(signature.args[0])(context, builder, value=args[0])
            view.meminfo = context.get_constant_null(types.MemInfoPointer(types.voidptr))
            return view._getvalue()

        return array(array), codegen
else:  # pragma: no cover - numba is a dependency
    borrowed = None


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
