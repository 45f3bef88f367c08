"""The compiler of the forward pass's loops (numba, a dependency): `compiled` marks a loop for it, and where numba
does not import the loops are not used (`njit` is None) and the torch code renders everything."""

from __future__ import annotations

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency
    njit = None


def compiled(fn):
    """fn compiled serially (a second OpenMP pool would fight torch's), with IEEE division (no zero-division
    checks inside the loops), cached on disk."""
    return fn if njit is None else njit(cache=True, error_model="numpy")(fn)
