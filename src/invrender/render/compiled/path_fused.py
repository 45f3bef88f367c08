"""The path tracer's forward pass (render/integrators/path.py's estimator, no gradient) as one compiled loop
(numba): the paths 16 at a time as lanes, each step one Embree packet for the nearest hits and one occlusion packet per
light, everything else in registers and lane arrays. The torch code of render/integrators/path.py stays the
reference and is what the backward pass replays; tests/test_path.py holds the two to the same images.

Covered: the merged world-space BVH (every object with one pose), Embree, constant-valued Diffuse and
Microfacet materials, and every light (point, directional, a constant or an equirectangular sky, area lights).
The random numbers, samples, MIS weights and Russian roulette are those of render/integrators/path.py, term by term:
per step k the dimensions DIM_PATH + k (4 + 3 n_lights) + (0, 1, 2: the BRDF lobe and direction; 3: roulette;
4 + 3 l ...: light l's sample).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ...accel.embree import INVALID_ID, EmbreeAccel, call_packet, new_packet, occlusion_args
from ...jit import as_f32, borrowed, compiled, njit
from ...parallel import map_rows
from ...scene.material import F0_PER_SPECULAR, Diffuse, Microfacet
from ...vecmath import EDGE_ON, normalize
from ..integrators.path import DIM_PATH, RR_MAX_SURVIVAL, PathSettings
from ..sampling import dim_key, seed_key, uniform_scalar
from ..sampling.bsdf import SPECULAR_SHARE
from ..world import World
from .fused import _f_cos, shadow_lift

POINT, DIRECTIONAL, ENV_CONSTANT, ENV_MAP, AREA = 0, 1, 2, 3, 4
DIFFUSE, MICROFACET = 0, 1
INV_PI = 1.0 / math.pi
MAX_COUNTER = (1 << 31) - 1  # uniform_scalar's counters


def supported(world: World, counter: torch.Tensor) -> bool:
    """Whether the paths of `world` can be traced by the compiled loop (see the module docstring)."""
    if njit is None or world.merged is None or not isinstance(world.merged[0], EmbreeAccel):
        return False
    if counter.numel() and int(counter.max()) > MAX_COUNTER:
        return False
    for j, ow in enumerate(world.objects):
        if ow.vertices.device.type != "cpu" or not isinstance(ow.source.material, (Diffuse, Microfacet)):
            return False
        if any(v.dim() >= 3 for v in world.material_params[j].values()):
            return False
    return True


def _geometry(world: World):
    """All objects' triangles as the merged world-space BVH numbers them: corner vertex indices [F, 3] into the
    concatenated vertices, owner object [F], unit winding normals [F, 3] (world), whether each object is smooth
    [n], and its vertex normals in the world frame [V, 3] (zeros for flat objects)."""
    first_vertex = np.cumsum([0] + [ow.world_vertices.shape[1] for ow in world.objects])
    faces = np.concatenate([ow.faces.numpy() + first_vertex[j] for j, ow in enumerate(world.objects)])
    owner = np.concatenate([np.full(ow.faces.shape[0], j, np.int64) for j, ow in enumerate(world.objects)])
    n_g = np.concatenate([as_f32(normalize(ow.object_face_normals @ ow.cofactor[0])) for ow in world.objects])
    smooth = np.array([ow.vertex_normals is not None for ow in world.objects])
    vn = np.concatenate([as_f32(ow.vertex_normals @ ow.R[0].detach().T) if ow.vertex_normals is not None
                         else np.zeros((ow.world_vertices.shape[1], 3), np.float32) for ow in world.objects])
    return faces, owner, n_g, smooth, vn


def _materials(world: World):
    """Per object: kind, base colour [3], roughness, metallic, specular, two-sided, emission [3], and the index
    of the area light it is (-1: none)."""
    n = len(world.objects)
    kind, two_sided, emitter = np.zeros(n, np.int64), np.zeros(n, np.bool_), np.full(n, -1, np.int64)
    base, emission = np.zeros((n, 3), np.float32), np.zeros((n, 3), np.float32)
    rough, metal, spec = np.ones(n, np.float32), np.zeros(n, np.float32), np.zeros(n, np.float32)
    for j, ow in enumerate(world.objects):
        material, p = ow.source.material, world.material_params[j]
        two_sided[j] = material.two_sided
        if isinstance(material, Diffuse):
            kind[j], base[j] = DIFFUSE, as_f32(p["albedo"]).reshape(-1)[:3] * np.ones(3, np.float32)
        else:
            kind[j], base[j] = MICROFACET, as_f32(p["base_color"]).reshape(-1)[:3] * np.ones(3, np.float32)
            rough[j], metal[j], spec[j] = (float(p[k].reshape(-1)[0]) for k in ("roughness", "metallic", "specular"))
    for l_idx, j in world.emitters.items():
        emitter[j], emission[j] = l_idx, as_f32(world.objects[j].emission).reshape(-1)[:3] * np.ones(3, np.float32)
    return kind, base, rough, metal, spec, two_sided, emission, emitter


def _lights(world: World):
    """Per light: kind, a vector (position, or the direction towards a distant light), a power [3] (intensity,
    irradiance or radiance), the area lights' triangles (float64 [T, 3, 3]), their face CDF [T], face
    normals [T, 3], first triangle [nl + 1] and total area [nl]; and the sky map's sampling tables."""
    nl = len(world.lights)
    kinds, lvec, lpow = np.zeros(nl, np.int64), np.zeros((nl, 3), np.float32), np.zeros((nl, 3), np.float32)
    tris, cdfs, normals, first, areas = [], [], [], [0], np.zeros(nl)
    sky = (np.zeros((1, 1, 3), np.float32), np.zeros(1), np.zeros(1, np.float32), np.zeros(2))
    for l_idx, (kind, params, _) in enumerate(world.lights):
        if kind == "point":
            kinds[l_idx], lvec[l_idx], lpow[l_idx] = POINT, as_f32(params["position"]), as_f32(params["intensity"])
        elif kind == "directional":
            d = params["direction"]
            kinds[l_idx], lvec[l_idx] = DIRECTIONAL, as_f32(-d / d.norm())
            lpow[l_idx] = as_f32(params["irradiance"])
        elif kind == "environment":
            sampler = world.environment_sampler()
            radiance = params["radiance"]
            if radiance.dim() == 1:
                kinds[l_idx], lpow[l_idx] = ENV_CONSTANT, as_f32(radiance)
            else:
                kinds[l_idx] = ENV_MAP
                if sampler.cells is None:  # a black map: nothing to sample, nothing to see
                    kinds[l_idx], lpow[l_idx] = ENV_CONSTANT, 0.0
                else:
                    sky = (as_f32(radiance), sampler.cdf.numpy(), sampler.density.numpy(),
                           sampler.cos_theta.numpy())
        else:
            kinds[l_idx], lpow[l_idx] = AREA, as_f32(params["radiance"])
            area = world.area_sampler(l_idx)
            tris.append(area.triangles.numpy())
            cdfs.append(area.cdf.numpy())
            normals.append(area.normals.numpy())
            areas[l_idx] = area.area
        first.append(first[-1] + (tris[-1].shape[0] if kind == "area" else 0))
    cat = (lambda parts, shape, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype))
    return (kinds, lvec, lpow, cat(tris, (0, 3, 3), np.float64), cat(cdfs, (0,), np.float64),
            cat(normals, (0, 3), np.float32), np.array(first, np.int64), areas, sky)


