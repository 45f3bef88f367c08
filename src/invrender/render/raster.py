"""Primary visibility of a forward pass by binning triangles to the pixels their projection covers (numba), the
same nearest hit as the ray query but without a BVH walk per camera ray: camera rays are coherent and share
their origin, so each triangle is tested only against the samples of the pixels under its screen bounding box.

For a triangle (v0, e1 = v1 - v0, e2 = v2 - v0) and rays o + s d from the camera centre o, Moller-Trumbore's
quantities with sv = o - v0 are, by the triple-product identity, ratios of dot products of d with vectors that
are constant per triangle and view:

    n = e2 x e1,  a = e2 x sv,  q = sv x e1:   b1 = d.a / d.n,  b2 = d.q / d.n,  s = e2.q / d.n,

a hit when b1, b2 >= 0, b1 + b2 <= 1 and s > 0; the nearest over all triangles and objects wins. A triangle with
a vertex at or behind the camera plane is tested against every sample of the view (its projection is unbounded).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..parallel import map_rows
from .jit import as_f32, compiled, njit
from .world import World


def available(world: World) -> bool:
    """Whether the binning applies: numba present and CPU tensors."""
    return njit is not None and world.objects[0].vertices.device.type == "cpu"


def camera_rays(world: World, b: torch.Tensor, px: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """world.camera_rays in a compiled loop over the cores: rays through image points px [N, 2] of views b [N],
    origins (the camera centres) and unit directions d = R_c^T ((u - cx) / fx, (v - cy) / fy, 1) / |.| [N, 3]."""
    C = world.centers.detach()
    K = torch.stack([world.fx, world.fy, world.cx, world.cy], -1).detach().double().numpy()
    R_c, pxn, bn = world.R_c.detach().double().numpy(), as_f32(px), b.numpy()
    d = np.empty((px.shape[0], 3), np.float32)
    map_rows(lambda r: _directions(pxn[r], bn[r], K, R_c, d[r]), px.shape[0])
    o = C[0].expand(px.shape[0], 3) if world.B == 1 else C[b]
    return o, torch.from_numpy(d)


@compiled
def _directions(px, b, K, R_c, d):  # pragma: no cover - compiled
    for k in range(px.shape[0]):
        v = b[k]
        x, y = (px[k, 0] - K[v, 2]) / K[v, 0], (px[k, 1] - K[v, 3]) / K[v, 1]
        d0 = R_c[v, 0, 0] * x + R_c[v, 1, 0] * y + R_c[v, 2, 0]
        d1 = R_c[v, 0, 1] * x + R_c[v, 1, 1] * y + R_c[v, 2, 1]
        d2 = R_c[v, 0, 2] * x + R_c[v, 1, 2] * y + R_c[v, 2, 2]
        inv = 1.0 / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d[k, 0], d[k, 1], d[k, 2] = d0 * inv, d1 * inv, d2 * inv


def primary_hits(world: World, i0: int, spp: int, d: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest hits of the camera rays of samples i0 .. i0 + N - 1 (the chunk's order: view, pixel, sample) with
    unit directions d [N, 3] -> (s [N] (inf on a miss), object [N] (-1: miss), prim [N], (b1, b2) [N, 2])."""
    N = d.shape[0]
    s = np.full(N, np.inf, np.float32)
    obj = np.full(N, -1, np.int64)
    prim = np.full(N, -1, np.int64)
    b12 = np.zeros((N, 2), np.float32)
    C = world.centers.detach().double().numpy()
    R_c = world.R_c.detach().double().numpy()
    t_c = world.t_c.detach().double().numpy()
    K = torch.stack([world.fx, world.fy, world.cx, world.cy], -1).detach().double().numpy()
    dn = as_f32(d)
    meshes = [(ow.world_vertices.detach().double().numpy(), ow.faces.numpy()) for ow in world.objects]

    def part(r: slice):  # the samples r of the chunk: the triangles over other pixels are culled early
        for j, (Vw, faces) in enumerate(meshes):
            _bin_and_test(Vw, faces, j, C, R_c, t_c, K, world.H, world.W, spp, i0 + r.start, dn[r], s[r], obj[r],
                          prim[r], b12[r])

    map_rows(part, N)
    return torch.from_numpy(s), torch.from_numpy(obj), torch.from_numpy(prim), torch.from_numpy(b12)


