"""Embree 4 ray queries through embreex; batches are split over threads (embreex releases the GIL)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

_POOL: ThreadPoolExecutor | None = None


def _threads() -> int:
    return max(1, min(8, os.cpu_count() or 1))


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=_threads())
    return _POOL


class EmbreeAccel:
    """Embree BVH over one triangle mesh (vertices [V, 3], faces [F, 3]) in its own frame."""

    MIN_SPLIT = 16384

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor):
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcs.EmbreeScene()
        v = vertices.detach().cpu().numpy().astype(np.float32)
        f = faces.detach().cpu().numpy().astype(np.int32)
        TriangleMesh(self._scene, np.ascontiguousarray(v), np.ascontiguousarray(f))

    def _split(self, n: int) -> list[slice]:
        k = 1 if n < self.MIN_SPLIT else _threads()
        bounds = np.linspace(0, n, k + 1).astype(int)
        return [slice(bounds[i], bounds[i + 1]) for i in range(k)]

    def _run(self, o: torch.Tensor, d: torch.Tensor, s_max, query: str):
        on = np.ascontiguousarray(o.detach().cpu().numpy(), dtype=np.float32)
        dn = np.ascontiguousarray(d.detach().cpu().numpy(), dtype=np.float32)
        sm = None if s_max is None else np.ascontiguousarray(
            torch.as_tensor(s_max).detach().cpu().numpy(), dtype=np.float32)
        parts = self._split(on.shape[0])

        def job(sl):
            dist = None if sm is None else sm[sl]
            if query == "OCCLUDED":
                return self._scene.run(on[sl], dn[sl], dists=dist, query="OCCLUDED")
            return self._scene.run(on[sl], dn[sl], dists=dist, output=1)

        if len(parts) == 1:
            return [job(parts[0])]
        return list(_pool().map(job, parts))

    def intersect(self, o, d, s_max=None, barycentrics=False):
        res = self._run(o, d, s_max, "INTERSECT")
        prim = torch.from_numpy(np.concatenate([r["primID"] for r in res]).astype(np.int64))
        s = torch.from_numpy(np.concatenate([r["tfar"] for r in res]))
        s = torch.where(prim >= 0, s, torch.full_like(s, float("inf")))
        if not barycentrics:
            return s.to(o.device), prim.to(o.device)
        b12 = torch.from_numpy(np.stack([np.concatenate([r["u"] for r in res]),
                                         np.concatenate([r["v"] for r in res])], -1))
        return s.to(o.device), prim.to(o.device), b12.to(o.device)

    def occluded(self, o, d, s_max=None):
        res = self._run(o, d, s_max, "OCCLUDED")
        return torch.from_numpy(np.concatenate(res) >= 0).to(o.device)
