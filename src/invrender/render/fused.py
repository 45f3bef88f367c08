"""The forward pass's shading of an object's camera hits as two compiled loops (numba) instead of ~100 tensor
operations: the eager pass is memory-bound (every operation streams [N, 3] arrays through memory), a loop keeps
each sample in registers. Used for the no-gradient forward pass only; the replays that carry gradients run the
torch code, and tests/test_fused.py holds the two to the same images.

Covered: Diffuse and Microfacet materials with constant values, point and directional lights (the others, and
textures, take the torch path). Per sample, with the query's hit (s, b1, b2) of triangle prim:

    x = o + s d,  n_g = cof(R) (e1 x e2) / |.|,  n_s = R sum_c b_c n_c / |.|  (smooth) or n_g, both flipped
    towards the ray (interaction.surface);  per light: w_i, L_i, the shadow ray from x + eps n_g on the side
    of w_i (direct.shadow_ray, direct.visible);  then L = sum_l f(w_i, w_o) cos(theta_i) L_i V_l (Material.eval).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..parallel import map_rows
from ..scene.material import Diffuse, Microfacet
from .direct import shade
from .interaction import ray_triangle
from .jit import as_f32, compiled, njit
from .world import World, occluded

DIFFUSE, MICROFACET = 0, 1
POINT, DIRECTIONAL = 0, 1


def supported(world: World, j: int) -> bool:
    """Whether object j's forward shading can run fused: numba present, CPU tensors, constant material values,
    and only point and directional lights."""
    if njit is None or world.objects[j].vertices.device.type != "cpu":
        return False
    if not world.lights or any(kind not in ("point", "directional") for kind, _, _ in world.lights):
        return False
    material = world.objects[j].source.material
    return isinstance(material, (Diffuse, Microfacet)) and all(
        v.dim() < 3 for v in world.material_params[j].values())


def shade_fused(world: World, j: int, idx: torch.Tensor, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor,
                prim: torch.Tensor, s: torch.Tensor, b12: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Radiance [n, 3] and visibility bits [n, L] of the samples idx [n] (rows of the chunk's rays o, d [N, 3],
    views b, hits prim, s [N], b12 [N, 2]) that hit object j; what direct.shade returns, without a graph."""
    ow = world.objects[j]
    smooth = ow.vertex_normals is not None
    vn = as_f32(ow.vertex_normals) if smooth else np.zeros((1, 3), np.float32)
    kinds = np.array([POINT if kind == "point" else DIRECTIONAL for kind, _, _ in world.lights], np.int64)
    lvec = np.stack([as_f32(p["position"]) if kind == "point" else as_f32(-p["direction"] / p["direction"].norm())
                     for kind, p, _ in world.lights]).reshape(-1, 3)
    lpow = np.stack([np.broadcast_to(as_f32(p["intensity"] if kind == "point" else p["irradiance"]), (3,))
                     for kind, p, _ in world.lights])
    n, nl = idx.shape[0], len(world.lights)
    origins = np.empty((nl, n, 3), np.float32)
    dirs = np.empty((nl, n, 3), np.float32)
    s_max = np.empty((nl, n), np.float32)
    Li = np.empty((nl, n, 3), np.float32)
    ns = np.empty((n, 3), np.float32)
    back = np.empty(n, np.bool_)
    idx_n, o_n, d_n, b_n, prim_n, s_n, b12_n = (
        idx.numpy(), as_f32(o), as_f32(d), b.numpy(), prim.numpy(), as_f32(s), as_f32(b12))
    faces, n_face, cof, R = ow.faces.numpy(), as_f32(ow.object_face_normals), as_f32(ow.cofactor), as_f32(ow.R)
    map_rows(lambda r: _geometry(idx_n[r], o_n, d_n, b_n, prim_n, s_n, b12_n, faces, n_face, cof, R, vn, smooth,
                                 kinds, lvec, lpow, world.ray_eps, origins[:, r], dirs[:, r], s_max[:, r], Li[:, r],
                                 ns[r], back[r]), n)
    bv = b[idx]
    vis = torch.stack([~occluded(world, bv, torch.from_numpy(origins[k]), torch.from_numpy(dirs[k]),
                                 torch.from_numpy(s_max[k])) for k in range(nl)], -1)
    material = ow.source.material
    p = world.material_params[j]
    if isinstance(material, Diffuse):
        kind, base, rough, metal, spec = DIFFUSE, p["albedo"], 1.0, 0.0, 0.0
    else:
        kind, base = MICROFACET, p["base_color"]
        rough, metal, spec = (float(p[k].reshape(-1)[0]) for k in ("roughness", "metallic", "specular"))
    base = np.broadcast_to(as_f32(base).reshape(-1), (3,)).copy()
    L = np.empty((n, 3), np.float32)
    vis_n = vis.numpy()
    map_rows(lambda r: _brdf(idx_n[r], d_n, ns[r], back[r], dirs[:, r], Li[:, r], vis_n[r], kind, base, rough, metal,
                             spec, material.two_sided, L[r]), n)
    return torch.from_numpy(L), vis


