"""A forward chunk's bookkeeping as compiled loops instead of tensor operations: the samples grouped by the
object they hit, and each pixel's mean radiance. Each of the tensor versions (an `obj == j` and a `nonzero` per
object, two zero fills, a sum over the samples of each pixel) is a parallel pass over the chunk whose OpenMP
threads then spin, waiting for more work, on the cores that the next compiled loop needs: together they held
about a tenth of a 256x256 forward pass's processor time."""

from __future__ import annotations

import numpy as np
import torch

from ...jit import compiled
from ...parallel import map_rows, split


def by_object(obj: torch.Tensor, n_objects: int, L: torch.Tensor, vis: torch.Tensor) -> list[torch.Tensor]:
    """The rows of the chunk's samples that hit each object, for obj [N] int8 (-1: a miss) -> n_objects index
    tensors [n_j] (int64, ascending); the rows of the misses get zero radiance L [N, 3] and no visibility
    vis [N, L] (both CPU, contiguous, written in place): the other rows are the objects' to fill. A counting
    sort over the cores: each part counts its rows per object, then writes them at its offset."""
    obj_n, L_n, vis_n = obj.numpy(), L.numpy(), vis.numpy()
    parts = split(obj_n.shape[0])
    counts = np.zeros((len(parts), n_objects), np.int64)
    part_of = {r.start: k for k, r in enumerate(parts)}
    map_rows(lambda r: _count(obj_n[r], L_n[r], vis_n[r], counts[part_of[r.start]]), obj_n.shape[0])
    start = np.concatenate([[0], np.cumsum(counts.sum(0))])
    offsets = start[:-1] + np.cumsum(counts, 0) - counts  # [parts, objects]: where each part's rows go
    order = np.empty(start[-1], np.int64)
    map_rows(lambda r: _place(obj_n[r], r.start, offsets[part_of[r.start]].copy(), order), obj_n.shape[0])
    rows = torch.from_numpy(order)
    return [rows[start[j]:start[j + 1]] for j in range(n_objects)]


@compiled
def _count(obj, L, vis, count):  # pragma: no cover - compiled
    """count[j] += the rows that hit object j; misses zeroed."""
    for k in range(obj.shape[0]):
        j = obj[k]
        if j >= 0:
            count[j] += 1
        else:
            L[k, 0], L[k, 1], L[k, 2] = 0.0, 0.0, 0.0
            for lt in range(vis.shape[1]):
                vis[k, lt] = False


@compiled
def _place(obj, row0, fill, order):  # pragma: no cover - compiled
    """order[fill[j]++] = row0 + k for the rows k that hit object j."""
    for k in range(obj.shape[0]):
        j = obj[k]
        if j >= 0:
            order[fill[j]] = row0 + k
            fill[j] += 1


def add_pixel_means(img: torch.Tensor, L: torch.Tensor, spp: int) -> None:
    """img [P, 3] += the mean of each pixel's spp consecutive samples of L [P spp, 3] (CPU float32, in place)."""
    img_n, L_n = img.numpy(), L.numpy()
    map_rows(lambda r: _pixel_means(img_n[r], L_n[r.start * spp:r.stop * spp], spp), img_n.shape[0])


@compiled
def _pixel_means(img, L, spp):  # pragma: no cover - compiled
    for p in range(img.shape[0]):
        for c in range(3):
            total = 0.0  # float64: the same mean to the float32 rounding, whatever the order
            for s in range(spp):
                total += L[p * spp + s, c]
            img[p, c] += np.float32(total / spp)
