"""The forward pass's shading of an object's camera hits as one compiled loop (numba) instead of ~100 tensor
operations and a separate shadow query: the eager pass is memory-bound (every operation streams [N, 3] arrays
through memory), the loop takes the hits 16 at a time, keeps them in registers and small lane arrays, casts
their shadow rays as one Embree packet per light (accel/embree.py) and shades them. Used for the no-gradient
forward pass only; the replays that carry gradients run the torch code, and tests/test_fused.py holds the two to
the same images and visibility bits.

Covered: Diffuse and Microfacet materials with constant values, point and directional lights, Embree ray
queries (the others, and textures, take the torch path). Per sample, with the query's hit (s, b1, b2) of
triangle prim:

    x = o + s d,  n_g = cof(R) (e1 x e2) / |.| (per hit, from the object frame's vertices),
    n_s = R sum_c b_c n_c / |.|  (smooth) or n_g, both flipped towards the ray (interaction.surface);
    per light: w_i, L_i, the shadow ray from x past x's own planes (direct.shadow_ray, direct.visible)
    against every object (world.occluded: the merged world-space BVH, or each object's own BVH with the ray
    taken to its frame, x_o = R^-1 (x - t));
    then L = sum_l f(w_i, w_o) cos(theta_i) L_i V_l (Material.eval).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ...accel.embree import EmbreeAccel, call_packet, new_packet, occlusion_args
from ...jit import as_f32, borrowed, compiled, njit
from ...parallel import map_rows
from ...scene.material import Diffuse, Microfacet
from ...vecmath import EDGE_ON
from ..world import World

DIFFUSE, MICROFACET = 0, 1
INV_PI = 1.0 / math.pi
POINT, DIRECTIONAL = 0, 1


def supported(world: World, j: int) -> bool:
    """Whether object j's forward shading can run fused: numba present, CPU tensors, Embree ray queries,
    constant material values, and only point and directional lights."""
    if njit is None or world.objects[j].vertices.device.type != "cpu" or not _embree_queries(world):
        return False
    if not world.lights or any(kind not in ("point", "directional") for kind, _, _ in world.lights):
        return False
    material = world.objects[j].source.material
    return isinstance(material, (Diffuse, Microfacet)) and all(
        v.dim() < 3 for v in world.material_params[j].values())


def _embree_queries(world: World) -> bool:
    """Whether world.occluded asks Embree (the merged world-space BVH, or every object's own)."""
    if world.merged is not None:
        return isinstance(world.merged[0], EmbreeAccel)
    return all(isinstance(ow.accel, EmbreeAccel) for ow in world.objects)


def _occluders(world: World) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """What world.occluded queries (Embree's, see `_embree_queries`), for the loop: scene handles [n] (the BVHs'
    scenes without the robust mode, EmbreeAccel.shading_handle: random shadow rays need no exact edges), their query
    function, and per handle and pose the map to its frame x_o = A (x - t): A [n, Bp, 3, 3], t [n, Bp, 3] (the
    merged world-space BVH: one handle, A and t empty: rays stay in the world frame)."""
    if world.merged is not None:
        accel = world.merged[0]
        return np.array([accel.shading_handle], np.int64), accel.occluded16, np.zeros((0, 1, 3, 3)), np.zeros((0, 1, 3))
    Bp = max(ow.R.shape[0] for ow in world.objects)
    A = np.stack([np.broadcast_to(torch.linalg.inv(ow.R.detach().double()).numpy(), (Bp, 3, 3))
                  for ow in world.objects])
    t = np.stack([np.broadcast_to(ow.t.detach().double().numpy(), (Bp, 3)) for ow in world.objects])
    handles = np.array([ow.accel.shading_handle for ow in world.objects], np.int64)
    return handles, world.objects[0].accel.occluded16, A, t


def shade_fused(world: World, j: int, idx: torch.Tensor, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor,
                prim: torch.Tensor, s: torch.Tensor, b12: torch.Tensor,
                out: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Radiance [n, 3] and visibility bits [n, L] of the samples idx [n] (rows of the chunk's rays o, d [N, 3],
    views b, hits prim, s [N], b12 [N, 2]) that hit object j; what direct.shade returns, without a graph. With
    `out` (the chunk's radiance [N, 3] and bits [N, L], CPU, contiguous) they are written into its rows idx,
    and `out` is returned."""
    ow = world.objects[j]
    smooth = ow.vertex_normals is not None
    # the object frame's vertices and normals, and per pose the maps to world normals, applied per hit in the loop:
    # n_g = cof(R) (e1 x e2) (as ObjectWorld.face_normals), n_s = R sum_c b_c n_c (the sum commutes with R)
    Vo = as_f32(ow.vertices)
    vn = as_f32(ow.vertex_normals) if smooth else np.zeros((1, 3), np.float32)
    cof, Rm = ow.cofactor.double().numpy(), ow.R.detach().double().numpy()
    kinds = np.array([POINT if kind == "point" else DIRECTIONAL for kind, _, _ in world.lights], np.int64)
    lvec = np.stack([as_f32(p["position"]) if kind == "point" else as_f32(-p["direction"] / p["direction"].norm())
                     for kind, p, _ in world.lights]).reshape(-1, 3)
    lpow = np.stack([np.broadcast_to(as_f32(p["intensity"] if kind == "point" else p["irradiance"]), (3,))
                     for kind, p, _ in world.lights])
    material = ow.source.material
    p = world.material_params[j]
    if isinstance(material, Diffuse):
        kind, base, rough, metal, spec = DIFFUSE, p["albedo"], 1.0, 0.0, 0.0
    else:
        kind, base = MICROFACET, p["base_color"]
        rough, metal, spec = (float(p[k].reshape(-1)[0]) for k in ("roughness", "metallic", "specular"))
    base = np.broadcast_to(as_f32(base).reshape(-1), (3,)).copy()
    handles, query, A, t = _occluders(world)
    n = idx.shape[0]
    idx_n, o_n, d_n, b_n, prim_n, s_n, b12_n = (
        idx.numpy(), as_f32(o), as_f32(d), b.numpy(), prim.numpy(), as_f32(s), as_f32(b12))
    if out is None:
        L, vis, rows = torch.empty(n, 3), torch.empty(n, len(world.lights), dtype=torch.bool), np.arange(n)
    else:
        (L, vis), rows = out, idx_n
    L_n, vis_n = L.numpy(), vis.numpy()
    faces = ow.faces.numpy()
    map_rows(lambda r: _shade(idx_n[r], o_n, d_n, b_n, prim_n, s_n, b12_n, faces, Vo, cof, Rm, vn, smooth,
                              kinds, lvec, lpow, world.ray_eps, kind, base, rough, metal, spec, material.two_sided,
                              query, handles, A, t, occlusion_args(world.ray_eps), rows[r], L_n, vis_n), n)
    return L, vis


@compiled
def _shade(idx, o, d, b, prim, s, b12, faces, Vo, cof, Rm, vn, smooth, kinds, lvec, lpow, eps, kind, base,
           rough, metal, spec, two_sided, query, handles, A, t, args, rows, L, vis):  # pragma: no cover - compiled
    """The samples 16 at a time, as a structure of arrays over the 16 lanes: gathered (x, w_o, n_g, n_s), then
    every step a branch-free loop over the lanes that the compiler turns into vector instructions (normals
    flipped towards the ray; per light w_i, L_i and the shadow ray, one occlusion packet; the BRDF), and the
    radiance and bits scattered to L, vis [rows]."""
    nl = kinds.shape[0]
    per_view = cof.shape[0] > 1
    packet, _, valid = new_packet()
    X, Wo, G, Ns, Lacc, Org = (np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16)),
                               np.zeros((3, 16)), np.zeros((3, 16)))
    Wi, Li = np.zeros((nl, 3, 16)), np.zeros((nl, 3, 16))
    s_max, lit = np.zeros((nl, 16)), np.zeros((nl, 16))
    back, views, hit = np.zeros(16, np.bool_), np.zeros(16, np.int64), np.zeros(16, np.bool_)
    # what the helper takes per packet, as borrowed views (no reference counting per call), and the buffers'
    # addresses for the queries, taken once
    handles_b, A_b, t_b, views_b = borrowed(handles), borrowed(A), borrowed(t), borrowed(views)
    Org_b, Wi_b, s_max_b = borrowed(Org), borrowed(Wi), borrowed(s_max)
    packet_b, valid_b, hit_b = borrowed(packet), borrowed(valid), borrowed(hit)
    packet_at, valid_at, args_at = packet.ctypes.data, valid.ctypes.data, np.int64(args.ctypes.data)
    for start in range(0, idx.shape[0], 16):
        m = min(16, idx.shape[0] - start)
        for lane in range(m):  # gather: x = o + s d, w_o = -d, n_g, and n_s = R sum_c b_c n_c (not yet unit)
            i = idx[start + lane]
            v = b[i] if per_view else 0
            views[lane] = b[i]
            f = prim[i]
            fa, fb, fc = faces[f, 0], faces[f, 1], faces[f, 2]
            e10, e11, e12 = Vo[fb, 0] - Vo[fa, 0], Vo[fb, 1] - Vo[fa, 1], Vo[fb, 2] - Vo[fa, 2]
            e20, e21, e22 = Vo[fc, 0] - Vo[fa, 0], Vo[fc, 1] - Vo[fa, 1], Vo[fc, 2] - Vo[fa, 2]
            m0, m1, m2 = e11 * e22 - e12 * e21, e12 * e20 - e10 * e22, e10 * e21 - e11 * e20  # e1 x e2
            for c in range(3):
                X[c, lane] = o[i, c] + s[i] * d[i, c]
                Wo[c, lane] = -d[i, c]
                G[c, lane] = m0 * cof[v, 0, c] + m1 * cof[v, 1, c] + m2 * cof[v, 2, c]
            inv_g = 1.0 / max(math.sqrt(G[0, lane] ** 2 + G[1, lane] ** 2 + G[2, lane] ** 2), 1e-30)
            for c in range(3):
                G[c, lane] *= inv_g
            if smooth:
                c1, c2 = b12[i, 0], b12[i, 1]
                c0 = 1.0 - c1 - c2
                n0, n1, n2 = (c0 * vn[fa, 0] + c1 * vn[fb, 0] + c2 * vn[fc, 0], c0 * vn[fa, 1] + c1 * vn[fb, 1]
                              + c2 * vn[fc, 1], c0 * vn[fa, 2] + c1 * vn[fb, 2] + c2 * vn[fc, 2])
                for c in range(3):
                    Ns[c, lane] = Rm[v, c, 0] * n0 + Rm[v, c, 1] * n1 + Rm[v, c, 2] * n2
        for lane in range(16):  # unit n_s; each normal flipped towards the ray by its own side (n . w_o >= 0)
            n0, n1, n2 = (Ns[0, lane], Ns[1, lane], Ns[2, lane]) if smooth else (G[0, lane], G[1, lane], G[2, lane])
            inv = 1.0 / max(math.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-30) if smooth else 1.0
            flip = -1.0 if G[0, lane] * Wo[0, lane] + G[1, lane] * Wo[1, lane] + G[2, lane] * Wo[2, lane] < 0 else 1.0
            is_back = n0 * Wo[0, lane] + n1 * Wo[1, lane] + n2 * Wo[2, lane] < 0  # n_s's side: back or two-sided flip
            back[lane] = is_back
            inv = -inv if is_back else inv
            Ns[0, lane], Ns[1, lane], Ns[2, lane] = n0 * inv, n1 * inv, n2 * inv
            G[0, lane], G[1, lane], G[2, lane] = G[0, lane] * flip, G[1, lane] * flip, G[2, lane] * flip
        for lt in range(nl):
            if kinds[lt] == POINT:  # w_i = (p - x) / r, L_i = I / r^2
                for lane in range(16):
                    w0, w1, w2 = lvec[lt, 0] - X[0, lane], lvec[lt, 1] - X[1, lane], lvec[lt, 2] - X[2, lane]
                    r = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                    inv_r = 1.0 / max(r, 1e-30)  # one division: the others are multiplications by it
                    Wi[lt, 0, lane], Wi[lt, 1, lane], Wi[lt, 2, lane] = w0 * inv_r, w1 * inv_r, w2 * inv_r
                    for c in range(3):
                        Li[lt, c, lane] = lpow[lt, c] * (inv_r * inv_r)
                    s_max[lt, lane] = r - 2.0 * eps
            else:  # directional: w_i = -direction, L_i = E
                for lane in range(16):
                    for c in range(3):
                        Wi[lt, c, lane], Li[lt, c, lane] = lvec[lt, c], lpow[lt, c]
                    s_max[lt, lane] = 1e30
            for lane in range(16):  # the shadow ray leaves x itself (the query passes x's own planes: `args`),
                # or, a light in x's plane, half eps above it on n_s's side (direct.visible); below the shading
                # horizon (n_s . w_i < -EDGE_ON) f cos+ is 0 whatever V: no ray, V = 0
                up = shadow_lift(G[0, lane], G[1, lane], G[2, lane], Ns[0, lane], Ns[1, lane], Ns[2, lane],
                                 Wi[lt, 0, lane], Wi[lt, 1, lane], Wi[lt, 2, lane], eps)
                for c in range(3):
                    Org[c, lane] = X[c, lane] + G[c, lane] * up
                hit[lane] = (Ns[0, lane] * Wi[lt, 0, lane] + Ns[1, lane] * Wi[lt, 1, lane]
                             + Ns[2, lane] * Wi[lt, 2, lane]) < -EDGE_ON
            _occlusion(query, handles_b, A_b, t_b, Org_b, Wi_b[lt], s_max_b[lt], views_b, m, packet_b, packet_at,
                       valid_b, valid_at, args_at, hit_b)
            for lane in range(m):
                lit[lt, lane] = 0.0 if hit[lane] else 1.0
                vis[rows[start + lane], lt] = not hit[lane]
        for c in range(3):
            for lane in range(16):
                Lacc[c, lane] = 0.0
        for lt in range(nl):  # L = sum over the lit lights of f(w_i, w_o) cos(theta_i) L_i
            if kind == DIFFUSE:  # albedo cos / pi
                for lane in range(16):
                    cos_i = (Ns[0, lane] * Wi[lt, 0, lane] + Ns[1, lane] * Wi[lt, 1, lane]
                             + Ns[2, lane] * Wi[lt, 2, lane])
                    ci = max(cos_i, 0.0) * INV_PI * lit[lt, lane]
                    for c in range(3):
                        Lacc[c, lane] += base[c] * ci * Li[lt, c, lane]
                continue
            for lane in range(16):
                f0, f1, f2 = _f_cos(base[0], base[1], base[2], rough, metal, spec,
                                    Ns[0, lane], Ns[1, lane], Ns[2, lane], Wi[lt, 0, lane], Wi[lt, 1, lane],
                                    Wi[lt, 2, lane], Wo[0, lane], Wo[1, lane], Wo[2, lane])
                Lacc[0, lane] += f0 * Li[lt, 0, lane] * lit[lt, lane]
                Lacc[1, lane] += f1 * Li[lt, 1, lane] * lit[lt, lane]
                Lacc[2, lane] += f2 * Li[lt, 2, lane] * lit[lt, lane]
        for lane in range(m):
            row, keep = rows[start + lane], two_sided or not back[lane]
            for c in range(3):
                L[row, c] = Lacc[c, lane] if keep else 0.0


@compiled
def shadow_lift(g0, g1, g2, n0, n1, n2, w0, w1, w2, eps):  # pragma: no cover - compiled
    """How far along n_g (g) the shadow ray towards w leaves x (direct.visible): 0, or for a light in x's plane
    (|n_g . w| <= EDGE_ON) half eps to the side of the shading normal n."""
    if abs(g0 * w0 + g1 * w1 + g2 * w2) > EDGE_ON:
        return 0.0
    return 0.5 * eps if g0 * n0 + g1 * n1 + g2 * n2 >= 0 else -0.5 * eps


@compiled
def _occlusion(query, handles, A, t, org, dirs, s_max, views, m, packet, packet_at, valid, valid_at, args_at, hit
               ):  # pragma: no cover - compiled
    """hit[k] for the m lanes' segments org + s dirs (org, dirs [3, 16]), 0 < s < s_max, against every handle
    (in its frame); lanes that enter with hit[k] set cast no ray. packet_at, valid_at, args_at: the buffers' and
    the query arguments' (embree.occlusion_args) addresses."""
    for h in range(handles.shape[0]):
        if A.shape[0] == 0:  # the world-space BVH: the lanes as they are
            for c in range(3):
                for k in range(16):
                    packet[16 * c + k], packet[64 + 16 * c + k] = org[c, k], dirs[c, k]
        else:
            for k in range(m):
                v = views[k] if A.shape[1] > 1 else 0
                x0, x1, x2 = org[0, k] - t[h, v, 0], org[1, k] - t[h, v, 1], org[2, k] - t[h, v, 2]
                for c in range(3):
                    packet[16 * c + k] = A[h, v, c, 0] * x0 + A[h, v, c, 1] * x1 + A[h, v, c, 2] * x2
                    packet[64 + 16 * c + k] = (A[h, v, c, 0] * dirs[0, k] + A[h, v, c, 1] * dirs[1, k]
                                               + A[h, v, c, 2] * dirs[2, k])
        any_lane = False
        for k in range(16):
            packet[128 + k] = s_max[k]
            valid[k] = -1 if k < m and not hit[k] else 0
            any_lane = any_lane or valid[k] != 0
        if any_lane:
            call_packet(query, valid_at, handles[h], packet_at, args_at)
            for k in range(m):
                if valid[k] and packet[128 + k] < 0:
                    hit[k] = True


@compiled
def _f_cos(c0, c1, c2, rough, metal, spec, n0, n1, n2, w0, w1, w2, o0, o1, o2):  # pragma: no cover
    """f(w_i, w_o) cos(theta_i) per colour channel for unit n, w_i, w_o: the GGX microfacet model of
    scene/material.py (base colour c)."""
    cos_i = n0 * w0 + n1 * w1 + n2 * w2
    cos_o = n0 * o0 + n1 * o1 + n2 * o2
    if not (cos_i > 0 and cos_o > 0):
        return 0.0, 0.0, 0.0
    a = max(rough * rough, 1e-4)
    a2 = a * a
    ci, co = max(cos_i, 1e-6), max(cos_o, 1e-6)
    h0, h1, h2 = w0 + o0, w1 + o1, w2 + o2
    inv = 1.0 / max(math.sqrt(h0 * h0 + h1 * h1 + h2 * h2), 1e-12)
    h0, h1, h2 = h0 * inv, h1 * inv, h2 * inv
    cos_h = max(n0 * h0 + n1 * h1 + n2 * h2, 0.0)
    D = a2 * INV_PI / (cos_h * cos_h * (a2 - 1) + 1) ** 2
    G = (2 * ci / (ci + math.sqrt(a2 + (1 - a2) * ci * ci))      # separable Smith G1(i) G1(o)
         * 2 * co / (co + math.sqrt(a2 + (1 - a2) * co * co)))
    schlick = (1 - min(max(o0 * h0 + o1 * h1 + o2 * h2, 0.0), 1.0)) ** 5
    specular = D * G / (4 * ci * co)
    return (_microfacet_channel(c0, metal, spec, schlick, specular) * ci,
            _microfacet_channel(c1, metal, spec, schlick, specular) * ci,
            _microfacet_channel(c2, metal, spec, schlick, specular) * ci)


@compiled
def _microfacet_channel(base, metal, spec, schlick, specular):  # pragma: no cover - compiled
    """One channel of the microfacet BRDF: (1 - metal)(1 - F) base / pi + D G F / (4 cos_i cos_o), Schlick's F."""
    F0 = 0.08 * spec * (1 - metal) + base * metal
    F = F0 + (1 - F0) * schlick
    return (1 - metal) * (1 - F) * base * INV_PI + specular * F