def shade_crossings(world: World, j: int, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, prim: torch.Tensor,
                    counter: torch.Tensor, seed: int) -> torch.Tensor:
    """Radiance [N, 3] leaving object j's triangles prim [N] towards the camera along rays (o, d) [N, 3] of views
    b, at the rays' crossings with them (no gradient): the compiled loops where `supported`, else direct.shade."""
    if not supported(world, j):
        return shade(world, j, b, o, d, prim, counter, seed)[0]
    s, b1, b2 = ray_triangle(o, d, world.objects[j].triangles(b, prim))
    return shade_fused(world, j, torch.arange(o.shape[0]), b, o, d, prim, s, torch.stack([b1, b2], -1))[0]


@compiled
def _geometry(idx, o, d, b, prim, s, b12, faces, n_face, cof, R, vn, smooth, kinds, lvec, lpow, eps,
              origins, dirs, s_max, Li, ns_out, back_out):  # pragma: no cover - compiled
    per_view = cof.shape[0] > 1
    for k in range(idx.shape[0]):
        i = idx[k]
        v = b[i] if per_view else 0
        f = prim[i]
        x0, x1, x2 = o[i, 0] + s[i] * d[i, 0], o[i, 1] + s[i] * d[i, 1], o[i, 2] + s[i] * d[i, 2]
        m0, m1, m2 = n_face[f, 0], n_face[f, 1], n_face[f, 2]
        g0 = m0 * cof[v, 0, 0] + m1 * cof[v, 1, 0] + m2 * cof[v, 2, 0]
        g1 = m0 * cof[v, 0, 1] + m1 * cof[v, 1, 1] + m2 * cof[v, 2, 1]
        g2 = m0 * cof[v, 0, 2] + m1 * cof[v, 1, 2] + m2 * cof[v, 2, 2]
        inv = 1.0 / max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-30)
        g0, g1, g2 = g0 * inv, g1 * inv, g2 * inv
        if smooth:
            c1, c2 = b12[i, 0], b12[i, 1]
            c0 = 1.0 - c1 - c2
            a, bb, c = faces[f, 0], faces[f, 1], faces[f, 2]
            q0 = c0 * vn[a, 0] + c1 * vn[bb, 0] + c2 * vn[c, 0]
            q1 = c0 * vn[a, 1] + c1 * vn[bb, 1] + c2 * vn[c, 1]
            q2 = c0 * vn[a, 2] + c1 * vn[bb, 2] + c2 * vn[c, 2]
            h0 = R[v, 0, 0] * q0 + R[v, 0, 1] * q1 + R[v, 0, 2] * q2
            h1 = R[v, 1, 0] * q0 + R[v, 1, 1] * q1 + R[v, 1, 2] * q2
            h2 = R[v, 2, 0] * q0 + R[v, 2, 1] * q1 + R[v, 2, 2] * q2
            inv = 1.0 / max(math.sqrt(h0 * h0 + h1 * h1 + h2 * h2), 1e-30)
            h0, h1, h2 = h0 * inv, h1 * inv, h2 * inv
        else:
            h0, h1, h2 = g0, g1, g2
        is_back = g0 * d[i, 0] + g1 * d[i, 1] + g2 * d[i, 2] > 0
        flip = -1.0 if is_back else 1.0
        g0, g1, g2, h0, h1, h2 = g0 * flip, g1 * flip, g2 * flip, h0 * flip, h1 * flip, h2 * flip
        back_out[k] = is_back
        ns_out[k, 0], ns_out[k, 1], ns_out[k, 2] = h0, h1, h2
        for lt in range(kinds.shape[0]):
            if kinds[lt] == 0:  # point: w_i = (p - x) / r, L_i = I / r^2
                w0, w1, w2 = lvec[lt, 0] - x0, lvec[lt, 1] - x1, lvec[lt, 2] - x2
                r2 = w0 * w0 + w1 * w1 + w2 * w2
                r = math.sqrt(r2)
                w0, w1, w2 = w0 / r, w1 / r, w2 / r
                for c in range(3):
                    Li[lt, k, c] = lpow[lt, c] / r2
                s_max[lt, k] = r - 2.0 * eps
            else:  # directional: w_i = -direction, L_i = E
                w0, w1, w2 = lvec[lt, 0], lvec[lt, 1], lvec[lt, 2]
                for c in range(3):
                    Li[lt, k, c] = lpow[lt, c]
                s_max[lt, k] = 1e30
            side = 1.0 if g0 * w0 + g1 * w1 + g2 * w2 >= 0 else -1.0
            origins[lt, k, 0] = x0 + g0 * side * eps
            origins[lt, k, 1] = x1 + g1 * side * eps
            origins[lt, k, 2] = x2 + g2 * side * eps
            dirs[lt, k, 0], dirs[lt, k, 1], dirs[lt, k, 2] = w0, w1, w2


