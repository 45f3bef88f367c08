"""Embree 4 ray queries in packets of 16 rays (rtcIntersect16, rtcOccluded16).

The library is the one the embreex wheel ships; scenes are built through Embree's C API (ctypes), and compiled
loops fill the packets, call the two queries by address and read the answers, over the cores
(parallel.map_rows; the loops release the GIL). Consecutive rays of a batch (the samples of one pixel, the
shadow rays of neighbouring samples) go into one packet, so Embree traverses the BVH once for all 16 where they
agree: about 3x the rays per second of one query per ray. Scenes are built in Embree's robust mode: edge sampling
aims rays exactly at mesh edges, and the packet kernels' faster arithmetic lets such rays pass between the two
faces of an edge (tests/test_accel.py).

A packet (RTCRay16 / RTCRayHit16, structure of arrays, 64-byte aligned) as float32 words:
org_x 0, org_y 16, org_z 32, tnear 48, dir_x 64, dir_y 80, dir_z 96, time 112, tfar 128, mask 144, id 160,
flags 176; the hit: Ng 192 .. 239, u 240, v 256, primID 272, geomID 288, instID 304. A miss leaves geomID at
RTC_INVALID_GEOMETRY_ID; an occluded ray has tfar set to -inf.

Shadow rays start on the surface they leave, with no offset: `occlusion_args(start_eps)` passes Embree a filter
(`_leaving_filter`) that ignores every face whose plane passes within start_eps of the ray's origin. A ray crosses
a plane once, so such a face is met at the origin itself: the face the ray leaves, its coplanar twins and the
faces of its edge. A normal offset instead starts the ray inside any part that touches or crosses the surface
within the offset, and such rays falsely see that part (issue 12).
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os

import numpy as np
import torch

from ..jit import as_f32, borrowed, compiled, njit
from ..parallel import map_rows

INVALID_ID = 0xFFFFFFFF
_GEOMETRY_TRIANGLE, _BUFFER_INDEX, _BUFFER_VERTEX = 0, 0, 1
_FORMAT_UINT3, _FORMAT_FLOAT3 = 0x5003, 0x9003
_SCENE_ROBUST = 4  # RTC_SCENE_FLAG_ROBUST
_SCENE_ARGUMENT_FILTER = 8  # RTC_SCENE_FLAG_FILTER_FUNCTION_IN_ARGUMENTS: a query's own filter runs on every face
_PACKET_WORDS = 512  # RTCRayHit16 is 320 words; room for optional hit fields of other builds, and alignment


def _library_path() -> str:
    """The libembree4 that embreex loads: the one mapped into this process, else the wheel's own copy."""
    import embreex
    import embreex.rtcore_scene  # noqa: F401 - maps the library into the process

    if os.path.exists("/proc/self/maps"):
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line.split()[-1]
                if "libembree4" in os.path.basename(path):
                    return path
    here = os.path.dirname(embreex.__file__)
    for pattern in ("../embreex.libs/libembree4*", ".dylibs/libembree4*", "../embreex.libs/embree4*.dll",
                    "libembree4*", "embree4*.dll"):
        found = sorted(glob.glob(os.path.join(here, pattern)))
        if found:
            return found[0]
    raise RuntimeError("embreex is installed but its libembree4 library was not found")


@functools.lru_cache(maxsize=1)
def _embree():
    """(the library with its C signatures, one device, address of rtcIntersect16, address of rtcOccluded16)."""
    lib = ctypes.CDLL(_library_path())
    P = ctypes.c_void_p
    signatures = {
        "rtcNewDevice": (P, [ctypes.c_char_p]), "rtcNewScene": (P, [P]), "rtcNewGeometry": (P, [P, ctypes.c_int]),
        "rtcSetSharedGeometryBuffer": (None, [P, ctypes.c_int, ctypes.c_uint, ctypes.c_int, P, ctypes.c_size_t,
                                              ctypes.c_size_t, ctypes.c_size_t]),
        "rtcCommitGeometry": (None, [P]), "rtcAttachGeometry": (ctypes.c_uint, [P, P]),
        "rtcReleaseGeometry": (None, [P]), "rtcCommitScene": (None, [P]), "rtcReleaseScene": (None, [P]),
        "rtcGetDeviceError": (ctypes.c_int, [P]), "rtcSetSceneFlags": (None, [P, ctypes.c_int]),
    }
    for name, (res, args) in signatures.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    device = lib.rtcNewDevice(None)
    if not device:
        raise RuntimeError("Embree: rtcNewDevice failed")
    intersect16, occluded16 = (ctypes.cast(getattr(lib, name), P).value for name in ("rtcIntersect16", "rtcOccluded16"))
    return lib, device, intersect16, occluded16