@compiled
def _bin_and_test(Vw, faces, j, C, R_c, t_c, K, H, W, spp, i0, d, s_best, obj, prim, b12):  # pragma: no cover
    N = d.shape[0]
    HW = H * W
    B = C.shape[0]
    for b in range(B):
        first, last = (i0 - b * HW * spp) // spp, (i0 + N - 1 - b * HW * spp) // spp  # the chunk's pixels in b
        if last < 0 or first >= HW:
            continue
        V = Vw[b if Vw.shape[0] > 1 else 0]
        o0, o1, o2 = C[b, 0], C[b, 1], C[b, 2]
        for f in range(faces.shape[0]):
            ia, ib, ic = faces[f, 0], faces[f, 1], faces[f, 2]
            # screen bounding box (pixels), unbounded if a vertex is not in front of the camera
            x_lo, x_hi, y_lo, y_hi, behind = 1e30, -1e30, 1e30, -1e30, False
            for v in (ia, ib, ic):
                zc = R_c[b, 2, 0] * V[v, 0] + R_c[b, 2, 1] * V[v, 1] + R_c[b, 2, 2] * V[v, 2] + t_c[b, 2]
                if zc <= 1e-9:
                    behind = True
                    break
                xc = R_c[b, 0, 0] * V[v, 0] + R_c[b, 0, 1] * V[v, 1] + R_c[b, 0, 2] * V[v, 2] + t_c[b, 0]
                yc = R_c[b, 1, 0] * V[v, 0] + R_c[b, 1, 1] * V[v, 1] + R_c[b, 1, 2] * V[v, 2] + t_c[b, 1]
                u, w = K[b, 0] * xc / zc + K[b, 2], K[b, 1] * yc / zc + K[b, 3]
                x_lo, x_hi, y_lo, y_hi = min(x_lo, u), max(x_hi, u), min(y_lo, w), max(y_hi, w)
            if behind:
                px0, px1, py0, py1 = 0, W - 1, 0, H - 1
            else:
                if x_hi < -1 or y_hi < -1 or x_lo > W + 1 or y_lo > H + 1:
                    continue
                # the samples of pixel x lie in [x, x + 1): pixels floor(lo) .. floor(hi), widened by a rounding margin
                px0, px1 = max(int(np.floor(x_lo - 1e-3)), 0), min(int(np.floor(x_hi + 1e-3)), W - 1)
                py0, py1 = max(int(np.floor(y_lo - 1e-3)), 0), min(int(np.floor(y_hi + 1e-3)), H - 1)
                if py1 * W + px1 < first or py0 * W + px0 > last:
                    continue
            e10, e11, e12 = V[ib, 0] - V[ia, 0], V[ib, 1] - V[ia, 1], V[ib, 2] - V[ia, 2]
            e20, e21, e22 = V[ic, 0] - V[ia, 0], V[ic, 1] - V[ia, 1], V[ic, 2] - V[ia, 2]
            sv0, sv1, sv2 = o0 - V[ia, 0], o1 - V[ia, 1], o2 - V[ia, 2]
            n0, n1, n2 = e21 * e12 - e22 * e11, e22 * e10 - e20 * e12, e20 * e11 - e21 * e10     # e2 x e1
            a0, a1, a2 = e21 * sv2 - e22 * sv1, e22 * sv0 - e20 * sv2, e20 * sv1 - e21 * sv0     # e2 x sv
            q0, q1, q2 = sv1 * e12 - sv2 * e11, sv2 * e10 - sv0 * e12, sv0 * e11 - sv1 * e10     # sv x e1
            c = e20 * q0 + e21 * q1 + e22 * q2                                                  # e2 . q
            for y in range(py0, py1 + 1):
                for x in range(px0, px1 + 1):
                    base = (b * HW + y * W + x) * spp - i0
                    if base + spp <= 0 or base >= N:
                        continue
                    for k in range(max(base, 0), min(base + spp, N)):
                        dd0, dd1, dd2 = d[k, 0], d[k, 1], d[k, 2]
                        den = dd0 * n0 + dd1 * n1 + dd2 * n2
                        if abs(den) < 1e-30:
                            continue
                        inv = 1.0 / den
                        t = c * inv
                        if not (0.0 < t < s_best[k]):
                            continue
                        u1 = (dd0 * a0 + dd1 * a1 + dd2 * a2) * inv
                        u2 = (dd0 * q0 + dd1 * q1 + dd2 * q2) * inv
                        if u1 >= 0.0 and u2 >= 0.0 and u1 + u2 <= 1.0:
                            s_best[k], obj[k], prim[k] = t, j, f
                            b12[k, 0], b12[k, 1] = u1, u2