def trace_paths_fused(world: World, o: torch.Tensor, d: torch.Tensor, counter: torch.Tensor, seed: int,
                      settings: PathSettings) -> torch.Tensor:
    """Radiance [N, 3] along camera rays (o, d) [N, 3] with counters [N]: what render/path.trace_paths returns as
    its first value, from the compiled loop (`supported` must hold)."""
    accel = world.merged[0]
    if "path_fused" not in world.memo:  # once per world: every chunk, and the backward pass's estimate, reuse it
        world.memo["path_fused"] = (*_geometry(world), *_materials(world), *_lights(world))
    (faces, owner, n_g, smooth, vn, kind, base, rough, metal, spec, two_sided, emission, emitter, kinds, lvec, lpow,
     tris, cdfs, lnormals, first, areas, (sky, sky_cdf, sky_density, sky_cos)) = world.memo["path_fused"]
    dims = np.array([dim_key(DIM_PATH + k * (4 + 3 * len(world.lights)) + c)
                     for k in range(settings.max_depth) for c in range(4 + 3 * len(world.lights))],
                    np.int64).reshape(settings.max_depth, -1)
    N = o.shape[0]
    L = np.zeros((N, 3), np.float32)
    o_n = np.ascontiguousarray(as_f32(o.expand(N, 3)))
    d_n, c_n = as_f32(d), counter.numpy().astype(np.int64)
    key = seed_key(seed)
    map_rows(lambda r: _paths(o_n[r], d_n[r], c_n[r], key, dims, settings.max_depth, settings.rr_depth,
                              world.ray_eps, accel.intersect16, accel.handle, accel.occluded16, accel.shading_handle,
                              faces, owner, n_g, smooth, vn, kind, base, rough, metal, spec, two_sided, emission,
                              emitter, kinds, lvec, lpow, tris, cdfs, lnormals, first, areas, sky, sky_cdf,
                              sky_density, sky_cos, occlusion_args(world.ray_eps), L[r]), N)
    return torch.from_numpy(L)


