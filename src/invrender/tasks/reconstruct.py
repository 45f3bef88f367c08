"""Multi-view mesh reconstruction: `reconstruct`, the library half of `invrender reconstruct`.

An object of unknown shape and unknown constant albedo, seen in images I_v by cameras with known intrinsics and
extrinsics under known lights, is recovered by minimising

    L(v, a; k) = sum_{v in S_k} L_photo(R_v(V, a), I_v) + lambda_smooth(k) |L V|^2 / |V|

over the vertices V and the albedo a = sigmoid(u_a) (the combined objective of DESIGN; R the direct integrator
with its boundary terms, so the silhouettes and shadows move the surface; S_k a random subset of the views at
iteration k; L the uniform Laplacian). The vertices are optimised in the Large Steps parametrisation
u = (I + lambda L) V (Nicolet et al. 2021, optim/large_steps.py) by their uniform Adam (one second-moment scale
per tensor, so that the step stays a smooth field), coarse to fine: `stages` stages, each
rendering at half the resolution of the next (the last at the images' own) and, from the default sphere, each
after the first starting from the previous stage's surface remeshed (optim/remesh.py: isotropically to edges
near half the mean edge by default, or every edge split; about four times the faces, still closed and manifold).

The start is a sphere sized from the cameras' common view (`initial_sphere`) or a given mesh. Checkpoints,
`resume` and interruption work as in tasks/fit.py: iteration k draws its views and samples from seed + k, so a
resumed run gives the uninterrupted run's result.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..diagnostics.chamfer import chamfer_distance
from ..losses import Cosine, Objective, uniform_laplacian
from ..models.primitives import icosphere_part
from ..optim.large_steps import LaplacianParametrization, UniformAdam
from ..optim.remesh import isotropic_remesh, mean_edge_length, subdivide
from ..render.render import render
from ..scene.camera import Camera
from ..scene.checks import check_settings
from ..scene.material import Diffuse
from ..scene.mesh import Mesh
from ..scene.scene import Object, Scene
from .checkpoints import CHECKPOINT, RunInterrupted, digest, load_checkpoint, save_checkpoint
from .fit import LR_FINAL, PHOTOMETRIC  # the same loss choices and decay of the step, by the end of each stage

MIN_SIZE = 32  # pixels: the coarsest stage renders at least this many a side
REMESH = ("split", "isotropic")


class ReconstructInterrupted(RunInterrupted):
    """Raised by `reconstruct` after Ctrl-C or SIGTERM, once the checkpoint and a partial result
    (ReconstructResult) are saved."""


@dataclass
class ReconstructSettings:
    """iterations: Adam steps over all stages (split evenly); stages: coarse-to-fine stages; subdivisions: the
    default sphere's icosphere level (20 4^s faces), each later stage splitting every edge; views: views per
    iteration (all when 0 or more than there are); spp: samples per pixel; seed: iteration k uses seed + k;
    loss: the photometric term; smoothness: the weight of the Laplacian term; lam: the Large Steps weight lambda;
    lr: Adam's step on u, as a fraction of the start's bounding radius; lr_albedo: Adam's step on the albedo's
    logit; checkpoint_every: iterations between checkpoints (0: none); stage_lr: the factor on lr from one stage
    to the next (finer surfaces take smaller steps); path_iterations: the last iterations that render with the
    path tracer (integrator "path", max_depth path_depth, its gradients through bounces included) instead of the
    direct integrator: the hybrid schedule, the fast surrogate first and full Monte Carlo, interreflections
    included, for the final refinement (0: none); remesh: how a stage's surface becomes the next one's, "split"
    (every edge split: four times the faces, their shapes kept) or "isotropic" (the default; optim/remesh.py:
    edges near half the mean edge, about four times the faces, well shaped where the last stage stretched them;
    a result that is not a closed manifold of the same genus falls back to the split, and the notes say so)."""

    iterations: int = 600
    stages: int = 3
    subdivisions: int = 2
    views: int = 4
    spp: int = 4
    seed: int = 0
    loss: str = "l1"
    smoothness: float = 0.0
    lam: float = 19.0
    lr: float = 0.3
    lr_albedo: float = 0.05
    checkpoint_every: int = 50
    stage_lr: float = 0.5
    path_iterations: int = 0
    path_depth: int = 3
    remesh: str = "isotropic"

    def check(self) -> None:
        check_settings(self, {"iterations": 0, "stages": 1, "subdivisions": 0, "views": 0, "spp": 1, "seed": 0,
                              "checkpoint_every": 0, "path_iterations": 0, "path_depth": 2},
                       ("smoothness", "lam", "lr", "lr_albedo", "stage_lr"), ("lam", "lr", "stage_lr"))
        if self.path_iterations > self.iterations:
            raise ValueError(f"path_iterations: expected at most iterations ({self.iterations}), got "
                             f"{self.path_iterations}")
        if self.subdivisions + self.stages - 1 > 7:
            raise ValueError(f"stages: {self.stages} stages from subdivision {self.subdivisions} would reach "
                             f"{20 * 4 ** (self.subdivisions + self.stages - 1):,} faces; use at most "
                             f"{8 - self.subdivisions} stages")
        if self.loss not in PHOTOMETRIC:
            raise ValueError(f"loss: expected one of {sorted(PHOTOMETRIC)}, got {self.loss!r}")
        if self.remesh not in REMESH:
            raise ValueError(f"remesh: expected one of {list(REMESH)}, got {self.remesh!r}")


@dataclass
class ReconstructResult:
    """The surface found (vertices [V, 3], faces [F, 3]), the albedo [3], the loss history (Objective
    records, plus "chamfer" at checkpoints when a reference is given), the iterations done, whether the run was
    interrupted, notes and the seconds spent in this run."""

    vertices: torch.Tensor
    faces: torch.Tensor
    albedo: torch.Tensor
    history: list[dict]
    iterations: int
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def mesh(self) -> Mesh:
        return Mesh(self.vertices, self.faces, shading="smooth")


def initial_sphere(cameras: Sequence[Camera], subdivisions: int = 2, fill: float = 0.5
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """An icosphere (vertices [V, 3], faces [F, 3], world frame) centred where the cameras' optical axes pass
    closest to each other (least squares: sum_i |(I - d_i d_i^T)(c - o_i)|^2 minimal) and of radius `fill` times
    the largest that every view sees whole: r = fill min_i |c - o_i| sin(phi_i), phi_i the half field of view
    across the image's shorter side. One camera: the centre lies on its axis at the distance where the sphere
    fills the view."""
    o = torch.stack([c.center.detach().double() for c in cameras])                  # [N, 3]
    d = torch.stack([c.R.detach().double()[2] for c in cameras])                    # optical axes (world)
    half = torch.tensor([math.atan(min(c.width / (2 * float(c.fx)), c.height / (2 * float(c.fy))))
                         for c in cameras], dtype=torch.float64)
    P = torch.eye(3, dtype=torch.float64) - d[:, :, None] * d[:, None, :]          # [N, 3, 3]
    A, b = P.sum(0), (P @ o[:, :, None]).sum(0)[:, 0]
    if len(cameras) < 2 or torch.linalg.matrix_rank(A) < 3:
        raise ValueError("cameras: the optical axes do not cross (one camera, or all axes parallel); give views "
                         "from several directions, or a starting mesh (--init MESH)")
    c = torch.linalg.solve(A, b)
    if bool(((c - o) * d).sum(1).le(0).any()):
        raise ValueError("cameras: the point the optical axes pass closest to lies behind some of the cameras; "
                         "are the extrinsics world-to-camera?")
    r = fill * float(((c - o).norm(dim=1) * torch.sin(half)).min())
    V, F = icosphere_part(subdivisions, 1.0)
    return (torch.from_numpy(V) * r + c).float(), torch.from_numpy(F)


def _scaled(cam: Camera, scale: float) -> Camera:
    """The camera at `scale` times the resolution (the same view)."""
    w, h = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
    sx, sy = w / cam.width, h / cam.height
    return Camera(cam.fx * sx, cam.fy * sy, cam.cx * sx, cam.cy * sy, w, h, cam.extrinsics)


def _downsampled(images: torch.Tensor, factor: int) -> torch.Tensor:
    """Images [B, H, W, 3] averaged over factor x factor pixel blocks (the box filter of a pixel, so the result is
    what the camera at 1/factor the resolution sees), cropped to a multiple of the factor."""
    if factor == 1:
        return images
    B, H, W, C = images.shape
    x = images[:, :H - H % factor, :W - W % factor].permute(0, 3, 1, 2)
    return torch.nn.functional.avg_pool2d(x, factor).permute(0, 2, 3, 1).contiguous()


@dataclass
class _Stage:
    index: int
    first: int                # its first iteration
    cameras: list[Camera]
    targets: torch.Tensor     # [B, h, w, 3]


def _stages(cameras: list[Camera], targets: torch.Tensor, s: ReconstructSettings) -> list[_Stage]:
    """The stages: iterations split evenly, resolution halved per stage below the last (at least MIN_SIZE)."""
    out = []
    smallest = min(targets.shape[1:3])
    for i in range(s.stages):
        factor = 2 ** (s.stages - 1 - i)
        while factor > 1 and smallest // factor < MIN_SIZE:
            factor //= 2
        cams = [_scaled(c, 1 / factor) for c in cameras] if factor > 1 else cameras
        out.append(_Stage(i, i * s.iterations // s.stages, cams, _downsampled(targets, factor)))
    return out


def _objective(s: ReconstructSettings) -> Objective:
    photometric = PHOTOMETRIC[s.loss]
    terms = {s.loss: (lambda img, target, V, F: photometric(img, target), 1.0)}
    if s.smoothness > 0:
        terms["laplacian"] = (lambda img, target, V, F: uniform_laplacian(V, F), s.smoothness)
    return Objective(terms)


def _next_surface(V: torch.Tensor, F: torch.Tensor, remesh: str, stage: int, notes: list[str]
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The surface stage `stage` starts from: the last stage's, remeshed by `remesh` (ReconstructSettings)."""
    if remesh == "isotropic":
        out = isotropic_remesh(V, F, 0.5 * mean_edge_length(V, F))
        if out is not None:
            return out
        notes.append(f"remesh: the isotropic remeshing before stage {stage} did not keep a closed manifold of the "
                     "same genus; every edge was split instead")
    return subdivide(V, F)


