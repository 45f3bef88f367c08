"""`ir.render`: the entry point. Forward renders chunk by chunk without an autograd graph; backward replays
the same samples (same counters, same visibility bits) chunk by chunk with autograd on, then adds the
boundary terms: bounded memory, in the spirit of path replay backpropagation."""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from ..parallel import torch_serial
from ..scene.checks import check_render_memory
from ..scene.light import AreaLight
from ..scene.scene import Scene
from . import boundary as boundary_terms
from .compiled import grouping, path_fused, raster
from .compiled.fused import shade_fused, supported
from .integrators.direct import background, shade
from .integrators.path import Adjoint, PathSettings, trace_paths
from .interaction import surface
from .sampling import pixel_points
from .world import World, build_world, camera_rays, project, trace

AOVS = ("depth", "mask", "normal", "albedo", "triangle_id")
INTEGRATORS = ("direct", "path")
REPLAY_SHARE = 4  # the path replay works on a quarter of a forward chunk at a time (replay_paths)
# light parameters that scale a light without moving anything it lights or shadows (no boundary term)
INTENSITY_PARAMETERS = ("intensity", "irradiance", "radiance")


class RenderOutput(dict):
    """The rendered image under "image" ([H, W, 3] or [B, H, W, 3], linear radiance) plus the requested AOVs:
    depth (camera z, metres; 0 where nothing is hit), mask (pixel coverage in [0, 1]), normal (world shading
    normal), albedo, triangle_id (int64 face index over all objects, -1 for background; first sample)."""

    @property
    def image(self) -> torch.Tensor:
        return self["image"]