@compiled
def _brdf(idx, d, ns, back, dirs, Li, vis, kind, base, rough, metal, spec, two_sided, L):  # pragma: no cover
    a = max(rough * rough, 1e-4)
    a2 = a * a
    for k in range(idx.shape[0]):
        i = idx[k]
        L[k, 0], L[k, 1], L[k, 2] = 0.0, 0.0, 0.0
        if back[k] and not two_sided:
            continue
        n0, n1, n2 = ns[k, 0], ns[k, 1], ns[k, 2]
        o0, o1, o2 = -d[i, 0], -d[i, 1], -d[i, 2]
        for lt in range(dirs.shape[0]):
            if not vis[k, lt]:
                continue
            w0, w1, w2 = dirs[lt, k, 0], dirs[lt, k, 1], dirs[lt, k, 2]
            cos_i = n0 * w0 + n1 * w1 + n2 * w2
            if kind == 0:  # Lambert: albedo cos / pi
                ci = max(cos_i, 0.0) / math.pi
                for c in range(3):
                    L[k, c] += base[c] * ci * Li[lt, k, c]
                continue
            cos_o = n0 * o0 + n1 * o1 + n2 * o2
            if not (cos_i > 0 and cos_o > 0):
                continue
            ci, co = max(cos_i, 1e-6), max(cos_o, 1e-6)
            h0, h1, h2 = w0 + o0, w1 + o1, w2 + o2
            inv = 1.0 / max(math.sqrt(h0 * h0 + h1 * h1 + h2 * h2), 1e-12)
            h0, h1, h2 = h0 * inv, h1 * inv, h2 * inv
            cos_h = max(n0 * h0 + n1 * h1 + n2 * h2, 0.0)
            D = a2 / (math.pi * (cos_h * cos_h * (a2 - 1) + 1) ** 2)
            G = (2 * ci / (ci + math.sqrt(a2 + (1 - a2) * ci * ci))      # separable Smith G1(i) G1(o)
                 * 2 * co / (co + math.sqrt(a2 + (1 - a2) * co * co)))
            schlick = (1 - min(max(o0 * h0 + o1 * h1 + o2 * h2, 0.0), 1.0)) ** 5
            for c in range(3):
                F0 = 0.08 * spec * (1 - metal) + base[c] * metal
                F = F0 + (1 - F0) * schlick
                f = (1 - metal) * (1 - F) * base[c] / math.pi + D * G * F / (4 * ci * co)
                L[k, c] += f * ci * Li[lt, k, c]
