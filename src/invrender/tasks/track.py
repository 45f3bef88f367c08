"""Tracking an image sequence: each frame's pose solved from a constant-velocity prediction of the frames
before it, failures flagged and the track re-acquired.

Frame k starts from the prediction of the last two frames k₁ > k₂ that were solved well (poses T = [R t; 0 1],
object-to-world):

    Δ = T_k₁ T_k₂⁻¹,   T̂_k = exp(((k − k₁) / (k₁ − k₂)) log Δ) T_k₁          (SE(3) log / exp)

i.e. the relative motion per frame kept constant (a screw motion, which is what a tumbling target seen from a
steadily approaching camera does between nearby frames); with one good frame the prediction is that frame's
pose, and a gap longer than `max_gap` frames drops the velocity.

A frame fails when its solve diverged, the model left the view, or its relative image residual
ρ = ‖I(x) − I‖² / ‖I‖² exceeds both `fail_factor` times the median of the last `window` good frames and
`residual_floor` (a frame the model explains only in part: a dropped or corrupted image, a lost lock). The floor,
0.25, sits between what a right pose leaves under a reflectance the model lacks (ISS at 300 m rendered by Mitsuba
with `roughplastic`, fitted by the Lambertian model with the light estimated: 0.085) and what a wrong one leaves
(0.6-0.9). A failed
frame is retried from the last good pose without velocity and then, with `reacquire="multistart"`, by the
wide-basin search (`tasks.multistart`); the attempt with the smallest ρ is kept, and the frame stays flagged if
even that fails. Flagged frames never feed the prediction. With `jacobian="learned"` one regressor per pyramid
level lives across the frames (trained online over the sequence), so later frames need fewer perturbed renders.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import torch

from ..backends.base import RendererBackend
from ..optim.manifold import LitPose
from ..scene.camera import Camera
from ..scene.mesh import Mesh
from ..scene.pose import Pose, Rotation, se3_exp, se3_log
from .multistart import multistart_pose
from .pose import estimate_pose, pose_errors, relative_residual, render_pose, sun_errors

REACQUIRE = ("previous", "multistart", "none")


def predict_pose(good: Sequence[tuple[int, Pose]], k: int, max_gap: int = 3) -> Pose:
    """The constant-velocity prediction T̂_k (module docstring) from the good frames `good` [(index, pose), ...]
    in frame order (at least one): the last two extrapolated to frame k, or the last alone when there is one or
    the gap k − k₁ exceeds `max_gap`."""
    if not good:
        raise ValueError("good: expected at least one solved frame to predict from")
    k1, P1 = good[-1]
    T1 = P1.matrix.detach().double()
    if len(good) < 2 or k - k1 > max_gap:
        return _pose(T1, P1.translation.dtype)
    k2, P2 = good[-2]
    delta = T1 @ torch.linalg.inv(P2.matrix.detach().double())
    T = se3_exp(se3_log(delta) * ((k - k1) / (k1 - k2))) @ T1
    return _pose(T, P1.translation.dtype)


def _pose(T: torch.Tensor, dtype: torch.dtype) -> Pose:
    return Pose(Rotation("matrix", T[:3, :3].to(dtype)), T[:3, 3].to(dtype))


@dataclass
class FrameResult:
    """One solved frame. frame: its name; index: its position in the sequence; pose: the estimate;
    iterations, converged, stopped (the solver's message), renders (all views, search included), perturbed_renders
    of the kept attempt; residual: its relative image residual ρ; flagged: it failed (reason says why);
    start: where the kept attempt started ("init", "prediction", "previous", "multistart"); attempts: solves
    made; seconds; errors: rot_deg / trans_m against a given truth ({} without one); reacquired: a good frame
    after a flagged one; light, exposure: the estimated sun (light JSON) and exposure with the light estimated
    (None otherwise). A flagged frame's pose is the prediction (its solve is not trusted), or the best
    attempt's where there is none (the first frame)."""

    frame: str
    index: int
    pose: Pose
    iterations: int
    converged: bool
    stopped: str
    residual: float
    flagged: bool
    reason: str
    start: str
    attempts: int
    renders: int
    perturbed_renders: int
    seconds: float
    errors: dict = field(default_factory=dict)
    reacquired: bool = False
    light: dict | None = None
    exposure: float | None = None

    def to_json(self, light: list[dict] | None = None) -> dict:
        """The line of track.jsonl: {"frame", "pose": {"R", "t"}, "iterations", "converged", "stopped", "light",
        "seconds", ...}; a non-finite residual is written as null."""
        return {"frame": self.frame, "index": self.index, "pose": self.pose.to_json(),
                "iterations": self.iterations, "converged": self.converged, "stopped": self.stopped,
                "light": [self.light] if self.light is not None else (light or []), "seconds": self.seconds,
                "residual": self.residual if math.isfinite(self.residual) else None, "flagged": self.flagged,
                "reason": self.reason, "start": self.start, "attempts": self.attempts, "renders": self.renders,
                "perturbed_renders": self.perturbed_renders, "reacquired": self.reacquired,
                "exposure": self.exposure, **self.errors}

    @staticmethod
    def from_json(data: dict) -> FrameResult:
        """The inverse of `to_json` (a line of an earlier run's track.jsonl, for resuming)."""
        residual = data.get("residual")
        errors = {k: data[k] for k in ("rot_deg", "trans_m", "sun_deg") if k in data}
        exposure = data.get("exposure")
        return FrameResult(frame=data["frame"], index=int(data["index"]), pose=Pose.from_json(data["pose"]),
                           iterations=int(data["iterations"]), converged=bool(data["converged"]),
                           stopped=str(data["stopped"]), residual=math.inf if residual is None else float(residual),
                           flagged=bool(data["flagged"]), reason=str(data["reason"]), start=str(data["start"]),
                           attempts=int(data["attempts"]), renders=int(data["renders"]),
                           perturbed_renders=int(data["perturbed_renders"]), seconds=float(data["seconds"]),
                           errors=errors, reacquired=bool(data.get("reacquired", False)),
                           light=data["light"][0] if exposure is not None else None,
                           exposure=None if exposure is None else float(exposure))


class Tracker:
    """Solve the frames of a sequence one by one (module docstring).

    backend: the renderer of the object's poses (any RendererBackend); camera, mesh: its camera and the object's
    mesh (steps, in-view checks, multi-start). solve_options: passed to `estimate_pose` for every frame
    (features, jacobian, pyramid, max_iters, step_px, ...). fail_factor, residual_floor, window: the failure
    test; reacquire: "previous" (retry from the last good pose), "multistart" (then the wide-basin search),
    "none"; max_gap: frames after which the velocity is dropped; multistart_options: passed to
    `multistart_pose`.
    """

    def __init__(self, backend: RendererBackend, camera: Camera, mesh: Mesh, *, fail_factor: float = 4.0,
                 residual_floor: float = 0.25, window: int = 5, reacquire: str = "previous", max_gap: int = 3,
                 multistart_options: dict | None = None, **solve_options):
        if reacquire not in REACQUIRE:
            raise ValueError(f"reacquire: expected one of {REACQUIRE}, got {reacquire!r}")
        if not fail_factor > 1:
            raise ValueError(f"fail_factor: expected > 1, got {fail_factor}")
        if not residual_floor > 0:
            raise ValueError(f"residual_floor: expected > 0, got {residual_floor}")
        if not (isinstance(window, int) and window >= 1):
            raise ValueError(f"window: expected an integer >= 1, got {window!r}")
        if not (isinstance(max_gap, int) and max_gap >= 1):
            raise ValueError(f"max_gap: expected an integer >= 1, got {max_gap!r}")
        self.backend, self.camera, self.mesh = backend, camera, mesh
        self.fail_factor, self.residual_floor, self.window = fail_factor, residual_floor, window
        self.reacquire, self.max_gap = reacquire, max_gap
        self.multistart_options = dict(multistart_options or {})
        self.solve_options = {"features": "intensity", **solve_options}
        self.learned: list = []                     # the per-level learned Jacobians, kept across frames
        self.frames: list[FrameResult] = []

    @property
    def good(self) -> list[tuple[int, Pose]]:
        """(index, pose) of the frames solved well, in order."""
        return [(f.index, f.pose) for f in self.frames if not f.flagged]

    def failure(self, residual: float, message: str) -> str:
        """Why a solve with relative residual ρ and solver message fails the test ("" when it passes)."""
        if message.startswith("diverged"):
            return message
        recent = [f.residual for f in self.frames if not f.flagged][-self.window:]
        limit = max(self.fail_factor * statistics.median(recent), self.residual_floor) if recent \
            else self.residual_floor
        if not residual <= limit:
            return f"residual {residual:.3g} above {limit:.3g}"
        return ""

    def light_start(self) -> tuple[torch.Tensor, float] | None:
        """(sun direction [3], log exposure) of the last good frame that estimated them (None: the model's)."""
        for f in reversed(self.frames):
            if not f.flagged and f.light is not None:
                return torch.tensor(f.light["direction"]), math.log(f.exposure)
        return None

    def _attempt(self, image: torch.Tensor, x0: Pose, truth: Pose | None) -> tuple[float, object, str]:
        light = {"light_start": self.light_start()} if self.solve_options.get("estimate_light") else {}
        try:
            res = estimate_pose(self.backend, reference_image=image, init_pose=x0, truth=truth, camera=self.camera,
                                mesh=self.mesh, learned=self.learned, progress=False, **light,
                                **self.solve_options)
        except ValueError as exc:                   # the start (a prediction) puts the model out of view
            return math.inf, None, str(exc)
        rho = relative_residual(render_pose(self.backend, res.pose, res.light, res.exposure), image)
        return rho, res, self.failure(rho, res.message)

    def solve(self, name: str, index: int, image: torch.Tensor, init: Pose | None = None,
              truth: Pose | None = None) -> FrameResult:
        """Solve one frame `image` [H, W, C] (linear radiance) at sequence position `index`, from `init` (the
        first frame), else from the prediction; record it and return it."""
        start_time = time.perf_counter()
        good = self.good
        predicted = predict_pose(good, index, self.max_gap) if good else init
        if not float(image.detach().abs().max()) > 0:
            return self._record(FrameResult(
                frame=name, index=index, pose=(predicted if predicted is not None else Pose()).detach(),
                iterations=0, converged=False, stopped="not solved", residual=math.inf, flagged=True,
                reason="the image is black (no signal)", start="prediction", attempts=0, renders=0,
                perturbed_renders=0, seconds=time.perf_counter() - start_time,
                errors={} if truth is None or predicted is None else pose_errors(predicted, truth)))
        starts: list[tuple[str, Pose | None]] = []
        if init is not None:
            starts.append(("init", init))
        if good:
            starts.append(("prediction", predicted))
            if len(good) >= 2:                        # with one good frame the prediction is that pose
                starts.append(("previous", good[-1][1]))
        if self.reacquire == "multistart" or not starts:
            starts.append(("multistart", None))
        if self.reacquire == "none":
            starts = starts[:1]
        best, attempts, renders = None, 0, 0
        for kind, x0 in starts:
            attempts += 1
            if x0 is None:
                try:
                    ms = multistart_pose(self.backend, image, self.camera, self.mesh, truth=truth, progress=False,
                                         **{**self._multistart_solve_options(), **self.multistart_options})
                except ValueError as exc:
                    rho, res, reason = math.inf, None, str(exc)
                else:
                    renders += ms.renders - ms.result.renders
                    rho, res = ms.residual, ms.result
                    reason = self.failure(rho, res.message)
            else:
                rho, res, reason = self._attempt(image, x0, truth)
                renders += res is not None                # the render of the residual
            if res is not None:
                renders += res.renders
            if best is None or rho < best[0]:
                best = (rho, res, reason, kind, x0)
            if not reason:
                break
        rho, res, reason, kind, x0 = best
        light, exposure = None, None
        if res is None:                              # every start failed before solving
            pose, iterations, converged, stopped, perturbed = x0, 0, False, reason, 0
        else:
            pose, iterations, converged, stopped = res.pose, res.iterations, res.converged, res.message
            perturbed, light, exposure = res.perturbed_renders, res.light, res.exposure
        if reason and predicted is not None:         # a failed solve says nothing: the track's belief is kept
            pose = predicted
        if reason and light is not None:
            kept = next((f for f in reversed(self.frames) if not f.flagged and f.light is not None), None)
            light, exposure = (None, None) if kept is None else (kept.light, kept.exposure)
        errors = {} if truth is None else pose_errors(pose, truth)
        truth_sun = self.solve_options.get("truth_sun")
        if light is not None and truth_sun is not None:
            errors.update(sun_errors(LitPose(pose, torch.tensor(light["direction"]), torch.tensor(0.0)), truth_sun))
        if pose is None:
            raise ValueError(f"frame {name!r}: no pose could be found ({reason})")
        return self._record(FrameResult(
            frame=name, index=index, pose=pose.detach(), iterations=iterations, converged=converged,
            stopped=stopped, residual=rho, flagged=bool(reason), reason=reason, start=kind, attempts=attempts,
            renders=renders, perturbed_renders=perturbed, seconds=time.perf_counter() - start_time,
            errors=errors, light=light, exposure=exposure))

    def _record(self, frame: FrameResult) -> FrameResult:
        """Append a solved frame; it is `reacquired` when it is good and the frame before it was flagged."""
        frame.reacquired = not frame.flagged and bool(self.frames) and self.frames[-1].flagged
        self.frames.append(frame)
        return frame

    def _multistart_solve_options(self) -> dict:
        """The frame solver's options that the multi-start search's refinements share (not its pyramid)."""
        keep = ("features", "jacobian", "step_px", "eps_px", "method", "robust", "design", "feature_options")
        return {k: v for k, v in self.solve_options.items() if k in keep}

    def track(self, frames: Iterable[tuple[str, torch.Tensor]], init: Pose | None,
              truths: Sequence[Pose] | None = None) -> Iterator[FrameResult]:
        """Solve `frames` [(name, image [H, W, C]), ...] in order, the first from `init` (None: the multi-start
        search), and yield each FrameResult as it is solved. Frames already in `self.frames` (a resumed run)
        are skipped by position."""
        for index, (name, image) in enumerate(frames):
            if index < len(self.frames):
                continue
            truth = None if truths is None else truths[index]
            yield self.solve(name, index, image, init if index == 0 else None, truth)
