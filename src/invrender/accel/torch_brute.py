"""Brute-force ray-triangle queries in torch: the reference backend (and the one for GPU tensors).

Every ray is tested against every triangle (Moller-Trumbore), in blocks to bound memory: O(N F) work,
meant for tests and small meshes.
"""

from __future__ import annotations

import torch


class BruteForceAccel:
    """Exhaustive ray queries against vertices [V, 3], faces [F, 3]."""

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor, block: int = 1 << 22):
        tri = vertices.detach()[faces]
        self.v0 = tri[:, 0]
        self.e1 = tri[:, 1] - tri[:, 0]
        self.e2 = tri[:, 2] - tri[:, 0]
        self.n_norm = torch.linalg.cross(self.e1, self.e2).norm(dim=-1)  # |e1 x e2| [F]
        self.block = block

    def _nearest(self, o, d, s_max, start_eps=0.0):
        N, F = o.shape[0], self.v0.shape[0]
        s_best = torch.full((N,), float("inf"), dtype=o.dtype, device=o.device)
        i_best = torch.full((N,), -1, dtype=torch.int64, device=o.device)
        b_best = torch.zeros(N, 2, dtype=o.dtype, device=o.device)
        limit = torch.full((N,), float("inf"), device=o.device) if s_max is None else torch.as_tensor(s_max)
        rows = max(1, self.block // max(F, 1))
        for a in range(0, N, rows):
            oo, dd = o[a:a + rows, None], d[a:a + rows, None]
            p = torch.linalg.cross(dd.expand(-1, F, -1), self.e2[None].expand(oo.shape[0], -1, -1))
            det = (self.e1[None] * p).sum(-1)
            inv = 1.0 / torch.where(det.abs() < 1e-20, torch.full_like(det, 1e-20), det)
            sv = oo - self.v0[None]
            b1 = (sv * p).sum(-1) * inv
            q = torch.linalg.cross(sv, self.e1[None].expand_as(sv))
            b2 = (dd * q).sum(-1) * inv
            s = (self.e2[None] * q).sum(-1) * inv
            ok = (det.abs() > 1e-20) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (s > 0) & (s < limit[a:a + rows, None])
            if start_eps > 0:  # faces whose plane passes within start_eps of the origin (embree.occlusion_args)
                ok &= (s * det).abs() > start_eps * self.n_norm[None]
            s = torch.where(ok, s, torch.full_like(s, float("inf")))
            smin, imin = s.min(1)
            s_best[a:a + rows] = smin
            i_best[a:a + rows] = torch.where(torch.isfinite(smin), imin, torch.full_like(imin, -1))
            b_best[a:a + rows] = torch.stack([b1, b2], -1).gather(1, imin[:, None, None].expand(-1, 1, 2))[:, 0]
        return s_best, i_best, b_best

    def intersect(self, o, d, s_max=None, barycentrics=False):
        s, prim, b12 = self._nearest(o, d, s_max)
        return (s, prim, b12) if barycentrics else (s, prim)

    def occluded(self, o, d, s_max=None, start_eps=0.0):
        return self._nearest(o, d, s_max, start_eps)[1] >= 0