class EmbreeAccel:
    """Embree BVH over one triangle mesh (vertices [V, 3], faces [F, 3]) in its own frame. `handle` is its
    RTCScene, `intersect16` / `occluded16` the addresses of the packet queries, for compiled loops elsewhere
    (render/compiled/fused.py) that cast their own packets with `new_packet` and `call_packet`. `shading_handle`: a
    second RTCScene over the same buffers without the robust mode, built on first use, for the shading's shadow rays
    (random directions, never aimed at an edge: over 4 M of them on the benchmark scenes not one answer differs)
    at about a quarter less time per query."""

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor):
        lib, device, self.intersect16, self.occluded16 = _embree()
        self._lib, self._device = lib, device
        V = vertices.detach().cpu().to(torch.float32).numpy()
        # shared buffers stay owned here; one spare vertex: Embree reads the last one with a 16-byte load
        self._V = np.zeros((V.shape[0] + 1, 3), np.float32)
        self._V[:-1] = V
        self._F = np.ascontiguousarray(faces.detach().cpu().numpy(), dtype=np.uint32)
        self.handle = self._scene(_SCENE_ROBUST | _SCENE_ARGUMENT_FILTER)
        self._shading_handle = None

    @property
    def shading_handle(self) -> int:
        if self._shading_handle is None:
            self._shading_handle = self._scene(_SCENE_ARGUMENT_FILTER)
        return self._shading_handle

    def _scene(self, flags: int) -> int:
        """A committed RTCScene over the shared buffers with the scene flags `flags`."""
        lib, device = self._lib, self._device
        handle = lib.rtcNewScene(device)
        lib.rtcSetSceneFlags(handle, flags)
        geometry = lib.rtcNewGeometry(device, _GEOMETRY_TRIANGLE)
        lib.rtcSetSharedGeometryBuffer(geometry, _BUFFER_VERTEX, 0, _FORMAT_FLOAT3, self._V.ctypes.data, 0, 12,
                                       self._V.shape[0] - 1)
        lib.rtcSetSharedGeometryBuffer(geometry, _BUFFER_INDEX, 0, _FORMAT_UINT3, self._F.ctypes.data, 0, 12,
                                       self._F.shape[0])
        lib.rtcCommitGeometry(geometry)
        lib.rtcAttachGeometry(handle, geometry)
        lib.rtcReleaseGeometry(geometry)
        lib.rtcCommitScene(handle)
        error = lib.rtcGetDeviceError(device)
        if error:
            raise RuntimeError(f"Embree: building the BVH of {self._F.shape[0]} triangles failed (error {error})")
        return handle

    def __del__(self):
        for name in ("handle", "_shading_handle"):
            if getattr(self, name, None):
                self._lib.rtcReleaseScene(getattr(self, name))
                setattr(self, name, None)

    def _inputs(self, o, d, s_max):
        on, dn = as_f32(o.cpu()), as_f32(d.cpu())
        sm = np.full(on.shape[0], np.inf, np.float32) if s_max is None else as_f32(
            torch.as_tensor(s_max).cpu()).reshape(-1)
        return on, dn, np.broadcast_to(sm, (on.shape[0],))

    def intersect(self, o, d, s_max=None, barycentrics=False):
        on, dn, sm = self._inputs(o, d, s_max)
        n = on.shape[0]
        s, prim, b12 = np.empty(n, np.float32), np.empty(n, np.int64), np.empty((n, 2), np.float32)
        none = np.empty(0, np.bool_)
        map_rows(lambda r: _query16(self.intersect16, self.handle, on[r], dn[r], sm[r], True, s[r], prim[r], b12[r],
                                    none), n)
        out = torch.from_numpy(s).to(o.device), torch.from_numpy(prim).to(o.device)
        return (*out, torch.from_numpy(b12).to(o.device)) if barycentrics else out

    def occluded(self, o, d, s_max=None, start_eps=0.0):
        on, dn, sm = self._inputs(o, d, s_max)
        hit = np.empty(on.shape[0], np.bool_)
        s, prim, b12 = np.empty(0, np.float32), np.empty(0, np.int64), np.empty((0, 2), np.float32)
        args = occlusion_args(start_eps)
        map_rows(lambda r: _query16(self.occluded16, self.handle, on[r], dn[r], sm[r], False, s, prim, b12, hit[r],
                                    args), on.shape[0])
        return torch.from_numpy(hit).to(o.device)