@dataclass
class RenderJob:
    scene: Scene
    names: list[str]
    spp: int
    seed: int
    boundary: bool
    backend: str
    chunk: int
    aovs: tuple[str, ...]
    boundary_samples: int | None
    clean: bool = True  # render rigid objects' cleaned visible surfaces (scene/cleaning.py)
    integrator: str = "direct"
    path: PathSettings = field(default_factory=PathSettings)
    progress: bool = False  # a progress bar over the forward pass's chunks
    cache: list = field(default_factory=list)
    aov_out: dict = field(default_factory=dict)
    sample_memo: dict | None = None  # (i0, i1[, subset]) -> samples, kept while a caller replays the chunks many times

    def keep_samples(self) -> None:
        """Keep the samples drawn from now on for the replays to come (sample_memo), where they fit in 4 chunks."""
        camera = self.scene.cameras[0]
        if self.scene.batch_size * camera.height * camera.width * self.spp <= 4 * self.chunk:
            self.sample_memo = {}

    def world(self, P: dict[str, torch.Tensor]) -> World:
        return build_world(self.scene, P, self.backend, self.clean)

    def chunks(self, world: World, size: int | None = None):
        """Sample ranges [i0, i1) of `size` samples (default the job's chunk) over all views."""
        total, size = world.B * world.H * world.W * self.spp, size or self.chunk
        for i0 in range(0, total, size):
            yield i0, min(total, i0 + size)

    def samples(self, world: World, i0: int, i1: int):
        """Counters i (within the view), view b, flat pixel index (over all views) and image-plane points px [N, 2]
        of a chunk. Views of a batch share their random numbers: common random numbers across perturbed views."""
        if self.sample_memo is not None and (i0, i1) in self.sample_memo:
            return self.sample_memo[(i0, i1)]
        HW, spp = world.H * world.W, self.spp
        # the samples of whole pixels p0 .. p1 - 1 (over all views) on a [pixels, spp] grid, then cut to [i0, i1)
        p0, p1 = i0 // spp, -(-i1 // spp)
        pixels = torch.arange(p0, p1)
        b_pix = pixels // HW
        p_pix = pixels - b_pix * HW  # the pixel within its view: every view of a batch replays the same numbers
        cut = slice(i0 - p0 * spp, i1 - p0 * spp)
        px = pixel_points(self.seed, p_pix, world.W, spp)[cut]
        i = (p_pix[:, None] * spp + torch.arange(spp)[None]).reshape(-1)[cut]  # the counter within the view
        b = b_pix[:, None].expand(-1, spp).reshape(-1)[cut]
        pix = pixels[:, None].expand(-1, spp).reshape(-1)[cut]
        out = i, b, pix, px
        if self.sample_memo is not None:
            self.sample_memo[(i0, i1)] = out
        return out

    def replay_inputs(self, world: World, moved: tuple[int, ...] | None):
        """Per chunk of the forward pass: the counters, views, pixels, image points and replay record (i, b, pix,
        px, cached) of the samples whose camera ray hit one of the `moved` objects (all samples for None). When
        only those objects' parameters move, every other sample's integrand is constant (a change of its
        visibility is a boundary term), so an interior replay skips it. Kept in sample_memo when there is one."""
        memo = self.sample_memo
        for (i0, i1), cached in zip(self.chunks(world), self.cache):
            if memo is not None and (i0, i1, moved) in memo:
                yield memo[(i0, i1, moved)]
                continue
            i, b, pix, px = self.samples(world, i0, i1)
            if moved is not None:
                keep = torch.isin(cached[0], torch.tensor(moved, dtype=cached[0].dtype)).nonzero()[:, 0]
                i, b, pix, px = i[keep], b[keep], pix[keep], px[keep]
                cached = tuple(c[keep] for c in cached)
            if memo is not None:
                memo[(i0, i1, moved)] = i, b, pix, px, cached
            yield i, b, pix, px, cached

    def forward_samples(self, world: World, i0: int, i1: int, ids: bool = True):
        """`samples` of a forward pass's chunk and its camera rays (i, b, pix, px, o, d): in one compiled loop where
        raster.py applies (kept in sample_memo like `samples`), else `samples` and world.camera_rays. Without
        `ids` (a pass that keeps no samples and shades with the compiled loops alone) i, pix, px may be None."""
        if (not raster.available(world) or self.integrator == "path"
                or (self.sample_memo is not None and (i0, i1) in self.sample_memo)):
            i, b, pix, px = self.samples(world, i0, i1)
            return (i, b, pix, px, *camera_rays(world, b, px))
        i, b, pix, px, o, d = raster.camera_samples(world, self.seed, i0, i1, self.spp,
                                                    ids=ids or self.sample_memo is not None)
        if self.sample_memo is not None:
            self.sample_memo[(i0, i1)] = i, b, pix, px
        return i, b, pix, px, o, d

    def radiance(self, world: World, i, b, px, cached=None, first: int | None = None,
                 rays: tuple[torch.Tensor, torch.Tensor] | None = None):
        """Radiance [N, 3] of camera rays through image points px [N, 2] of views b; queries visibility unless
        `cached` (obj, prim, vis) is given. Random numbers: counters i under this job's seed. `first`: the chunk's
        first sample when px are the chunk's own samples, whose nearest hits raster.py then finds by binning.
        `rays`: the rays (o, d) through px, if known."""
        o, d = camera_rays(world, b, px) if rays is None else rays
        if self.integrator == "path":
            if not self.aovs and path_fused.supported(world, i):  # a forward pass: the compiled loop
                N = o.shape[0]
                record = (torch.full((N,), -1, dtype=torch.int8), torch.full((N,), -1, dtype=torch.int32),
                          torch.zeros(N, 0, dtype=torch.bool))
                return path_fused.trace_paths_fused(world, o, d, i, self.seed, self.path), record, {}
            return trace_paths(world, b, o, d, i, self.seed, self.path)
        hits = None
        if cached is None and first is not None and raster.available(world) and raster.pays(world, self.spp):
            hits = raster.primary_hits(world, first, self.spp, d)
        return self.radiance_from(world, i, b, o, d, self.seed, cached, surfaces=bool(self.aovs), hits=hits)

    def radiance_at(self, world: World, j: int, i, b, o, d, prim, dist, b12, seed: int, above) -> torch.Tensor:
        """Radiance [N, 3] towards the camera centres o [N, 3] from the points at distance dist [N] along d [N, 3],
        barycentrics b12 [N, 2] of triangles prim of object j, seen from the side `above` [N] bool of their
        shading normals (the two sides of a shading horizon): the direct estimate, or a path from there."""
        if self.integrator == "path":
            hits = (dist, torch.full_like(prim, j), prim, b12)
            return trace_paths(world, b, o, d, i, seed, self.path, first_hits=hits, above=above)[0]
        return shade(world, j, b, o, d, prim, i, seed, hit=(dist, b12), above=above)[0]

    def radiance_from(self, world: World, i, b, o, d, seed: int, cached=None, surfaces: bool = False,
                      fused: bool = True, hits: tuple[torch.Tensor, ...] | None = None):
        """Radiance [N, 3] arriving along rays (o, d) [N, 3] of views b (see `radiance`), the replay record
        (object, primitive, visibility bits) and the surface interactions by object (of every object shaded in
        torch, and with `surfaces` of all). A forward pass (no `cached`) shades what it can with the compiled
        loops of fused.py unless `fused` is False; a replay (`cached`) re-evaluates its hits attached to their
        triangles (the material form). `hits`: the rays' nearest hits (s, obj, prim, b12) if known. A path-traced
        job traces paths from the rays instead (render/integrators/path.py; no record, the camera-hit surfaces)."""
        if self.integrator == "path":
            return trace_paths(world, b, o, d, i, seed, self.path, first_hits=hits)
        if cached is None:  # a forward pass: shade the query's own hits (the replays re-evaluate them)
            s, obj, prim, b12 = trace(world, b, o, d, barycentrics=True) if hits is None else hits
        else:
            obj, prim = cached[0].to(torch.int64), cached[1].to(torch.int64)
        groups = None
        if cached is None and world.environment() is None and raster.available(world):  # compiled bookkeeping
            L, vis = torch.empty(d.shape[0], 3), torch.empty(d.shape[0], len(world.lights), dtype=torch.bool)
            groups = grouping.by_object(obj, len(world.objects), L, vis)
        else:
            L = (torch.where((obj < 0)[:, None], background(world, d), torch.zeros_like(d))
                 if world.environment() is not None else torch.zeros_like(d))
            vis = torch.zeros(d.shape[0], len(world.lights), dtype=torch.bool)
        interactions = {}
        for j in range(len(world.objects)):
            idx = (obj == j).nonzero()[:, 0] if groups is None else groups[j]
            if idx.numel() == 0:
                continue
            if cached is None and fused and supported(world, j):
                shade_fused(world, j, idx, b, o, d, prim, s, b12, out=(L, vis))  # written into L, vis in place
                if surfaces:
                    interactions[j] = (idx, surface(world, j, b[idx], o[idx], d[idx], prim[idx],
                                                    (s[idx], b12[idx])))
            else:
                Lj, vj, S = shade(world, j, b[idx], o[idx], d[idx], prim[idx], i[idx], seed,
                                  None if cached is None else cached[2][idx],
                                  (s[idx], b12[idx]) if cached is None else None, attached=cached is not None)
                interactions[j] = (idx, S)
                L = L.index_copy(0, idx, Lj.to(L.dtype))
                vis[idx] = vj
        return L, (obj.to(torch.int8), prim.to(torch.int32), vis), interactions


