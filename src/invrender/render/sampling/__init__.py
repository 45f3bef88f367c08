"""Counter-based random numbers and sample warps.

Every random number is a pure function of (seed, counter, dimension): u = h(h(h(seed) ^ counter) ^ dim) / 2^32
with h a 32-bit integer mixing function, evaluated on int64 tensors. The same seed gives the same image to the
bit; different seeds give independent images; the backward pass replays exactly the forward's samples.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from ...jit import compiled


def _mix32(x: torch.Tensor) -> torch.Tensor:
    """An avalanching 32-bit integer hash (xor-shift-multiply rounds) on int32 tensors, wrapping arithmetic.
    The masks after each right shift make the arithmetic shift logical."""
    x = x ^ ((x >> 16) & 0xFFFF)
    x = x * 0x21F0AAAD
    x = x ^ ((x >> 15) & 0x1FFFF)
    x = x * 0x735A2D97
    return x ^ ((x >> 15) & 0x1FFFF)


def _to_int32(v: int) -> int:
    v &= 0xFFFFFFFF
    return v - (1 << 32) if v >= 1 << 31 else v


def seed_key(seed: int) -> int:
    """h(seed) as an unsigned 32-bit integer: the key every counter is mixed with."""
    key = _to_int32(int(seed) * 0x9E3779B1 + 0x7F4A7C15)
    return _mix32(torch.tensor([key], dtype=torch.int32)).item() & 0xFFFFFFFF


def dim_key(dim: int) -> int:
    """The unsigned 32-bit word that separates random dimension `dim`."""
    return (dim * 0x85EBCA77 + 0x165667B1) & 0xFFFFFFFF


def uniform(seed: int, counter: torch.Tensor, dim: int) -> torch.Tensor:
    """U[0, 1) float32 samples for integer counters [N] (int64 or int32) in dimension `dim`."""
    if counter.dtype == torch.int64 and counter.numel() and int(counter.max()) >= 1 << 31:
        lo = (counter & 0xFFFFFFFF).to(torch.int32)
        hi = (counter >> 32).to(torch.int32)
    else:
        lo, hi = counter.to(torch.int32), None
    h = _mix32(lo ^ _to_int32(seed_key(seed)))
    if hi is not None:
        h = _mix32(h ^ hi)
    h = _mix32(_mix32(h ^ _to_int32(dim_key(dim))))
    return ((h >> 8) & 0xFFFFFF).to(torch.float32) * (1.0 / (1 << 24))


@compiled
def uniform_scalar(key, counter, dim):  # pragma: no cover - compiled
    """`uniform` for one counter below 2^31 in compiled code, to the bit: key = seed_key(seed), dim =
    dim_key(dimension); the 32-bit words held in int64 (products of two of them stay below 2^63) -> float32."""
    h = _mix32_scalar(_mix32_scalar(_mix32_scalar(counter ^ key) ^ dim))
    return np.float32(h >> 8) * np.float32(1.0 / (1 << 24))


@compiled
def _mix32_scalar(x):  # pragma: no cover - compiled
    """_mix32 of one unsigned 32-bit word held in an int64."""
    x = x ^ (x >> 16)
    x = (x * 0x21F0AAAD) & 0xFFFFFFFF
    x = x ^ (x >> 15)
    x = (x * 0x735A2D97) & 0xFFFFFFFF
    return x ^ (x >> 15)


@functools.lru_cache(maxsize=64)
def radical_inverse2(n: int) -> torch.Tensor:
    """Van der Corput's base-2 radical inverse of 0 .. n-1 (the bits of s mirrored about the binary point)
    -> float32 [n] in [0, 1)."""
    return torch.tensor([int(f"{s:024b}"[::-1], 2) / (1 << 24) for s in range(n)], dtype=torch.float32)


def pixel_samples(seed: int, pixel: torch.Tensor, spp: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stratified positions (u, v) [P, spp] in [0, 1)^2 of the spp samples of each pixel in `pixel` [P] (flat
    index within its view): the Hammersley set (s / spp, radical_inverse2(s)) shifted modulo 1 by one uniform
    offset per pixel (a Cranley-Patterson rotation). Each sample is uniform over the pixel (unbiased), and
    together the spp samples of a pixel cover it evenly: at an edge, coverage errors fall like 1/spp instead of
    1/sqrt(spp)."""
    du, dv = pixel_shifts(seed, pixel)
    u = torch.arange(spp, dtype=torch.float32, device=pixel.device)[None] * (1.0 / spp) + du[:, None]
    v = radical_inverse2(spp).to(pixel.device)[None] + dv[:, None]
    return u - torch.floor(u), v - torch.floor(v)


def pixel_points(seed: int, pixel: torch.Tensor, width: int, spp: int) -> torch.Tensor:
    """Image-plane points [P spp, 2] (pixels) of the `pixel_samples` of pixels [P] (flat index within a view of
    `width` columns), each pixel's spp samples in a row."""
    u, v = pixel_samples(seed, pixel, spp)
    x = (pixel % width).to(torch.float32)[:, None] + u
    y = (pixel // width).to(torch.float32)[:, None] + v
    return torch.stack([x.reshape(-1), y.reshape(-1)], -1)


def pixel_shifts(seed: int, pixel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The Cranley-Patterson shifts (du, dv) [P] of `pixel_samples` for pixels [P] (random dimensions 0, 1)."""
    return uniform(seed, pixel, 0), uniform(seed, pixel, 1)


def square_to_cosine_hemisphere(u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Malley's method: uniform disk lifted to the hemisphere z > 0; pdf = cos(theta) / pi. -> [N, 3] (local)."""
    r = torch.sqrt(u1)
    phi = 2 * math.pi * u2
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.sqrt((1 - u1).clamp_min(0))], -1)


def frame(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal tangents (s, t) completing unit normals n [N, 3] (Duff et al. 2017's branchless basis)."""
    sign = torch.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    s = torch.stack([1 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], -1)
    t = torch.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], -1)
    return s, t