def occlusion_args(start_eps: float) -> np.ndarray:
    """The RTCOccludedArguments of a shadow-ray query (uint64 [24]; its address is the query's last argument).
    With start_eps > 0 the filter `_leaving_filter` ignores the faces whose plane passes within start_eps (m, the
    scene's units) of a ray's origin; with 0 there is no filter (Embree's defaults). Words 0-4: the arguments
    (flags: incoherent, and with the filter, invoke it on every geometry; every feature; the context; the filter;
    no user-geometry callback; no curve width); 8-15: the ray query context (no instances: zeros); word 16:
    start_eps (float64) where the filter reads it, 64 bytes after the context, past every build's instance
    stacks."""
    args = np.zeros(24, np.uint64)
    args[0] = np.uint64(0xFFFFFFFF) << np.uint64(32)  # flags = RTC_RAY_QUERY_FLAG_INCOHERENT, feature_mask = all
    if start_eps > 0 and _leaving_filter is not None:
        args[0] |= np.uint64(2)  # RTC_RAY_QUERY_FLAG_INVOKE_ARGUMENT_FILTER: on every geometry
        args[1] = args.ctypes.data + 64
        args[2] = _leaving_filter.address
        args.view(np.float64)[16] = start_eps
    return args


def available() -> bool:
    """Whether this backend can run: numba (the packet loops) imports, and embreex with the libembree4 it ships
    loads (elsewhere the renderer falls back to the torch backend instead of failing)."""
    if njit is None:
        return False
    try:
        _embree()
    except (ImportError, OSError, RuntimeError, AttributeError):
        return False
    return True


if njit is not None:
    from llvmlite import ir as llvm_ir
    from numba import carray, cfunc
    from numba.core import types
    from numba.extending import intrinsic

    @intrinsic
    def call_packet(typingctx, fn, valid, scene, packet, args):
        """Call the C function at address fn with (valid, scene, packet, args): all five are addresses (args 0:
        the query's defaults)."""
        def codegen(context, builder, signature, params):
            i64 = llvm_ir.IntType(64)
            fnty = llvm_ir.FunctionType(llvm_ir.VoidType(), [i64] * 4)
            builder.call(builder.inttoptr(params[0], fnty.as_pointer()), list(params[1:]))
            return context.get_dummy_value()

        return types.void(fn, valid, scene, packet, args), codegen

    def _pointer(kind):
        @intrinsic
        def at(typingctx, address):
            """The int64 address as a pointer to `kind`, for carray."""
            def codegen(context, builder, signature, params):
                return builder.inttoptr(params[0], context.get_value_type(signature.return_type))

            return types.CPointer(kind)(types.int64), codegen
        return at

    _f32_at, _f64_at, _i32_at = _pointer(types.float32), _pointer(types.float64), _pointer(types.int32)

    @cfunc(types.void(types.CPointer(types.int64)), cache=True, error_model="numpy")
    def _leaving_filter(fargs):  # pragma: no cover - compiled, called by Embree
        """RTCFilterFunctionN: reject the hits whose face's plane passes within start_eps of the ray's origin,
        |t (d . N_g)| <= start_eps |N_g| (t the hit's distance, in the ray's tfar; N_g the unnormalised face
        normal). The arguments (RTCFilterFunctionNArguments): valid, user pointer, context, ray, hit, N; the rays
        and hits N-wide structures of arrays."""
        a = carray(fargs, 6)
        n = a[5] & 0xFFFFFFFF
        valid, ray, hit = carray(_i32_at(a[0]), n), carray(_f32_at(a[3]), 12 * n), carray(_f32_at(a[4]), 3 * n)
        start_eps = carray(_f64_at(a[2] + 64), 1)[0]
        for i in range(n):
            if valid[i] != 0:
                g0, g1, g2 = hit[i], hit[n + i], hit[2 * n + i]
                along = ray[8 * n + i] * (ray[4 * n + i] * g0 + ray[5 * n + i] * g1 + ray[6 * n + i] * g2)
                if abs(along) <= start_eps * np.sqrt(g0 * g0 + g1 * g1 + g2 * g2):
                    valid[i] = 0
