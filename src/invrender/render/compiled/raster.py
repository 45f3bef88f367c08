"""Primary visibility of a forward pass by binning triangles to the pixels their projection covers (numba), the
same nearest hit as the ray query but without a BVH walk per camera ray: camera rays are coherent and share
their origin, so each triangle is tested only against the samples of the pixels under its screen bounding box.
The triangles are first sorted into bands of BAND pixel rows of each view; a band's samples (a few hundred kB)
stay in cache while all of its triangles are tested against them, instead of one sweep through memory per
triangle (a backdrop's two triangles cover every sample).

For a triangle (v0, e1 = v1 - v0, e2 = v2 - v0) and rays o + s d from the camera centre o, Moller-Trumbore's
quantities with sv = o - v0 are, by the triple-product identity, ratios of dot products of d with vectors that
are constant per triangle and view:

    n = e2 x e1,  a = e2 x sv,  q = sv x e1:   b1 = d.a / d.n,  b2 = d.q / d.n,  s = e2.q / d.n,

a hit when b1, b2 >= 0, b1 + b2 <= 1 and s > 0; the nearest over all triangles and objects wins. A triangle with
a vertex at or behind the camera plane is tested against every sample of the view (its projection is unbounded).
Within a band the triangles go nearest first, by a lower bound of their distance, and a pixel whose samples have
all hit nearer than a triangle's bound skips it (a z-buffer's early depth test).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ...jit import as_f32, compiled, njit
from ...parallel import map_rows
from ..sampling import dim_key, radical_inverse2, seed_key, uniform_scalar
from ..world import World


def available(world: World) -> bool:
    """Whether the binning applies: numba present and CPU tensors."""
    return njit is not None and world.objects[0].vertices.device.type == "cpu"


FACES_PER_SAMPLE = 0.15  # the binning pays below this many faces per camera sample, tracing the BVH above


def pays(world: World, spp: int) -> bool:
    """Whether binning the triangles finds the camera rays' hits faster than tracing them through the objects'
    BVHs: the binning sets up every triangle once per render (about 5e-7 s each on a 2-core VM), a BVH ray costs
    about 1e-7 s more per sample than a binned one, so binning wins while faces <= FACES_PER_SAMPLE samples
    (measured on a smooth icosphere of 20k to 1.3M faces at 256 and 1024 px, 4 and 16 spp:
    benchmarks/bench_scale.py)."""
    faces = sum(ow.faces.shape[0] for ow in world.objects)
    return faces <= FACES_PER_SAMPLE * world.B * world.H * world.W * spp


def camera_samples(world: World, seed: int, i0: int, i1: int, spp: int, ids: bool = True
                   ) -> tuple[torch.Tensor | None, ...]:
    """RenderJob.samples and world.camera_rays of the chunk i0 .. i1 - 1 in one compiled loop over the cores: the
    counters i, views b, pixels pix [N], image points px [N, 2] (the same numbers, to the bit: the pixels' shifts
    are sampling.pixel_shifts' through its compiled twin uniform_scalar, the rest is the same float32
    arithmetic), and the rays' origins (the camera centres) and unit directions
    d = R_c^T ((u - cx) / fx, (v - cy) / fy, 1) / |.| [N, 3]. Without `ids`, i, pix and px are None and b of a
    single view is a broadcast zero: a forward pass that shades with the compiled loops and keeps no samples for
    replays needs only the rays, and the loop is bound by the memory it writes (44 of its bytes per sample, 12
    without the ids)."""
    HW, N = world.H * world.W, i1 - i0
    K = as_f32(torch.stack([world.fx, world.fy, world.cx, world.cy], -1))  # float32, as camera_rays
    R_c = as_f32(world.R_c)
    n_ids, n_views = (N, N) if ids else (0, N if world.B > 1 else 0)  # rows written of (i, pix, px) and of b
    i, b, pix = np.empty(n_ids, np.int64), np.empty(n_views, np.int64), np.empty(n_ids, np.int64)
    px, d = np.empty((n_ids, 2), np.float32), np.empty((N, 3), np.float32)
    keys, stations = np.array([seed_key(seed), dim_key(0), dim_key(1)], np.int64), as_f32(radical_inverse2(spp))
    def rows(a: np.ndarray, r: slice) -> np.ndarray:  # a part's rows of an output that is written at all
        return a[r] if a.shape[0] else a

    map_rows(lambda r: _samples_and_rays(i0 + r.start, spp, HW, world.W, keys, stations, np.float32(1.0 / spp),
                                         K, R_c, rows(i, r), rows(b, r), rows(pix, r), rows(px, r), d[r]), N)
    b_t = torch.from_numpy(b) if n_views else torch.zeros(1, dtype=torch.int64).expand(N)
    C = world.centers.detach()
    o = C[0].expand(N, 3) if world.B == 1 else C[b_t]
    if not ids:
        return None, b_t, None, None, o, torch.from_numpy(d)
    return torch.from_numpy(i), b_t, torch.from_numpy(pix), torch.from_numpy(px), o, torch.from_numpy(d)


@compiled
def _samples_and_rays(g0, spp, HW, W, keys, stations, step, K, R_c, i, b, pix, px, d
                      ):  # pragma: no cover - compiled
    """Samples g0 .. g0 + N - 1 (the chunk's order: view, pixel, sample), pixel by pixel (the divisions once per
    pixel, not per sample); i, pix, px, and b are written only where they have rows (empty: not wanted)."""
    N = d.shape[0]
    ids, views = i.shape[0] > 0, b.shape[0] > 0
    for q in range(g0 // spp, (g0 + N - 1) // spp + 1):   # the pixel over all views
        v, p = q // HW, q % HW
        x0, y0 = np.float32(p % W), np.float32(p // W)
        du, dv = uniform_scalar(keys[0], p, keys[1]), uniform_scalar(keys[0], p, keys[2])  # pixel_shifts
        inv_fx, inv_fy, cx, cy = np.float32(1.0) / K[v, 0], np.float32(1.0) / K[v, 1], K[v, 2], K[v, 3]
        for s in range(max(0, g0 - q * spp), min(spp, g0 + N - q * spp)):   # its samples in the part
            k = q * spp + s - g0
            u = np.float32(s) * step + du
            w = stations[s] + dv
            # u, w < 2, so u - floor(u) is u or u - 1, exactly (a call to floor per sample cost 40 % of the loop)
            u = u - np.float32(1.0) if u >= np.float32(1.0) else u
            w = w - np.float32(1.0) if w >= np.float32(1.0) else w
            x, y = x0 + u, y0 + w
            if ids:
                i[k], pix[k], px[k, 0], px[k, 1] = p * spp + s, q, x, y
            if views:
                b[k] = v
            xc, yc = (x - cx) * inv_fx, (y - cy) * inv_fy
            d0 = R_c[v, 0, 0] * xc + R_c[v, 1, 0] * yc + R_c[v, 2, 0]
            d1 = R_c[v, 0, 1] * xc + R_c[v, 1, 1] * yc + R_c[v, 2, 1]
            d2 = R_c[v, 0, 2] * xc + R_c[v, 1, 2] * yc + R_c[v, 2, 2]
            inv = np.float32(1.0) / math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            d[k, 0], d[k, 1], d[k, 2] = d0 * inv, d1 * inv, d2 * inv


BAND = 8  # pixel rows per band


def primary_hits(world: World, i0: int, spp: int, d: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest hits of the camera rays of samples i0 .. i0 + N - 1 (the chunk's order: view, pixel, sample) with
    unit directions d [N, 3] -> (s [N] (inf on a miss), object [N] int8 (-1: miss), prim [N] int32, (b1, b2)
    [N, 2]): the replay record's types, ready to keep."""
    N = d.shape[0]
    s, obj, prim, b12 = np.empty(N, np.float32), np.empty(N, np.int8), np.empty(N, np.int32), np.empty((N, 2),
                                                                                                      np.float32)
    HW = world.H * world.W
    views = range(i0 // (HW * spp), (i0 + N - 1) // (HW * spp) + 1)
    bands = -(-world.H // BAND)
    key = ("raster", views.start, views.stop)
    if key not in world.memo:  # the triangles' setup and bins, once per render for every chunk of these views
        C = world.centers.detach().double().numpy()
        R_c = world.R_c.detach().double().numpy()
        t_c = world.t_c.detach().double().numpy()
        K = torch.stack([world.fx, world.fy, world.cx, world.cy], -1).detach().double().numpy()
        # every object's world-space vertices in every view of the chunk, faces renumbered into them
        Vw = np.concatenate([np.broadcast_to(ow.world_vertices.detach().double().numpy(),
                                             (world.B, *ow.world_vertices.shape[1:]))[views.start:views.stop]
                             for ow in world.objects], axis=1)
        first = np.cumsum([0] + [ow.world_vertices.shape[1] for ow in world.objects])
        faces = np.concatenate([ow.faces.numpy() + first[j] for j, ow in enumerate(world.objects)])
        owner = np.concatenate([np.full(ow.faces.shape[0], j, np.int64) for j, ow in enumerate(world.objects)])
        local = np.concatenate([np.arange(ow.faces.shape[0]) for ow in world.objects])
        tri, box, tri_view, tri_face = _setup(Vw, faces, views.start, C, R_c, t_c, K, world.H, world.W)
        start, rows = _bin(box, tri_view - views.start, len(views), bands, np.argsort(tri[:, 19]))
        world.memo[key] = (tri, box, tri_face, start, rows, owner, local)
    tri, box, tri_face, start, rows, owner, local = world.memo[key]
    dn = as_f32(d)
    map_rows(lambda r: _test_bands(tri, box, tri_face, start, rows, owner, local, views.start, bands, world.H,
                                   world.W, spp, i0 + r.start, dn[r], s[r], obj[r], prim[r], b12[r]), N)
    return torch.from_numpy(s), torch.from_numpy(obj), torch.from_numpy(prim), torch.from_numpy(b12)


@compiled
def _setup(Vw, faces, view0, C, R_c, t_c, K, H, W):  # pragma: no cover - compiled
    """Per (view, face) that can be seen: the ray-test vectors (n, a, q, c) relative to the view's camera centre,
    the projection's three edge lines (A, B, C: A u + B v + C is the distance in pixels, >= 0 inside;
    0, 0, 1 where the projection is unbounded or flat) and a lower bound of the ray distance s of any of its
    points, s_lo = max(|c| / |n| (the plane's distance from the centre), min_i |v_i - o| - the longest edge, 0)
    [T, 20], the pixel box (x0, x1, y0, y1) [T, 4] (the whole view for a face reaching behind the camera), the
    view [T] and the face [T]; rows ordered by view, then face."""
    nv, F = Vw.shape[0], faces.shape[0]
    tri = np.empty((nv * F, 20))
    pu, pw = np.empty(3), np.empty(3)
    box = np.empty((nv * F, 4), np.int64)
    view, face = np.empty(nv * F, np.int64), np.empty(nv * F, np.int64)
    T = 0
    for vi in range(nv):
        b = view0 + vi
        V = Vw[vi]
        o0, o1, o2 = C[b, 0], C[b, 1], C[b, 2]
        for f in range(F):
            ia, ib, ic = faces[f, 0], faces[f, 1], faces[f, 2]
            x_lo, x_hi, y_lo, y_hi, behind = 1e30, -1e30, 1e30, -1e30, False
            for corner, v in enumerate((ia, ib, ic)):
                zc = R_c[b, 2, 0] * V[v, 0] + R_c[b, 2, 1] * V[v, 1] + R_c[b, 2, 2] * V[v, 2] + t_c[b, 2]
                if zc <= 1e-9:
                    behind = True
                    break
                xc = R_c[b, 0, 0] * V[v, 0] + R_c[b, 0, 1] * V[v, 1] + R_c[b, 0, 2] * V[v, 2] + t_c[b, 0]
                yc = R_c[b, 1, 0] * V[v, 0] + R_c[b, 1, 1] * V[v, 1] + R_c[b, 1, 2] * V[v, 2] + t_c[b, 1]
                u, w = K[b, 0] * xc / zc + K[b, 2], K[b, 1] * yc / zc + K[b, 3]
                pu[corner], pw[corner] = u, w
                x_lo, x_hi, y_lo, y_hi = min(x_lo, u), max(x_hi, u), min(y_lo, w), max(y_hi, w)
            twice_area = (pu[1] - pu[0]) * (pw[2] - pw[0]) - (pu[2] - pu[0]) * (pw[1] - pw[0])
            for e in range(3):
                A_e, B_e, C_e = 0.0, 0.0, 1.0
                if not behind and abs(twice_area) > 1e-9:
                    i, j = e, (e + 1) % 3
                    A_e, B_e = pw[i] - pw[j], pu[j] - pu[i]
                    inv = (1.0 if twice_area > 0 else -1.0) / math.sqrt(A_e * A_e + B_e * B_e)
                    A_e, B_e = A_e * inv, B_e * inv
                    C_e = -(A_e * pu[i] + B_e * pw[i])
                tri[T, 10 + 3 * e], tri[T, 11 + 3 * e], tri[T, 12 + 3 * e] = A_e, B_e, C_e
            if behind:
                box[T, 0], box[T, 1], box[T, 2], box[T, 3] = 0, W - 1, 0, H - 1
            else:
                if x_hi < -1 or y_hi < -1 or x_lo > W + 1 or y_lo > H + 1:
                    continue
                # the samples of pixel x lie in [x, x + 1): pixels floor(lo) .. floor(hi), widened by a rounding margin
                box[T, 0] = max(int(np.floor(x_lo - 1e-3)), 0)
                box[T, 1] = min(int(np.floor(x_hi + 1e-3)), W - 1)
                box[T, 2] = max(int(np.floor(y_lo - 1e-3)), 0)
                box[T, 3] = min(int(np.floor(y_hi + 1e-3)), H - 1)
                if box[T, 0] > box[T, 1] or box[T, 2] > box[T, 3]:
                    continue
            e10, e11, e12 = V[ib, 0] - V[ia, 0], V[ib, 1] - V[ia, 1], V[ib, 2] - V[ia, 2]
            e20, e21, e22 = V[ic, 0] - V[ia, 0], V[ic, 1] - V[ia, 1], V[ic, 2] - V[ia, 2]
            sv0, sv1, sv2 = o0 - V[ia, 0], o1 - V[ia, 1], o2 - V[ia, 2]
            q0, q1, q2 = sv1 * e12 - sv2 * e11, sv2 * e10 - sv0 * e12, sv0 * e11 - sv1 * e10     # sv x e1
            tri[T, 0], tri[T, 1], tri[T, 2] = e21 * e12 - e22 * e11, e22 * e10 - e20 * e12, e20 * e11 - e21 * e10
            tri[T, 3], tri[T, 4], tri[T, 5] = e21 * sv2 - e22 * sv1, e22 * sv0 - e20 * sv2, e20 * sv1 - e21 * sv0
            tri[T, 6], tri[T, 7], tri[T, 8] = q0, q1, q2
            tri[T, 9] = e20 * q0 + e21 * q1 + e22 * q2                                       # e2 . q
            n_len = math.sqrt(tri[T, 0] ** 2 + tri[T, 1] ** 2 + tri[T, 2] ** 2)
            edge = math.sqrt(max(e10 * e10 + e11 * e11 + e12 * e12, e20 * e20 + e21 * e21 + e22 * e22,
                                 (e20 - e10) ** 2 + (e21 - e11) ** 2 + (e22 - e12) ** 2))
            near = min(math.sqrt(sv0 * sv0 + sv1 * sv1 + sv2 * sv2),
                       math.sqrt((o0 - V[ib, 0]) ** 2 + (o1 - V[ib, 1]) ** 2 + (o2 - V[ib, 2]) ** 2),
                       math.sqrt((o0 - V[ic, 0]) ** 2 + (o1 - V[ic, 1]) ** 2 + (o2 - V[ic, 2]) ** 2))
            tri[T, 19] = max(abs(tri[T, 9]) / n_len if n_len > 0 else 0.0, near - edge, 0.0)
            view[T], face[T] = b, f
            T += 1
    return tri[:T], box[:T], view[:T], face[:T]


@compiled
def _bin(box, view, views, bands, order):  # pragma: no cover - compiled
    """Counting sort of the rows into the bins view * bands + band that their pixel boxes reach (view counted
    from the chunk's first), in `order` within a bin -> (start [bins + 1], rows [total])."""
    count = np.zeros(views * bands + 1, np.int64)
    for t in order:
        for band in range(box[t, 2] // BAND, box[t, 3] // BAND + 1):
            count[view[t] * bands + band + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    rows = np.empty(start[-1], np.int64)
    for t in order:
        for band in range(box[t, 2] // BAND, box[t, 3] // BAND + 1):
            k = view[t] * bands + band
            rows[fill[k]] = t
            fill[k] += 1
    return start, rows


@compiled
def _reaches(A_e, B_e, C_e, x, y):  # pragma: no cover - compiled
    """Whether pixel [x, x + 1) x [y, y + 1) reaches within 1e-3 px of the inside of edge line A u + B v + C >= 0
    (unit normal): its centre's distance plus half its extent along the normal."""
    return A_e * (x + 0.5) + B_e * (y + 0.5) + C_e + 0.5 * (abs(A_e) + abs(B_e)) >= -1e-3


@compiled
def _test_bands(tri, box, face, start, rows, owner, local, view0, bands, H, W, spp, i0, d, s_best, obj, prim, b12
                ):  # pragma: no cover - compiled
    """Moller-Trumbore through the per-triangle vectors for the samples i0 .. i0 + N - 1 under each binned
    triangle's pixel box, band by band, nearest first (the bins hold their triangles in the order of s_lo); the
    nearest hit wins, on a tie the triangle tested first (the lower s_lo; the same order every run). A pixel whose
    samples all hit nearer than a triangle's bound s_lo (far[q]: the farthest of them) skips that triangle: a
    closed mesh's back faces and what lies behind it are not tested sample by sample (on the 20,480-face
    sphere before a backdrop, 1.8 M sample tests instead of 4.5 M)."""
    N = d.shape[0]
    HW = H * W
    p0 = i0 // spp
    far = np.full((i0 + N - 1) // spp - p0 + 1, np.inf)  # per pixel of the part: the farthest best hit
    lanes = np.zeros((7, 16))  # d, the best s so far, b1 den, b2 den, den
    X, Y, Z, S, P1, P2, DEN = lanes[0], lanes[1], lanes[2], lanes[3], lanes[4], lanes[5], lanes[6]
    hit = np.zeros(16, np.bool_)
    for k in range(N):  # no hit yet (each thread sets its own part: the pages land where they are used)
        s_best[k], obj[k], prim[k], b12[k, 0], b12[k, 1] = np.inf, -1, -1, 0.0, 0.0
    for k_bin in range(start.shape[0] - 1):
        b, band = view0 + k_bin // bands, k_bin % bands
        y0, y1 = band * BAND, min(H, (band + 1) * BAND) - 1
        if (b * HW + (y1 + 1) * W) * spp - i0 <= 0 or (b * HW + y0 * W) * spp - i0 >= N:
            continue  # none of the band's samples is in this part
        for e in range(start[k_bin], start[k_bin + 1]):
            t = rows[e]
            n0, n1, n2, a0, a1, a2 = tri[t, 0], tri[t, 1], tri[t, 2], tri[t, 3], tri[t, 4], tri[t, 5]
            q0, q1, q2, c = tri[t, 6], tri[t, 7], tri[t, 8], tri[t, 9]
            A0, B0, C0, A1, B1, C1 = tri[t, 10], tri[t, 11], tri[t, 12], tri[t, 13], tri[t, 14], tri[t, 15]
            A2, B2, C2 = tri[t, 16], tri[t, 17], tri[t, 18]
            s_lo = tri[t, 19] * (1.0 - 1e-6)  # below the float32 rays' own rounding of s
            obj_t, prim_t = owner[face[t]], local[face[t]]
            for y in range(max(box[t, 2], y0), min(box[t, 3], y1) + 1):
                for x in range(box[t, 0], box[t, 1] + 1):
                    q = b * HW + y * W + x
                    base = q * spp - i0
                    if base + spp <= 0 or base >= N or s_lo >= far[q - p0]:
                        continue
                    if not (_reaches(A0, B0, C0, x, y) and _reaches(A1, B1, C1, x, y) and _reaches(A2, B2, C2, x, y)):
                        continue  # the pixel lies outside the projected triangle
                    k0, k1 = max(base, 0), min(base + spp, N)
                    won = False
                    for k in range(k0, k1, 16):  # 16 samples at a time, as lanes the compiler vectorises
                        m = min(16, k1 - k)
                        for lane in range(16):  # gather (the lanes past m repeat the last sample)
                            kk = k + min(lane, m - 1)
                            X[lane], Y[lane], Z[lane], S[lane] = d[kk, 0], d[kk, 1], d[kk, 2], s_best[kk]
                        for lane in range(16):
                            den = X[lane] * n0 + Y[lane] * n1 + Z[lane] * n2
                            # b1 = d.a / den, b2 = d.q / den, s = c / den: the tests multiplied through by |den|
                            sign = 1.0 if den > 0 else -1.0
                            w1 = (X[lane] * a0 + Y[lane] * a1 + Z[lane] * a2) * sign
                            w2 = (X[lane] * q0 + Y[lane] * q1 + Z[lane] * q2) * sign
                            aden, cs = den * sign, c * sign
                            hit[lane] = (w1 >= 0.0 and w2 >= 0.0 and w1 + w2 <= aden and aden >= 1e-30 and cs > 0.0
                                         and cs < S[lane] * aden)
                            P1[lane], P2[lane], DEN[lane] = w1 * sign, w2 * sign, den
                        for lane in range(m):
                            if hit[lane]:
                                inv = 1.0 / DEN[lane]
                                s_best[k + lane], obj[k + lane], prim[k + lane] = c * inv, obj_t, prim_t
                                b12[k + lane, 0], b12[k + lane, 1] = P1[lane] * inv, P2[lane] * inv
                                won = True
                    if won:
                        deepest = 0.0
                        for k in range(k0, k1):
                            deepest = max(deepest, s_best[k])
                        far[q - p0] = deepest