def moves_visibility(name: str) -> bool:
    """Whether the scene parameter `name` can move the image's visibility curves (geometry, poses, cameras, light
    positions and directions), i.e. has a boundary term; material values and light intensities have none."""
    kind, _, key = (name.split(".") + ["", ""])[:3]
    return not (kind == "objects" and key == "material" or kind == "lights" and key in INTENSITY_PARAMETERS)


def moved_objects(names) -> tuple[int, ...] | None:
    """The objects whose own integrand depends on the parameters `names` (None: any, when a camera or a light is
    among them); the other objects' samples change only through visibility, which the boundary terms carry."""
    if any(not name.startswith("objects.") for name in names):
        return None
    return tuple(sorted({int(name.split(".")[1]) for name in names}))


def _aov_accumulate(job: RenderJob, world: World, acc: dict, pix, obj, prim, surfaces, i):
    HW = world.B * world.H * world.W
    if not acc:
        # depth is the mean over the samples that hit: its normaliser (the coverage) is kept even if not asked for
        for k in set(job.aovs) | ({"mask"} if "depth" in job.aovs else set()):
            width = {"depth": 1, "mask": 1, "normal": 3, "albedo": 3, "triangle_id": 1}[k]
            acc[k] = torch.full((HW, width), -1, dtype=torch.int64) if k == "triangle_id" else torch.zeros(HW, width)
    hit = (obj >= 0).to(torch.float32)[:, None]
    if "mask" in acc:
        acc["mask"].index_add_(0, pix, hit / job.spp)
    offsets = [0]
    for ow in world.objects:
        offsets.append(offsets[-1] + ow.faces.shape[0])
    for j, (idx, S) in surfaces.items():
        p = pix[idx]
        if "depth" in acc:
            _, z = project(world, p // (world.H * world.W), S.x.detach())
            acc["depth"].index_add_(0, p, z[:, None] / job.spp)
        if "normal" in acc:
            acc["normal"].index_add_(0, p, S.ns.detach() / job.spp)
        if "albedo" in acc:
            a = world.objects[j].source.material.albedo_at(S.uv, idx.shape[0], world.material_params[j])
            acc["albedo"].index_add_(0, p, a.detach() / job.spp)
        if "triangle_id" in acc:
            first = (i[idx] % job.spp) == 0
            acc["triangle_id"][p[first], 0] = prim[idx][first].to(torch.int64) + offsets[j]


def forward_pass(job: RenderJob, P: dict[str, torch.Tensor]) -> torch.Tensor:
    """The image [B, H, W, 3] without an autograd graph; fills job.cache (the replay record) and job.aov_out."""
    world = job.world(P)
    img = torch.zeros(world.B * world.H * world.W, 3)
    acc: dict = {}
    job.cache = []
    serial = (job.integrator == "direct" and raster.available(world) and world.environment() is None
              and not job.aovs and all(supported(world, j) for j in range(len(world.objects))))  # compiled: torch idle
    chunks = list(job.chunks(world))
    with torch.no_grad(), (torch_serial() if serial else nullcontext()):
        for i0, i1 in tqdm(chunks, desc=f"render ({job.integrator})", unit="chunk",
                           disable=None if job.progress else True, leave=False):  # None: on a terminal only
            i, b, pix, px, o, d = job.forward_samples(world, i0, i1, ids=not serial)
            L, cached, surfaces = job.radiance(world, i, b, px, first=i0, rays=(o, d))
            if i0 % job.spp == 0 and (i1 - i0) % job.spp == 0:  # whole pixels, in order: sum each one's samples
                if raster.available(world) and L.dtype == torch.float32:
                    grouping.add_pixel_means(img[i0 // job.spp:i1 // job.spp], L, job.spp)
                else:
                    img[i0 // job.spp:i1 // job.spp] += L.view(-1, job.spp, 3).sum(1) / job.spp
            else:
                pix = torch.arange(i0, i1) // job.spp if pix is None else pix
                img.index_add_(0, pix, L / job.spp)
            job.cache.append(cached)
            if job.aovs:
                _aov_accumulate(job, world, acc, pix, cached[0].to(torch.int64), cached[1], surfaces, i)
    shape = (world.B, world.H, world.W)
    for k in job.aovs:
        v = acc[k]
        if k == "depth":
            v = torch.where(acc["mask"] > 0, v / acc["mask"].clamp_min(1e-12), v)
        job.aov_out[k] = v.reshape(*shape, v.shape[-1])
    return img.reshape(*shape, 3)


@dataclass(frozen=True)
class ForwardRecord:
    """A finished forward pass that a derivative pass of the same scene can replay instead of rendering again:
    the image [B, H, W, 3], the replay record per chunk (object, primitive, visibility bits of every sample)
    and the sampling it was made with."""

    image: torch.Tensor
    cache: list
    spp: int
    seed: int
    chunk: int

    @property
    def samples(self) -> int:
        """Camera samples of the pass, B H W spp."""
        B, H, W, _ = self.image.shape
        return B * H * W * self.spp


def forward_record(scene: Scene, spp: int = 16, seed: int = 0, backend: str = "auto",
                   chunk_size: int = 1 << 20) -> ForwardRecord:
    """Render `scene` without an autograd graph (the same image as ir.render(scene, spp=spp, seed=seed), with a
    leading view dim [B, H, W, 3] always) and keep what `render_derivatives(..., forward=...)` replays."""
    job = make_job(scene, "direct", spp, seed, (), False, backend, chunk_size, None)
    image = forward_pass(job, {k: v.detach() for k, v in scene.parameters().items()})
    return ForwardRecord(image, job.cache, spp, seed, job.chunk)


def replay_paths(job: RenderJob, world: World, g: torch.Tensor, accumulate, attached: bool = True) -> None:
    """Path Replay Backpropagation of a path-traced render (render/integrators/path.py), chunk by chunk: the paths'
    radiance estimates L (a pass without a graph), then the replay of the same paths, with the forward pass's random
    numbers, that backpropagates each step. g [B H W, 3]: the image's gradient. `attached`: re-evaluate the
    vertices in the material form (needed where geometry, poses or the camera require gradients; for material and
    light values alone the hits as found give the same gradient, faster). A replayed step keeps its autograd
    graph, several times a forward pass's state per path, so the replay takes 1 / REPLAY_SHARE of a chunk at a
    time (Cornell box, 1 M paths: 214 MiB at depth 4 instead of 659 MiB, the gradient about 9 % slower;
    docs/benchmarks.md)."""
    for i0, i1 in job.chunks(world, max(1024, job.chunk // REPLAY_SHARE)):
        i, b, pix, px = job.samples(world, i0, i1)
        o, d = camera_rays(world, b, px)
        with torch.no_grad():  # the compiled loop where it applies: the same paths as the replay's, to rounding
            L = (path_fused.trace_paths_fused(world, o, d, i, job.seed, job.path) if path_fused.supported(world, i)
                 else trace_paths(world, b, o, d, i, job.seed, job.path)[0])
        trace_paths(world, b, o, d, i, job.seed, job.path,
                    Adjoint(L, g[pix] / job.spp, accumulate, contours=attached and job.boundary), attached=attached)


class _Render(torch.autograd.Function):
    @staticmethod
    def forward(ctx, job: RenderJob, *tensors):
        img = forward_pass(job, dict(zip(job.names, tensors)))
        ctx.job = job
        ctx.save_for_backward(*tensors)
        return img

    @staticmethod
    def backward(ctx, grad_img):
        job: RenderJob = ctx.job
        tensors = ctx.saved_tensors
        needs = ctx.needs_input_grad[1:]
        if not any(needs):
            return (None,) * (len(tensors) + 1)
        with torch.enable_grad():
            leaves = [t.detach().requires_grad_(n) if t.is_floating_point() else t for t, n in zip(tensors, needs)]
            targets = [leaf for leaf, n in zip(leaves, needs) if n]
            grads = [torch.zeros_like(t) for t in targets]
            world = job.world(dict(zip(job.names, leaves)))
            g = grad_img.reshape(-1, 3)

            def accumulate(loss):
                if loss.requires_grad:
                    gs = torch.autograd.grad(loss, targets, retain_graph=True, allow_unused=True)
                    for k, gk in enumerate(gs):
                        if gk is not None:
                            grads[k] += gk

            visibility = any(moves_visibility(n) for n, need in zip(job.names, needs) if need)
            if job.integrator == "path":
                replay_paths(job, world, g, accumulate, attached=visibility)
            else:
                moved = moved_objects([n for n, need in zip(job.names, needs) if need])
                for i, b, pix, px, cached in job.replay_inputs(world, moved):
                    L, _, _ = job.radiance(world, i, b, px, cached)
                    accumulate((L * g[pix]).sum() / job.spp)
            if job.boundary and visibility:
                accumulate(boundary_terms.boundary_loss(world, job, grad_img))
        out, k = [], 0
        for n in needs:
            out.append(grads[k] if n else None)
            k += int(n)
        return (None, *out)


def make_job(scene: Scene, integrator: str, spp: int, seed: int, aovs: tuple[str, ...], boundary: bool,
             backend: str, chunk_size: int, boundary_samples: int | None, clean: bool = True,
             path: PathSettings | None = None) -> RenderJob:
    """Validate the arguments of a render and bundle them."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected an ir.Scene, got {type(scene).__name__}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator: expected one of {INTEGRATORS}, got {integrator!r}")
    if not isinstance(spp, int) or isinstance(spp, bool) or spp < 1:
        raise ValueError(f"spp: expected a positive integer, got {spp!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    if aovs is None:
        aovs = ()
    aovs = (aovs,) if isinstance(aovs, str) else tuple(aovs)
    bad = [a for a in aovs if a not in AOVS]
    if bad:
        raise ValueError(f"aovs: unknown {bad}; expected any of {AOVS}")
    if boundary_samples is not None and (not isinstance(boundary_samples, int) or boundary_samples < 0):
        raise ValueError(f"boundary_samples: expected a non-negative integer, got {boundary_samples!r}")
    if chunk_size < 1024:
        raise ValueError(f"chunk_size: expected at least 1024 samples, got {chunk_size}")
    path = PathSettings() if path is None else path
    for name, value in (("max_depth", path.max_depth), ("rr_depth", path.rr_depth)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name}: expected a positive integer (segments, the camera ray included), got {value!r}")
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in scene.parameters().values())
    if grad:
        for i, light in enumerate(scene.lights):
            moving = [n for n, t in light.parameters().items()
                      if t.requires_grad and moves_visibility(f"lights.{i}.{n}")]
            if isinstance(light, AreaLight) and moving:
                raise ValueError(f"lights.{i}.{moving[0]}: an area light's own motion has no boundary term yet (its "
                                 "soft shadows' term holds the light still); its radiance, and the geometry, poses "
                                 "and cameras of the scene around it, are differentiated")
    check_render_memory(scene, spp, aovs, grad=grad, chunk=chunk_size)
    return RenderJob(scene, list(scene.parameters()), spp, seed, bool(boundary), backend, int(chunk_size), aovs,
                     boundary_samples, bool(clean), integrator, path)


def render(scene: Scene, integrator: str = "direct", spp: int = 16, seed: int = 0, aovs: tuple[str, ...] = (),
           boundary: bool = True, backend: str = "auto", chunk_size: int = 1 << 20,
           boundary_samples: int | None = None, clean: bool = True, max_depth: int = 6,
           rr_depth: int = 5, progress: bool = False) -> torch.Tensor | RenderOutput:
    """Render `scene` -> linear RGB [H, W, 3] ([B, H, W, 3] for a multi-view or batched-pose scene).

    Differentiable in every tensor of scene.parameters() that requires grad: the interior term by autodiff of
    the re-evaluated hits, attached to their triangles (the material form, render/interaction.py), the boundary
    term (occluding contours, shadow edges, pixel borders) by edge sampling when `boundary` (dR/dtheta =
    int df/dtheta + int_dOmega (f- - f+) V, DESIGN). Box pixel filter, `spp` samples
    per pixel from counter-based random numbers keyed by `seed`. `boundary_samples`: edge samples per view and
    estimator (default: 4 spp (H + W), and at least 8 per pixel of the candidate edges' projected length, for
    shadows of the light's silhouette edges as the camera sees them: a spacecraft of many parts has tens of
    thousands of pixels of candidate edges, and at that density the stratified samples come a few per edge,
    which is what keeps the estimate's variance low). With `aovs`
    (any of depth, mask, normal, albedo, triangle_id) returns
    a RenderOutput dict with "image" and one [.., H, W, C] tensor per AOV. `clean`: render each rigid object's
    visible surface, resolved once per mesh (scene/cleaning.py: repeated faces dropped, touching and crossing
    closed parts united), so that its edges are the image's real silhouettes and creases; False renders the
    meshes as given.

    integrator: "direct" (one bounce: the lights and the sky at the camera rays' hits) or "path" (path tracing
    with next-event estimation and MIS, render/integrators/path.py; `max_depth` segments at most, camera ray
    included, as Mitsuba counts them; Russian roulette from `rr_depth` segments on). The path tracer differentiates
    everything by path replay in the material form, with the boundary terms of the camera rays' visibility and
    shadows, and of the contours and point / directional lights' shadows seen from every path vertex
    (secondary_edges.py, secondary_shadows.py). `progress`: a progress bar over
    the forward pass's chunks of `chunk_size` samples, on a terminal.
    """
    job = make_job(scene, integrator, spp, seed, aovs, boundary, backend, chunk_size, boundary_samples, clean,
                   PathSettings(max_depth, rr_depth))
    job.progress = bool(progress)
    P = scene.parameters()
    if torch.is_grad_enabled() and any(t.requires_grad for t in P.values()):
        job.keep_samples()  # the backward pass replays the forward's samples
    img = _Render.apply(job, *[P[n] for n in job.names])
    if scene.batch_size == 1 and not scene.batched:
        img = img[0]
        job.aov_out = {k: v[0] for k, v in job.aov_out.items()}
    if not aovs:
        return img
    out = RenderOutput(image=img)
    out.update(job.aov_out)
    return out