def fingerprint(cameras: Sequence[Camera], targets: torch.Tensor, lights: Sequence, init: tuple | None,
                albedo: torch.Tensor | None, s: ReconstructSettings) -> str:
    tensors = [("targets", targets)]
    for i, c in enumerate(cameras):
        tensors += [(f"camera{i}.{k}", torch.as_tensor(getattr(c, k))) for k in ("fx", "fy", "cx", "cy", "extrinsics")]
    for i, light in enumerate(lights):
        tensors += [(f"light{i}.{k}", v) for k, v in sorted(light.parameters().items())]
    if init is not None:
        tensors += [("init.vertices", init[0]), ("init.faces", init[1])]
    if albedo is not None:
        tensors.append(("albedo", albedo))
    settings = {k: v for k, v in vars(s).items() if k not in ("checkpoint_every",)}
    return digest(tensors, settings)


def reconstruct(cameras: Sequence[Camera], targets: torch.Tensor, lights: Sequence,
                settings: ReconstructSettings | None = None, init: tuple[torch.Tensor, torch.Tensor] | None = None,
                albedo: torch.Tensor | None = None, reference: tuple[torch.Tensor, torch.Tensor] | None = None,
                out: str | Path | None = None, resume: bool = False, progress: bool = False,
                on_checkpoint: Callable[[int, ReconstructResult], None] | None = None) -> ReconstructResult:
    """Reconstruct the surface seen in `targets` (linear radiance [B, H, W, 3], one image per camera of
    `cameras`, which share one size) under `lights`, by the module docstring's method.

    init: a starting surface (vertices [V, 3] world frame, faces [F, 3]); default the sphere of initial_sphere,
    subdivided at each stage (a given mesh keeps its faces). albedo: the known albedo [3] (default: fitted from
    0.5). reference: a true surface (vertices, faces) whose Chamfer distance to the current one is recorded at
    each checkpoint. out / resume / progress / on_checkpoint(k, result) and interruption as in tasks.fit.fit."""
    from tqdm.auto import tqdm

    s = settings or ReconstructSettings()
    s.check()
    cameras = list(cameras)
    if not cameras or not all(isinstance(c, Camera) for c in cameras):
        raise ValueError("cameras: expected a non-empty list of ir.Camera")
    if len({(c.width, c.height) for c in cameras}) != 1:
        raise ValueError("cameras: every camera must have the same width and height")
    if not isinstance(targets, torch.Tensor) or tuple(targets.shape) != (len(cameras), cameras[0].height,
                                                                          cameras[0].width, 3):
        got = list(targets.shape) if isinstance(targets, torch.Tensor) else type(targets).__name__
        raise ValueError(f"targets: expected images [{len(cameras)}, {cameras[0].height}, {cameras[0].width}, 3] "
                         f"(one per camera), got {got}")
    if not bool(torch.isfinite(targets).all()):
        raise ValueError("targets: contain NaN or infinite values")
    targets = targets.detach().float()
    run_digest = fingerprint(cameras, targets, lights, init, albedo, s)
    notes: list[str] = []
    from_sphere = init is None
    V, F = initial_sphere(cameras, s.subdivisions) if from_sphere else (init[0].detach().float(), init[1].long())
    radius = float((V - V.mean(0)).norm(dim=1).max())
    albedo_u = (torch.logit(albedo.detach().float(), eps=1e-3) if albedo is not None
                else torch.zeros(3))
    fit_albedo = albedo is None
    stages = _stages(cameras, targets, s)
    objective = _objective(s)
    n_views = len(cameras) if s.views == 0 else min(s.views, len(cameras))

    def begin_stage(V: torch.Tensor, F: torch.Tensor):
        param = LaplacianParametrization(F, V.shape[0], s.lam)
        u = param.to_u(V).requires_grad_(True)
        a = albedo_u.clone().requires_grad_(fit_albedo)
        groups = [{"params": [u], "lr": s.lr * radius, "name": "u"}]
        if fit_albedo:
            groups.append({"params": [a], "lr": s.lr_albedo, "name": "albedo"})
        return param, u, a, UniformAdam(groups)

    k, stage = 0, 0
    path = Path(out) / CHECKPOINT if out is not None else None
    state = None
    if resume:
        if path is None:
            raise ValueError("resume: needs the output folder that holds the checkpoint (out)")
        if path.is_file():
            state = load_checkpoint(path, run_digest, "reconstruct")
            V, F, albedo_u = state["vertices"], state["faces"], state["albedo_u"]
            k, stage = int(state["iteration"]), int(state["stage"])
            objective.history = list(state["history"])
        else:
            notes.append(f"resume: no checkpoint in {str(path.parent)!r}, started from the beginning")
    param, u, a, opt = begin_stage(V, F)
    if state is not None:
        with torch.no_grad():
            u.copy_(state["u"])
        opt.load_state_dict(state["optimizer"])

    def result(interrupted: bool = False) -> ReconstructResult:
        with torch.no_grad():
            return ReconstructResult(param.to_v(u).detach().clone(), F.clone(), torch.sigmoid(a.detach()).clone(),
                                     objective.history, k, interrupted, notes, time.perf_counter() - clock)

    def checkpoint(notify: bool = True) -> None:
        if reference is not None and objective.history:
            with torch.no_grad():
                objective.history[-1]["chamfer"] = chamfer_distance(param.to_v(u), F, *reference, 20_000)["chamfer"]
        if path is not None:
            with torch.no_grad():
                save_checkpoint(path, {"iteration": k, "stage": stage, "vertices": param.to_v(u).detach().clone(),
                                       "faces": F, "u": u.detach().clone(), "albedo_u": a.detach().clone(),
                                       "optimizer": opt.state_dict(), "history": objective.history}, run_digest)
        if notify and on_checkpoint is not None:
            on_checkpoint(k, result())

    clock = time.perf_counter()
    mesh = None
    if on_checkpoint is not None:
        on_checkpoint(k, result())
    bar = tqdm(total=s.iterations, initial=k, desc="reconstruct", disable=not progress, leave=False)
    try:
        while k < s.iterations:
            if stage + 1 < len(stages) and k >= stages[stage + 1].first:  # the next stage: finer images, mesh
                stage += 1
                with torch.no_grad():
                    V = param.to_v(u).detach()
                    albedo_u = a.detach().clone()
                if from_sphere:
                    V, F = _next_surface(V, F, s.remesh, stage, notes)
                param, u, a, opt = begin_stage(V, F)
                mesh = None
            st = stages[stage]
            end = stages[stage + 1].first if stage + 1 < len(stages) else s.iterations
            decay = Cosine(1.0, LR_FINAL, max(end - st.first, 1))(k - st.first)
            for group in opt.param_groups:
                step = s.lr * radius * s.stage_lr ** stage if group["name"] == "u" else s.lr_albedo
                group["lr"] = step * decay
            gen = torch.Generator().manual_seed(s.seed + k)
            views = torch.randperm(len(cameras), generator=gen)[:n_views].sort().values.tolist()
            Vk = param.to_v(u)
            if mesh is None:  # one Mesh per stage: its edge topology is built once
                mesh = Mesh(Vk, F, shading="smooth")
            mesh.vertices = Vk
            scene = Scene([Object(mesh, Diffuse(torch.sigmoid(a)))], list(lights), [st.cameras[i] for i in views],
                          check=False)
            integrator = "path" if k >= s.iterations - s.path_iterations else "direct"  # the hybrid schedule
            img = render(scene, integrator=integrator, spp=s.spp, seed=s.seed + k, clean=False,
                         max_depth=s.path_depth)
            loss = objective(k, img, st.targets[views], Vk, F)
            objective.history[-1]["integrator"] = integrator
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            k += 1
            bar.update(1)
            bar.set_postfix(loss=f"{objective.history[-1]['total']:.3e}", faces=F.shape[0])
            if s.checkpoint_every and (k % s.checkpoint_every == 0 or k == s.iterations):
                checkpoint()
    except KeyboardInterrupt:
        del objective.history[k:]  # an iteration cut short leaves no record
        if path is not None:
            checkpoint(notify=False)
        raise ReconstructInterrupted(result(True)) from None
    finally:
        bar.close()
    if reference is not None and (not objective.history or "chamfer" not in objective.history[-1]):
        checkpoint()
    return result()