@compiled
def _search(cdf, lo, hi, u):  # pragma: no cover - compiled
    """The first index i in [lo, hi) with cdf[i] > u (torch.searchsorted(..., right=True)), at most hi - 1."""
    a, b = lo, hi
    while a < b:
        mid = (a + b) // 2
        if cdf[mid] > u:
            b = mid
        else:
            a = mid + 1
    return min(a, hi - 1)


@compiled
def _sky_eval(kinds_l, lpow_l, sky, w0, w1, w2):  # pragma: no cover - compiled
    """The sky's radiance from direction w: constant, or scene/light._latlong_lookup's bilinear lookup."""
    if kinds_l == ENV_CONSTANT:
        return lpow_l[0], lpow_l[1], lpow_l[2]
    H, W = sky.shape[0], sky.shape[1]
    u = math.atan2(w0, -w2) / (2 * math.pi)
    u = u - math.floor(u)
    v = math.acos(min(max(w1, -1.0), 1.0)) / math.pi
    x = u * W - 0.5
    y = min(max(v * (H - 1), 0.0), H - 1.0)
    x0 = math.floor(x)
    y0 = min(math.floor(y), max(H - 2, 0))
    fx, fy = x - x0, y - y0
    r0, r1 = min(max(int(y0), 0), H - 1), min(max(int(y0) + 1, 0), H - 1)
    c0, c1 = int(x0) % W, (int(x0) + 1) % W
    return (_bilinear(sky, r0, r1, c0, c1, fx, fy, 0), _bilinear(sky, r0, r1, c0, c1, fx, fy, 1),
            _bilinear(sky, r0, r1, c0, c1, fx, fy, 2))


@compiled
def _bilinear(sky, r0, r1, c0, c1, fx, fy, c):  # pragma: no cover - compiled
    return ((1 - fy) * ((1 - fx) * sky[r0, c0, c] + fx * sky[r0, c1, c])
            + fy * ((1 - fx) * sky[r1, c0, c] + fx * sky[r1, c1, c]))


@compiled
def _sky_pdf(kinds_l, sky, sky_density, w0, w1, w2):  # pragma: no cover - compiled
    """emitters.EnvironmentSampler.pdf."""
    if kinds_l == ENV_CONSTANT:
        return 1.0 / (4 * math.pi)
    H, W = sky.shape[0], sky.shape[1]
    u = math.atan2(w0, -w2) / (2 * math.pi)
    u = u - math.floor(u)
    v = math.acos(min(max(w1, -1.0), 1.0)) / math.pi
    col = min(max(int(u * W), 0), W - 1)
    row = min(max(int(v * (H - 1)), 0), H - 2)
    return sky_density[row * W + col]