else:  # pragma: no cover - numba is a dependency
    call_packet = _leaving_filter = None


@compiled
def new_packet():  # pragma: no cover - compiled
    """A 64-byte aligned float32 packet buffer, its uint32 view, and the int32 valid mask of 16 lanes. The ray
    fields the queries only read and every caller leaves alone are set here, once: tnear = time = 0, all mask
    bits, id = flags = 0; a caller fills org, dir, tfar and the valid mask per packet."""
    buf = np.empty(_PACKET_WORDS + 16, np.float32)
    shift = ((64 - buf.ctypes.data % 64) % 64) // 4
    packet = buf[shift:shift + _PACKET_WORDS]
    words = packet.view(np.uint32)
    for k in range(16):
        packet[48 + k], packet[112 + k] = 0.0, 0.0
        words[144 + k], words[160 + k], words[176 + k] = 0xFFFFFFFF, 0, 0
    return packet, words, np.zeros(16, np.int32)


@compiled
def _fill(packet, words, valid, o, d, s_max, start, m):  # pragma: no cover - compiled
    for k in range(16):
        if k < m:
            i = start + k
            packet[k], packet[16 + k], packet[32 + k] = o[i, 0], o[i, 1], o[i, 2]
            packet[64 + k], packet[80 + k], packet[96 + k] = d[i, 0], d[i, 1], d[i, 2]
            packet[128 + k] = s_max[i]
            words[288 + k], words[304 + k] = INVALID_ID, INVALID_ID  # geomID, instID: no hit yet
            valid[k] = -1
        else:
            valid[k] = 0


@compiled
def _query16(fn, scene, o, d, s_max, nearest, s, prim, b12, hit, args=None):  # pragma: no cover - compiled
    """The rays 16 at a time through the query at address fn: with `nearest` (rtcIntersect16) the hits into s,
    prim, b12, else (rtcOccluded16, with the arguments `occlusion_args`) whether anything is hit into `hit`."""
    packet, words, valid = new_packet()
    packet_at, valid_at = packet.ctypes.data, valid.ctypes.data  # addresses for the queries, taken once
    args_at = np.int64(0) if args is None else np.int64(args.ctypes.data)
    # _fill's arrays as borrowed views (no reference counting per packet)
    packet_b, words_b, valid_b, o_b, d_b, s_max_b = (borrowed(packet), borrowed(words), borrowed(valid), borrowed(o),
                                                     borrowed(d), borrowed(s_max))
    for start in range(0, o.shape[0], 16):
        m = min(16, o.shape[0] - start)
        _fill(packet_b, words_b, valid_b, o_b, d_b, s_max_b, start, m)
        call_packet(fn, valid_at, scene, packet_at, args_at)
        for k in range(m):
            if not nearest:
                hit[start + k] = packet[128 + k] < 0
                continue
            found = words[288 + k] != INVALID_ID
            s[start + k] = packet[128 + k] if found else np.inf
            prim[start + k] = words[272 + k] if found else -1
            b12[start + k, 0], b12[start + k, 1] = packet[240 + k], packet[256 + k]
