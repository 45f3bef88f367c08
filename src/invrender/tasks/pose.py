"""6-DoF pose estimation with any renderer (Bhaskara et al. 2022): render, featurise, estimate the feature
Jacobian, and solve f_ref ≈ f(x) by Levenberg-Marquardt on the pose manifold.

The unknown is the object's pose x = (R, t) (object-to-camera, or object-to-world when the camera has
extrinsics; X = R X_o + t). The solver steps δ = (δω [rad], δt [scene units]) with R ← exp([δω]×) R, t ← t + δt,
and minimises ½ Σ w_i r_i², r = f_ref − F(R(x)), with the LM step (JᵀWJ + λ diag(JᵀWJ)) Δθ = JᵀW r, J = ∂f/∂δ
from one of four sources:

- "lstsq":   J = ΔF ΔΘᵀ (ΔΘ ΔΘᵀ)⁻¹ over the perturbations of a design, rendered as one batch: "symmetric"
             (±h e_k, 12 renders, second-order accurate: the default) or "axes" (+h e_k, 6 renders) or "random";
- "central": (f(x ⊕ h e_k) − f(x ⊕ −h e_k)) / 2h, one batch of 12 renders;
- "learned": a regressor G_w trained online on the "lstsq" Jacobians, which answers with no render once trusted
             (with dense features, a coarse level's batches also give the finer levels' Jacobians);
- "autodiff": ∂F/∂I ∂I/∂δ from ir.render_derivatives (the invrender backend and differentiable features only).

One-sided designs carry an O(h) bias that, on a spacecraft of thin parts, stalls the solve at a few tenths of a
degree (ISS at 190 m: 0.09 deg / 0.19 m with "axes", 0.02 deg / 0.006 m with "symmetric", same start).

Perturbation sizes are chosen in pixels: a step of `step_px` moves the image of the object by about that many
pixels of the finest pyramid level. With the object's centre at depth d, its radius ρ and the focal length f
(pixels), that is δω = step_px d / (f ρ) for rotations, δt_x,y = step_px d / f across the line of sight and
δt_z = step_px d² / (f ρ) along it (the silhouette grows by ρ f δt_z / d²). Monte Carlo renderers need steps of
a fraction of a pixel or more: below that, a few samples crossing an edge dominate ΔF.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from ..backends.base import RendererBackend
from ..features import make_features
from ..features.base import Features
from ..jacobian import CentralDifferenceJacobian, LearnedJacobian, LeastSquaresJacobian, PerturbationDesign
from ..jacobian.learned import SeedsFinerLevels
from ..optim import JacobianSource, RenderedProblem, pose_manifold, solve_coarse_to_fine
from ..optim.lm import METHODS
from ..optim.manifold import LitPose, lit_pose_manifold
from ..optim.robust import ROBUST_KINDS
from ..scene.camera import Camera
from ..scene.checks import box_corners, boxes_in_view
from ..scene.mesh import Mesh
from ..scene.pose import Pose, Rotation, so3_log

JACOBIANS = ("lstsq", "central", "learned", "autodiff")
DESIGNS = ("symmetric", "axes", "random")  # the PerturbationDesign kinds that need only step sizes


@dataclass
class PoseResult:
    """pose: the estimate (the best pose found); iterations: LM trial steps over all pyramid levels;
    converged: the last level's step fell below eps; renders: images rendered through the backend;
    perturbed_renders: the renders of the Jacobian estimates (finite differences: their perturbed views, part of
    `renders`, whose others are one per trial step and one per pyramid level's start; the exact Jacobian: its
    derivative renders, not part of `renders`);
    seconds: wall time; message: why it stopped; history: one record per iteration (cost, lambda, step_norm, accepted,
    renders, seconds, level, and rot_deg / trans_m against the truth when it was given); light: with the light
    estimated, the sun as light JSON {"type": "directional", "direction", "irradiance"} (the model's irradiance
    times the exposure s), and exposure: s (None otherwise)."""

    pose: Pose
    iterations: int
    converged: bool
    renders: int
    seconds: float
    message: str
    history: list[dict] = field(default_factory=list)
    perturbed_renders: int = 0
    light: dict | None = None
    exposure: float | None = None

    def to_json(self) -> dict:
        """{"pose": {"R", "t"}, "iterations", "converged", "renders", "perturbed_renders", "seconds", "message",
        "history"}, with non-finite numbers (a rejected step's gain ratio) as null so that the file is strict
        JSON."""
        return {"pose": self.pose.to_json(), "iterations": self.iterations, "converged": self.converged,
                "renders": self.renders, "perturbed_renders": self.perturbed_renders, "seconds": self.seconds,
                "message": self.message,
                "history": [{k: _json_number(v) for k, v in h.items()} for h in self.history],
                **({} if self.light is None else {"light": self.light, "exposure": self.exposure})}


def _json_number(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def pose_errors(x: Pose, truth: Pose) -> dict[str, float]:
    """{"rot_deg": geodesic angle between R and R_truth (deg, log map in float64, exact at small angles),
    "trans_m": ‖t − t_truth‖ (scene units)}."""
    dR = truth.R.detach().double().T @ x.R.detach().double()
    return {"rot_deg": math.degrees(float(so3_log(dR).norm())),
            "trans_m": float((x.translation.detach().double() - truth.translation.detach().double()).norm())}


def relative_residual(rendered: torch.Tensor, observed: torch.Tensor) -> float:
    """‖I(x) − I‖² / ‖I‖² of a render [H, W, C] against the observed image [H, W, C]: the fraction of the image's
    energy a fit leaves unexplained (0 for a perfect fit, about 1 or more for a render of nothing or of the
    object elsewhere; infinite for an all-black observation)."""
    energy = float(observed.double().pow(2).sum())
    diff = float((rendered.double() - observed.double()).pow(2).sum())
    return diff / energy if energy > 0 else math.inf


def render_lit(backend: RendererBackend, x: LitPose) -> torch.Tensor:
    """Images s_b I(pose_b; sun_b) [B, H, W, 3] of a (batched) LitPose: the views grouped by sun direction, each
    group one batched call of `backend.with_sun(d)`, scaled by the exposures s_b = exp(log s_b)."""
    B = x.batch_size or 1
    R = x.pose.R.detach().expand(B, 3, 3)
    t = x.pose.translation.detach().expand(B, 3)
    sun = x.sun.detach().expand(B, 3)
    suns, group = torch.unique(sun, dim=0, return_inverse=True)
    images = None
    for g in range(suns.shape[0]):
        idx = torch.nonzero(group == g)[:, 0]
        part = backend.with_sun(suns[g]).render(Pose(Rotation("matrix", R[idx]), t[idx]))
        if images is None:
            images = part.new_empty(B, *part.shape[1:])
        images[idx] = part
    return images * torch.exp(x.log_exposure.detach().to(images.dtype)).expand(B)[:, None, None, None]


def sun_errors(x: LitPose, sun: torch.Tensor) -> dict[str, float]:
    """{"sun_deg": the angle between x's sun direction and the true one `sun` [3] (deg)}."""
    a, b = x.sun.detach().double(), sun.detach().double()
    cos = float((a @ b) / (a.norm() * b.norm()))
    return {"sun_deg": math.degrees(math.acos(max(-1.0, min(1.0, cos))))}


def render_pose(backend: RendererBackend, pose: Pose, light: dict | None = None,
                exposure: float | None = None) -> torch.Tensor:
    """The backend's image [H, W, 3] of one pose; with an estimated sun (`PoseResult.light`, light JSON) and
    exposure, the image under that sun scaled by the exposure."""
    if light is None:
        return backend.render(pose)[0]
    x = LitPose(pose, torch.tensor(light["direction"], dtype=pose.translation.dtype),
                torch.tensor(math.log(exposure), dtype=pose.translation.dtype))
    return render_lit(backend, x)[0]


# ---- validation -------------------------------------------------------------------------------------------

def _camera_and_points(backend: RendererBackend, camera: Camera | None,
                       mesh: Mesh | None) -> tuple[Camera | None, torch.Tensor | None]:
    """The camera and the object-frame vertices [V, 3] for the geometric checks: given, or the backend's."""
    camera = camera if camera is not None else getattr(backend, "camera", None)
    if mesh is None:
        mesh = getattr(getattr(backend, "object", None), "mesh", None)
    return camera, (None if mesh is None else mesh.vertices.detach().to(torch.float64))


def check_in_view(pose: Pose, camera: Camera, points: torch.Tensor, name: str = "init") -> None:
    """Raise ValueError(name: ...) when the object's points [V, 3] at `pose` certainly do not appear in the image:
    their bounding box lies behind the camera or projects beside the image (checks.boxes_in_view; an object
    filling the whole view, every vertex outside the image, is in view)."""
    corners = box_corners(points) @ pose.R.detach().double().T + pose.translation.detach().double()
    if bool(boxes_in_view(camera, corners[None])[0]):
        return
    depth = (corners @ camera.R.detach().double().T + camera.t.detach().double())[:, 2]
    if bool((depth <= camera.near).all()):
        raise ValueError(f"{name}: the pose puts the model behind the camera (all of it at depth <= 0); "
                         f"t = {pose.translation.detach().tolist()}")
    raise ValueError(f"{name}: the pose puts the model out of view (it projects beside the "
                     f"{camera.width}x{camera.height} image); t = {pose.translation.detach().tolist()}")


def check_reference(image: torch.Tensor, backend: RendererBackend) -> torch.Tensor:
    """The reference image as float [H, W, C], checked against the backend's image size."""
    if not isinstance(image, torch.Tensor) or image.dim() != 3 or image.shape[-1] not in (1, 3):
        raise ValueError(f"reference_image: expected an image [H, W, 3], got {getattr(image, 'shape', image)}")
    W, H = backend.width, backend.height
    if W is not None and H is not None and tuple(image.shape[:2]) != (H, W):
        raise ValueError(f"reference_image: the image is {image.shape[1]}x{image.shape[0]} pixels but the "
                         f"camera renders {W}x{H}")
    if not bool(torch.isfinite(image).all()):
        raise ValueError("reference_image: contains NaN or infinite values")
    return image.to(torch.float32)


# ---- perturbation steps -----------------------------------------------------------------------------------

def pixel_steps(init: Pose, camera: Camera, points: torch.Tensor, step_px: float) -> torch.Tensor:
    """Per-DoF steps [6] (rad, rad, rad, m, m, m) moving the image by about `step_px` pixels (module docstring):
    δω = p d / (f ρ), δt_x,y = p d / f, δt_z = p d² / (f ρ), d the depth of the object's origin, ρ the radius of
    its vertices about it, f the mean focal length."""
    t_c = camera.R.detach().double() @ init.translation.detach().double() + camera.t.detach().double()
    d = float(t_c[2]) if float(t_c[2]) > 0 else float(t_c.norm())
    rho = float(points.norm(dim=1).max())
    f = 0.5 * (float(camera.fx) + float(camera.fy))
    p = float(step_px)
    return torch.tensor([p * d / (f * rho)] * 3 + [p * d / f] * 2 + [p * d * d / (f * rho)], dtype=torch.float64)


def _source(kind: str, steps: torch.Tensor, backend: RendererBackend, features: Features,
            design: str) -> JacobianSource:
    if kind == "lstsq":
        return LeastSquaresJacobian(PerturbationDesign(steps, design))
    if kind == "central":
        return CentralDifferenceJacobian(steps)
    if kind == "learned":
        return LearnedJacobian(LeastSquaresJacobian(PerturbationDesign(steps, design)))
    from ..backends.invrender_backend import InvrenderBackend
    from ..jacobian.autodiff import AutodiffJacobian

    if not isinstance(backend, InvrenderBackend):
        raise ValueError(f"jacobian: 'autodiff' needs the invrender backend (exact render derivatives), got "
                         f"{type(backend).__name__}")
    return AutodiffJacobian(backend.scene, features, backend.object_index, backend.spp, backend.seed,
                            forward_records=backend.record_at)


# ---- the task ---------------------------------------------------------------------------------------------

def estimate_pose(backend: RendererBackend, features: str | Features, reference_image: torch.Tensor,
                  init_pose: Pose, jacobian: str = "lstsq", method: str = "lm", max_iters: int = 10,
                  pyramid: Sequence[int] | None = (0,), robust: str | None = None, truth: Pose | None = None,
                  progress: bool = True, step_px: float = 1.0, eps_px: float = 0.02, blur_sigma: float = 2.0,
                  camera: Camera | None = None, mesh: Mesh | None = None,
                  feature_options: dict | None = None, design: str = "symmetric", total_iters: int | None = None,
                  stall_steps: int | None = 2, stall_fraction: float = 0.05,
                  learned: list[LearnedJacobian] | None = None, estimate_light: bool = False,
                  light_start: tuple[torch.Tensor, float] | None = None, truth_sun: torch.Tensor | None = None,
                  sun_step_deg: float = 2.0, exposure_step: float = 0.02) -> PoseResult:
    """Estimate the pose of the backend's object in `reference_image` from `init_pose`.

    backend: a RendererBackend (InvrenderBackend, MitsubaPoseBackend, ExternalCommandBackend) rendering
        [B, H, W, 3] linear images of a batch of poses, with common random numbers.
    features: a name for `features.make_features` ("intensity", "gradient", "orb", ...), built once per
        pyramid level with `level`, `blur_sigma` (dense kinds) and `feature_options`; or an extractor
        instance (a single level; `pyramid` is then ignored). Its reference is set here.
    reference_image: the observed image [H, W, 3], linear radiance, of the backend's image size.
    init_pose: the starting pose (single, unbatched); it must put the model in view.
    jacobian: "lstsq" | "central" | "learned" | "autodiff" (module docstring); method: "lm" | "gauss_newton".
    max_iters: LM trial steps per pyramid level; total_iters: a budget over all levels (see
        `solve_coarse_to_fine`); stall_steps, stall_fraction: stop a level at the noise floor after that many
        steps in a row that promised less than that fraction of the cost (None: never; at 8 spp the cost of
        nearby poses fluctuates by 1-6 % of itself on the ISS, so smaller promises cannot be checked).
        design: the perturbation design of "lstsq" and "learned" ("symmetric", "axes", "random").
    pyramid: the feature pyramid levels, coarse first (level ℓ halves the image ℓ times), e.g. (1, 0).
    robust: None | "huber" | "cauchy".
    learned: with jacobian="learned", a list that keeps the per-level regressors across calls (the frames of a
        tracking sequence): an empty list is filled with this call's; a later call given the same list trains
        them on (their finite-difference bases take that call's steps), so later frames need fewer renders.
    estimate_light: solve for the sun's direction (two angles) and an exposure / albedo scale s with the pose
        (`optim.lit_pose_manifold`, P = 9), from light_start = (direction [3], log s), default the backend's sun
        and s = 1; the backend must offer `with_sun(direction)` (InvrenderBackend does). sun_step_deg and
        exposure_step: their finite-difference steps at one pixel of step_px (scaled with it and the level);
        truth_sun: the true direction, for sun_deg in the history.
    truth: the true pose, for rot_deg / trans_m in the history. progress: a tqdm bar with the cost per level.
    step_px: the finite-difference step, in pixels of image motion at the finest level (2^ℓ times larger at
        level ℓ); eps_px: the solver stops when its step moves the image by less than about this many pixels.
    camera, mesh: the camera and the object's mesh for the in-view check and the step sizes (default: the
        backend's `camera` and `object.mesh`, which InvrenderBackend has; without them the steps assume an
        object radius of 10 % of its distance and a 60° field of view and the in-view check is skipped).
    Raises ValueError (naming the argument) on bad input; a diverging solve returns converged=False with the
    best pose so far.
    """
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian: expected one of {JACOBIANS}, got {jacobian!r}")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if robust not in ROBUST_KINDS:
        raise ValueError(f"robust: expected one of {ROBUST_KINDS}, got {robust!r}")
    if not isinstance(init_pose, Pose) or init_pose.batch_size is not None:
        raise ValueError(f"init: expected a single ir.Pose, got {init_pose!r:.80}")
    if truth is not None and not isinstance(truth, Pose):
        raise ValueError(f"truth: expected an ir.Pose or None, got {type(truth).__name__}")
    if design not in DESIGNS:
        raise ValueError(f"design: expected one of {DESIGNS}, got {design!r}")
    if not (step_px > 0 and eps_px > 0):
        raise ValueError(f"step_px, eps_px: expected > 0, got {step_px}, {eps_px}")
    image = check_reference(reference_image, backend)
    cam, points = _camera_and_points(backend, camera, mesh)
    if cam is not None and points is not None:
        check_in_view(init_pose, cam, points, "init")
        steps = pixel_steps(init_pose, cam, points, 1.0)
    else:
        d = float(init_pose.translation.detach().double().norm())
        f = 0.5 * image.shape[0] / math.tan(math.radians(30))
        steps = torch.tensor([10 / f] * 3 + [d / f] * 2 + [10 * d / f], dtype=torch.float64)

    if isinstance(features, str):
        levels = list(pyramid) if pyramid is not None else [0]
        if not levels or any(not isinstance(lv, int) or lv < 0 for lv in levels):
            raise ValueError(f"pyramid: expected pyramid levels >= 0, coarse first, got {pyramid!r}")
        options = dict(feature_options or {})
        dense = features.lower() in ("intensity", "rgb", "gradient", "edge_distance")
        if options.get("normalize") and not dense:
            raise ValueError(f"feature_options: normalize applies to dense features, not {features!r}")
        extractors = [make_features(features, **({"level": lv, "blur_sigma": blur_sigma} if dense else {}),
                                    **options) for lv in levels]
    elif hasattr(features, "set_reference") and hasattr(features, "linearize"):
        levels, extractors = [getattr(features, "level", 0)], [features]
    else:
        raise ValueError(f"features: expected a feature name or a features.Features extractor, got {features!r:.80}")
    for extractor in extractors:
        extractor.set_reference(image)

    if estimate_light:
        if (feature_options or {}).get("normalize"):
            raise ValueError("feature_options: normalize makes the features blind to the exposure that "
                             "estimate_light fits; use one or the other")
        if not callable(getattr(backend, "with_sun", None)):
            raise ValueError(f"estimate_light: the {type(backend).__name__} backend cannot move the light; use the "
                             "invrender backend")
        if light_start is None:
            scene = backend.scene
            light_start = (scene.lights[scene.sun_index()].unit_direction.detach(), 0.0)
        sun0 = torch.as_tensor(light_start[0], dtype=init_pose.translation.dtype)
        if sun0.shape != (3,) or not bool(torch.isfinite(sun0).all()) or float(sun0.norm()) == 0:
            raise ValueError(f"light_start: expected a non-zero direction [3], got {sun0.tolist()}")
        x0 = LitPose(init_pose, sun0 / sun0.norm(), torch.tensor(float(light_start[1]), dtype=sun0.dtype))
        manifold, render = lit_pose_manifold(), (lambda x: render_lit(backend, x))
        light_steps = torch.tensor([math.radians(sun_step_deg)] * 2 + [exposure_step], dtype=torch.float64)
        steps = torch.cat([steps, light_steps])
    else:
        x0, manifold, render = init_pose, pose_manifold(), backend.render

    def error_fn(x) -> dict[str, float]:
        errors = {} if truth is None else pose_errors(x.pose if estimate_light else x, truth)
        if estimate_light and truth_sun is not None:
            errors.update(sun_errors(x, truth_sun))
        return errors

    problems, sources = [], []
    kept = jacobian == "learned" and learned is not None and len(learned) == len(levels)
    for k, (lv, extractor) in enumerate(zip(levels, extractors)):
        problems.append(RenderedProblem(render, extractor, manifold, error_fn=error_fn))
        level_steps = steps * (step_px * 2 ** lv)
        if kept:
            learned[k].base = LeastSquaresJacobian(PerturbationDesign(level_steps, design))
            sources.append(learned[k])
        else:
            sources.append(_source(jacobian, level_steps, backend, extractor, design))
        if learned is not None and jacobian == "learned":
            sources[-1].unit = level_steps          # learned per step, which follows the range across frames
    if jacobian == "learned" and learned is not None and not kept:
        learned[:] = sources
    if jacobian == "learned" and isinstance(features, str) and dense:  # coarse batches seed the finer levels
        sources = [SeedsFinerLevels(source, list(zip(extractors[k + 1:], sources[k + 1:])))
                   if k + 1 < len(sources) else source for k, source in enumerate(sources)]
    eps = float(eps_px * steps[:6].min())
    start = time.perf_counter()
    res = solve_coarse_to_fine(problems, x0, sources, total_iters=total_iters, max_iters=max_iters, eps=eps,
                               method=method, robust=robust, progress=progress, stall_steps=stall_steps,
                               stall_fraction=stall_fraction)
    seconds = time.perf_counter() - start
    light, exposure = None, None
    if estimate_light:
        scene = backend.scene
        irradiance = scene.lights[scene.sun_index()].irradiance.detach().double()
        exposure = math.exp(float(res.x.log_exposure))
        E = (irradiance * exposure).reshape(-1).tolist()
        light = {"type": "directional", "direction": res.x.sun.detach().double().tolist(),
                 "irradiance": E[0] if len(set(E)) == 1 else E}
    pose = res.x.pose if estimate_light else res.x
    return PoseResult(pose=pose.detach(), iterations=res.iterations, converged=res.converged, renders=res.renders,
                      seconds=seconds, message=res.message, history=res.history,
                      perturbed_renders=res.jacobian_renders, light=light, exposure=exposure)