@compiled
def _sky_sample(kinds_l, sky, sky_cdf, sky_density, sky_cos, u0, u1, u2):  # pragma: no cover - compiled
    """emitters.EnvironmentSampler.sample -> (w0, w1, w2, p)."""
    if kinds_l == ENV_CONSTANT:
        z = 1 - 2 * u1
        r = math.sqrt(max(1 - z * z, 0.0))
        phi = 2 * math.pi * u2
        return r * math.cos(phi), z, r * math.sin(phi), 1.0 / (4 * math.pi)
    W = sky.shape[1]
    c = _search(sky_cdf, 0, sky_cdf.shape[0], min(np.float64(u0), sky_cdf[-1] * (1 - 1e-12)))
    row, col = c // W, c % W
    ct0, ct1 = sky_cos[row], sky_cos[row + 1]
    cos_t = np.float32(ct0 + (ct1 - ct0) * np.float64(u1))
    phi = np.float32((col + np.float64(u2)) * (2 * math.pi / W))
    sin_t = math.sqrt(max(1 - cos_t * cos_t, 0.0))
    return sin_t * math.sin(phi), cos_t, -sin_t * math.cos(phi), sky_density[c]


@compiled
def _specular_share(base, metal, spec, cos_o):  # pragma: no cover - compiled
    """bsdf._specular_share: the GGX lobe's sampling probability from the lobes' Fresnel weights at w_o."""
    schlick = (1 - min(max(cos_o, 0.0), 1.0)) ** 5
    w_spec, w_diff = 0.0, 0.0
    for c in range(3):
        F0 = F0_PER_SPECULAR * spec * (1 - metal) + base[c] * metal
        F = F0 + (1 - F0) * schlick
        w_spec += F / 3
        w_diff += (1 - metal) * (1 - F) * base[c] / 3
    return min(max(w_spec / max(w_spec + w_diff, 1e-12), SPECULAR_SHARE[0]), SPECULAR_SHARE[1])


@compiled
def _bsdf_pdf(kind, base, rough, metal, spec, n0, n1, n2, w0, w1, w2, o0, o1, o2):  # pragma: no cover
    """bsdf.pdf: the density of the BRDF sample w given w_o, at unit shading normal n."""
    cos_i = n0 * w0 + n1 * w1 + n2 * w2
    if cos_i <= 0:
        return 0.0
    p_diffuse = cos_i * INV_PI
    if kind == DIFFUSE:
        return p_diffuse
    a = max(rough * rough, 1e-4)
    a2 = a * a
    cos_o = max(n0 * o0 + n1 * o1 + n2 * o2, 1e-6)
    h0, h1, h2 = w0 + o0, w1 + o1, w2 + o2
    inv = 1.0 / max(math.sqrt(h0 * h0 + h1 * h1 + h2 * h2), 1e-12)
    cos_h = max((n0 * h0 + n1 * h1 + n2 * h2) * inv, 0.0)
    D = a2 / (math.pi * (cos_h * cos_h * (a2 - 1) + 1) ** 2)
    g1 = 2 * cos_o / (cos_o + math.sqrt(a2 + (1 - a2) * cos_o * cos_o))
    k = _specular_share(base, metal, spec, n0 * o0 + n1 * o1 + n2 * o2)
    return k * D * g1 / (4 * cos_o) + (1 - k) * p_diffuse


@compiled
def _frame(n0, n1, n2):  # pragma: no cover - compiled
    """sampling.frame: tangents (s, t) completing n (Duff et al. 2017)."""
    sign = 1.0 if n2 >= 0 else -1.0
    a = -1.0 / (sign + n2)
    b = n0 * n1 * a
    return (1 + sign * n0 * n0 * a, sign * b, -sign * n0), (b, sign + n1 * n1 * a, -n1)


