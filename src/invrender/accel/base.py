"""The ray-query interface.

A backend is built over one mesh in its own (object) frame and answers, for a batch of rays o + s d with
s in (0, s_max): the nearest hit (s, triangle index, -1 on a miss) or only whether anything is hit.
Renderers transform rays into each object's frame (rigid poses keep s), so a pose change never rebuilds
the acceleration structure; a vertex change does.
"""

from __future__ import annotations

from typing import Protocol

import torch

from ..jit import compiled, njit


class RayAccel(Protocol):
    def intersect(self, o: torch.Tensor, d: torch.Tensor, s_max: torch.Tensor | None = None,
                  barycentrics: bool = False) -> tuple[torch.Tensor, ...]:
        """o, d [N, 3] (object frame) -> (s [N] (inf on a miss), triangle index [N] int64 (-1 on a miss)), and
        with `barycentrics` the hit's (b1, b2) [N, 2] too, x = (1 - b1 - b2) v0 + b1 v1 + b2 v2."""
        ...

    def occluded(self, o: torch.Tensor, d: torch.Tensor, s_max: torch.Tensor | None = None,
                 start_eps: float = 0.0) -> torch.Tensor:
        """o, d [N, 3] -> bool [N]: something is hit with 0 < s < s_max. start_eps > 0 (m): the rays leave a
        surface at o, and the faces whose plane passes within start_eps of o are not counted (the surface itself,
        its coplanar twins, the faces of its edge: a ray meets such a plane only at o)."""
        ...


_CACHE: dict = {}


def make_accel(vertices: torch.Tensor, faces: torch.Tensor, backend: str = "auto") -> RayAccel:
    """The acceleration structure for (vertices [V, 3], faces [F, 3]); cached until the vertices change.

    backend: "embree" (CPU default), "torch" (brute force, the reference; also for tensors on a GPU),
    or "auto" (embree for CPU tensors when embreex and numba import, else torch).
    """
    if backend not in ("auto", "embree", "torch"):
        raise ValueError(f"backend: expected 'auto', 'embree' or 'torch', got {backend!r}")
    if backend == "auto":
        from .embree import available
        backend = "embree" if vertices.device.type == "cpu" and available() else "torch"
    key = (backend, fingerprint(vertices), fingerprint(faces))
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    if backend == "embree":
        from .embree import EmbreeAccel
        accel = EmbreeAccel(vertices, faces)
    else:
        from .torch_brute import BruteForceAccel
        accel = BruteForceAccel(vertices, faces)
    if len(_CACHE) > 32:
        _CACHE.clear()
    _CACHE[key] = accel
    return accel


def fingerprint(x: torch.Tensor) -> tuple:
    """Shape plus two sums of the data, plain and weighted by 1 .. 2 along it: a changed (or reallocated) array
    never reuses a stale BVH. On the CPU one compiled pass (the tensor version's five operations cost a few
    milliseconds per render, outside the parallel loops)."""
    flat = x.detach().reshape(-1)
    if flat.device.type == "cpu" and njit is not None:
        return (tuple(x.shape), *_sums(flat.numpy()))
    flat = flat.double()
    w = torch.linspace(1.0, 2.0, flat.numel(), dtype=torch.float64, device=flat.device)
    return tuple(x.shape), float(flat.sum()), float((flat * w).sum())


@compiled
def _sums(flat):  # pragma: no cover - compiled
    """(sum x_k, sum x_k (1 + k / (n - 1))) in float64."""
    n = flat.shape[0]
    step = 1.0 / (n - 1) if n > 1 else 0.0
    plain, weighted = 0.0, 0.0
    for k in range(n):
        v = float(flat[k])
        plain += v
        weighted += v * (1.0 + k * step)
    return plain, weighted