@compiled
def _bsdf_sample(kind, base, rough, metal, spec, n0, n1, n2, o0, o1, o2, u_lobe, u1, u2):  # pragma: no cover
    """bsdf.sample -> (w0, w1, w2, p): cosine lobe, or GGX visible normals (Heitz 2018) reflected."""
    s, t = _frame(n0, n1, n2)
    r = math.sqrt(u1)
    phi = 2 * math.pi * u2
    lx, ly, lz = r * math.cos(phi), r * math.sin(phi), math.sqrt(max(1 - u1, 0.0))
    d0 = s[0] * lx + t[0] * ly + n0 * lz
    d1 = s[1] * lx + t[1] * ly + n1 * lz
    d2 = s[2] * lx + t[2] * ly + n2 * lz
    if kind == DIFFUSE:
        return d0, d1, d2, max(n0 * d0 + n1 * d1 + n2 * d2, 0.0) * INV_PI
    k = _specular_share(base, metal, spec, n0 * o0 + n1 * o1 + n2 * o2)
    if not u_lobe < k:
        return d0, d1, d2, _bsdf_pdf(kind, base, rough, metal, spec, n0, n1, n2, d0, d1, d2, o0, o1, o2)
    a = max(rough * rough, 1e-4)
    vx, vy, vz = o0 * s[0] + o1 * s[1] + o2 * s[2], o0 * t[0] + o1 * t[1] + o2 * t[2], max(
        o0 * n0 + o1 * n1 + o2 * n2, 1e-6)
    vx, vy = a * vx, a * vy
    inv = 1.0 / max(math.sqrt(vx * vx + vy * vy + vz * vz), 1e-30)
    vx, vy, vz = vx * inv, vy * inv, vz * inv
    len2 = vx * vx + vy * vy
    if len2 > 0:
        il = 1.0 / math.sqrt(max(len2, 1e-30))
        t1x, t1y, t1z = -vy * il, vx * il, 0.0
    else:
        t1x, t1y, t1z = 1.0, 0.0, 0.0
    t2x, t2y, t2z = vy * t1z - vz * t1y, vz * t1x - vx * t1z, vx * t1y - vy * t1x
    p1, p2 = r * math.cos(phi), r * math.sin(phi)
    sh = 0.5 * (1 + vz)
    p2 = (1 - sh) * math.sqrt(max(1 - p1 * p1, 0.0)) + sh * p2
    pz = math.sqrt(max(1 - p1 * p1 - p2 * p2, 0.0))
    nx, ny, nz = p1 * t1x + p2 * t2x + pz * vx, p1 * t1y + p2 * t2y + pz * vy, p1 * t1z + p2 * t2z + pz * vz
    nx, ny, nz = a * nx, a * ny, max(nz, 0.0)
    inv = 1.0 / max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-30)
    nx, ny, nz = nx * inv, ny * inv, nz * inv
    h0 = s[0] * nx + t[0] * ny + n0 * nz
    h1 = s[1] * nx + t[1] * ny + n1 * nz
    h2 = s[2] * nx + t[2] * ny + n2 * nz
    oh = o0 * h0 + o1 * h1 + o2 * h2
    w0, w1, w2 = 2 * oh * h0 - o0, 2 * oh * h1 - o1, 2 * oh * h2 - o2
    return w0, w1, w2, _bsdf_pdf(kind, base, rough, metal, spec, n0, n1, n2, w0, w1, w2, o0, o1, o2)


@compiled
def _f(kind, base, rough, metal, spec, n0, n1, n2, w0, w1, w2, o0, o1, o2):  # pragma: no cover - compiled
    """f(w_i, w_o) cos(theta_i) per channel (Material.eval)."""
    if kind == DIFFUSE:
        ci = max(n0 * w0 + n1 * w1 + n2 * w2, 0.0) * INV_PI
        return base[0] * ci, base[1] * ci, base[2] * ci
    return _f_cos(base[0], base[1], base[2], rough, metal, spec, n0, n1, n2, w0, w1, w2, o0, o1, o2)


@compiled
def _power(a, b):  # pragma: no cover - compiled
    """path.power_heuristic."""
    return a * a / max(a * a + b * b, 1e-30)


@compiled
def _query(fn, handle, packet, packet_at, valid, valid_at, args_at, org, dirs, tfar, active, m):  # pragma: no cover
    """One packet of the lanes with `active` set: org, dirs [3, 16], tfar [16] -> the packet after the query (with
    the arguments at args_at, 0 for the defaults)."""
    any_lane = False
    for k in range(16):
        for c in range(3):
            packet[16 * c + k], packet[64 + 16 * c + k] = org[c, k], dirs[c, k]
        packet[128 + k] = tfar[k]
        valid[k] = -1 if k < m and active[k] else 0
        any_lane = any_lane or valid[k] != 0
    if any_lane:
        call_packet(fn, valid_at, handle, packet_at, args_at)
    return any_lane


@compiled
def _paths(o, d, counter, key, dims, max_depth, rr_depth, eps, intersect, handle, occluded, shading_handle,
           faces, owner, n_g, smooth, vn, kind, base, rough, metal, spec, two_sided, emission, emitter,
           kinds, lvec, lpow, tris, cdfs, lnormals, first, areas, sky, sky_cdf, sky_density, sky_cos, args, L
           ):  # pragma: no cover - compiled
    """The walks of rays (o, d) [N, 3], 16 at a time (render/path.trace_paths, step by step), into L [N, 3]."""
    nl = kinds.shape[0]
    packet, words, valid = new_packet()
    packet_at, valid_at, args_at = packet.ctypes.data, valid.ctypes.data, np.int64(args.ctypes.data)
    packet_b, valid_b = borrowed(packet), borrowed(valid)  # for the query helper; indexed here: the owners, so
    # that they live to the end (a borrowed view keeps nothing alive, and the queries write into the buffer)
    O, D, beta, acc = np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16))
    X, G, Ns, Wi, Org = np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16)), np.zeros((3, 16))
    tfar, p_prev, Lw = np.zeros(16), np.zeros(16), np.zeros((3, 16))
    alive, front, cast = np.zeros(16, np.bool_), np.zeros(16, np.bool_), np.zeros(16, np.bool_)
    obj_of, light_p = np.zeros(16, np.int64), np.zeros(16)
    for start in range(0, o.shape[0], 16):
        m = min(16, o.shape[0] - start)
        for k in range(16):
            alive[k] = k < m
            p_prev[k] = -1.0  # camera rays
            for c in range(3):
                O[c, k] = o[start + k, c] if k < m else 0.0
                D[c, k] = d[start + k, c] if k < m else 1.0
                beta[c, k], acc[c, k] = 1.0, 0.0
        for step in range(max_depth):
            for k in range(16):
                tfar[k] = np.inf
                words[288 + k], words[304 + k] = INVALID_ID, INVALID_ID  # geomID, instID: no hit yet
            if not _query(intersect, handle, packet_b, packet_at, valid_b, valid_at, 0, O, D, tfar, alive, m):
                break
            for k in range(m):
                if not alive[k]:
                    continue
                if words[288 + k] == INVALID_ID:  # escaped: the sky, MIS-weighted against its sampling
                    alive[k] = False
                    for lt in range(nl):
                        if kinds[lt] == ENV_CONSTANT or kinds[lt] == ENV_MAP:
                            e0, e1, e2 = _sky_eval(kinds[lt], lpow[lt], sky, D[0, k], D[1, k], D[2, k])
                            w = 1.0 if p_prev[k] < 0 else _power(
                                p_prev[k], _sky_pdf(kinds[lt], sky, sky_density, D[0, k], D[1, k], D[2, k]))
                            acc[0, k] += beta[0, k] * w * e0
                            acc[1, k] += beta[1, k] * w * e1
                            acc[2, k] += beta[2, k] * w * e2
                            break
                    continue
                f = words[272 + k]
                s = packet[128 + k]
                j = owner[f]
                obj_of[k] = j
                for c in range(3):
                    X[c, k] = O[c, k] + s * D[c, k]
                    G[c, k] = n_g[f, c]
                is_back = G[0, k] * D[0, k] + G[1, k] * D[1, k] + G[2, k] * D[2, k] > 0
                flip = -1.0 if is_back else 1.0
                if smooth[j]:
                    c1, c2 = packet[240 + k], packet[256 + k]
                    c0 = 1.0 - c1 - c2
                    fa, fb, fc = faces[f, 0], faces[f, 1], faces[f, 2]
                    n0 = c0 * vn[fa, 0] + c1 * vn[fb, 0] + c2 * vn[fc, 0]
                    n1 = c0 * vn[fa, 1] + c1 * vn[fb, 1] + c2 * vn[fc, 1]
                    n2 = c0 * vn[fa, 2] + c1 * vn[fb, 2] + c2 * vn[fc, 2]
                    is_back = n0 * D[0, k] + n1 * D[1, k] + n2 * D[2, k] > 0  # the shading normal's side
                    inv = 1.0 / max(math.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-30) * (-1.0 if is_back else 1.0)
                    Ns[0, k], Ns[1, k], Ns[2, k] = n0 * inv, n1 * inv, n2 * inv
                else:
                    Ns[0, k], Ns[1, k], Ns[2, k] = G[0, k] * flip, G[1, k] * flip, G[2, k] * flip
                for c in range(3):
                    G[c, k] *= flip
                front[k] = two_sided[j] or not is_back
                if emitter[j] >= 0:  # an area light: its front's radiance, MIS-weighted; the walk ends
                    alive[k] = False
                    if not is_back:
                        w = 1.0
                        if p_prev[k] >= 0:
                            cos_y = -(G[0, k] * D[0, k] + G[1, k] * D[1, k] + G[2, k] * D[2, k])  # G faces the ray
                            w = _power(p_prev[k], s * s / (areas[emitter[j]] * max(cos_y, 1e-12)))
                        for c in range(3):
                            acc[c, k] += beta[c, k] * w * emission[j, c]
            if step + 2 > max_depth:
                break
            for lt in range(nl):  # next-event estimation at every alive lane
                for k in range(16):
                    cast[k] = False  # no shadow ray unless set below
                    Lw[0, k], Lw[1, k], Lw[2, k] = 0.0, 0.0, 0.0
                    light_p[k] = 0.0
                for k in range(m):
                    if not alive[k]:
                        continue
                    cj = counter[start + k]
                    u0 = uniform_scalar(key, cj, dims[step, 4 + 3 * lt])
                    u1 = uniform_scalar(key, cj, dims[step, 5 + 3 * lt])
                    u2 = uniform_scalar(key, cj, dims[step, 6 + 3 * lt])
                    kl = kinds[lt]
                    if kl == POINT:
                        w0, w1, w2 = lvec[lt, 0] - X[0, k], lvec[lt, 1] - X[1, k], lvec[lt, 2] - X[2, k]
                        r = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                        ir = 1.0 / max(r, 1e-30)
                        Wi[0, k], Wi[1, k], Wi[2, k] = w0 * ir, w1 * ir, w2 * ir
                        for c in range(3):
                            Lw[c, k] = lpow[lt, c] * ir * ir
                        tfar[k] = r - 2 * eps
                        light_p[k] = -1.0  # a delta light: no MIS
                    elif kl == DIRECTIONAL:
                        for c in range(3):
                            Wi[c, k], Lw[c, k] = lvec[lt, c], lpow[lt, c]
                        tfar[k] = 1e30
                        light_p[k] = -1.0
                    elif kl == AREA:
                        a_lo, a_hi = first[lt], first[lt + 1]
                        fa = _search(cdfs, a_lo, a_hi, min(np.float64(u0), cdfs[a_hi - 1] * (1 - 1e-12)))
                        rr = math.sqrt(np.float64(u1))
                        b0, b1, b2 = 1 - rr, rr * (1 - np.float64(u2)), rr * np.float64(u2)
                        y0 = np.float32(b0 * tris[fa, 0, 0] + b1 * tris[fa, 1, 0] + b2 * tris[fa, 2, 0])
                        y1 = np.float32(b0 * tris[fa, 0, 1] + b1 * tris[fa, 1, 1] + b2 * tris[fa, 2, 1])
                        y2 = np.float32(b0 * tris[fa, 0, 2] + b1 * tris[fa, 1, 2] + b2 * tris[fa, 2, 2])
                        w0, w1, w2 = y0 - X[0, k], y1 - X[1, k], y2 - X[2, k]
                        dist = max(math.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-12)
                        Wi[0, k], Wi[1, k], Wi[2, k] = w0 / dist, w1 / dist, w2 / dist
                        cos_y = -(lnormals[fa, 0] * Wi[0, k] + lnormals[fa, 1] * Wi[1, k] + lnormals[fa, 2] * Wi[2, k])
                        if not cos_y > 0:
                            continue
                        light_p[k] = dist * dist / (areas[lt] * max(cos_y, 1e-12))
                        for c in range(3):
                            Lw[c, k] = lpow[lt, c]
                        tfar[k] = dist - 2 * eps
                    else:
                        w0, w1, w2, p = _sky_sample(kl, sky, sky_cdf, sky_density, sky_cos, u0, u1, u2)
                        if not p > 0:
                            continue
                        Wi[0, k], Wi[1, k], Wi[2, k] = w0, w1, w2
                        e0, e1, e2 = _sky_eval(kl, lpow[lt], sky, w0, w1, w2)
                        Lw[0, k], Lw[1, k], Lw[2, k] = e0, e1, e2
                        light_p[k] = p
                        tfar[k] = 1e30
                    if not front[k] or Ns[0, k] * Wi[0, k] + Ns[1, k] * Wi[1, k] + Ns[2, k] * Wi[2, k] < -EDGE_ON:
                        continue  # below the shading horizon (or the dark side of a one-sided face): f = 0
                    cast[k] = True  # from x itself, past x's own planes (`args`), or lifted (shadow_lift)
                    up = shadow_lift(G[0, k], G[1, k], G[2, k], Ns[0, k], Ns[1, k], Ns[2, k], Wi[0, k], Wi[1, k],
                                     Wi[2, k], eps)
                    for c in range(3):
                        Org[c, k] = X[c, k] + G[c, k] * up
                if _query(occluded, shading_handle, packet_b, packet_at, valid_b, valid_at, args_at, Org, Wi, tfar,
                          cast, m):
                    for k in range(m):
                        if cast[k] and packet[128 + k] >= 0:  # not occluded
                            j = obj_of[k]
                            f0, f1, f2 = _f(kind[j], base[j], rough[j], metal[j], spec[j], Ns[0, k], Ns[1, k],
                                            Ns[2, k], Wi[0, k], Wi[1, k], Wi[2, k], -D[0, k], -D[1, k], -D[2, k])
                            scale = 1.0
                            if light_p[k] > 0:
                                pb = _bsdf_pdf(kind[j], base[j], rough[j], metal[j], spec[j], Ns[0, k], Ns[1, k],
                                               Ns[2, k], Wi[0, k], Wi[1, k], Wi[2, k], -D[0, k], -D[1, k], -D[2, k])
                                scale = _power(light_p[k], pb) / light_p[k]
                            acc[0, k] += beta[0, k] * f0 * Lw[0, k] * scale
                            acc[1, k] += beta[1, k] * f1 * Lw[1, k] * scale
                            acc[2, k] += beta[2, k] * f2 * Lw[2, k] * scale
            for k in range(m):  # the next direction, the throughput, Russian roulette
                if not alive[k]:
                    continue
                j = obj_of[k]
                cj = counter[start + k]
                o0, o1, o2 = -D[0, k], -D[1, k], -D[2, k]
                u_lobe, u1, u2 = (uniform_scalar(key, cj, dims[step, 0]), uniform_scalar(key, cj, dims[step, 1]),
                                  uniform_scalar(key, cj, dims[step, 2]))
                w0, w1, w2, p = _bsdf_sample(kind[j], base[j], rough[j], metal[j], spec[j], Ns[0, k], Ns[1, k],
                                             Ns[2, k], o0, o1, o2, u_lobe, u1, u2)
                f0, f1, f2 = _f(kind[j], base[j], rough[j], metal[j], spec[j], Ns[0, k], Ns[1, k], Ns[2, k],
                                w0, w1, w2, o0, o1, o2)
                ip = 1.0 / max(p, 1e-30)
                b0, b1, b2 = beta[0, k] * f0 * ip, beta[1, k] * f1 * ip, beta[2, k] * f2 * ip
                bmax = max(b0, b1, b2)
                go = front[k] and p > 0 and G[0, k] * w0 + G[1, k] * w1 + G[2, k] * w2 > 0 and bmax > 0
                if step + 1 >= rr_depth:
                    q = min(bmax, RR_MAX_SURVIVAL)
                    go = go and uniform_scalar(key, cj, dims[step, 3]) < q
                    iq = 1.0 / max(q, 1e-30)
                    b0, b1, b2 = b0 * iq, b1 * iq, b2 * iq
                alive[k] = go
                if go:
                    beta[0, k], beta[1, k], beta[2, k] = b0, b1, b2
                    for c in range(3):
                        O[c, k] = X[c, k] + G[c, k] * eps
                    D[0, k], D[1, k], D[2, k] = w0, w1, w2
                    p_prev[k] = p
        for k in range(m):
            for c in range(3):
                L[start + k, c] = acc[c, k]
