"""Material, texture and light estimation for known geometry: `fit`, the library half of `invrender fit`.

The unknowns theta (a subset of UNKNOWNS) of a scene whose meshes, poses and cameras are known are found by
minimising, over every view v at once,

    L(theta; k) = L_photo(R(theta), I) + lambda_ssim(k) (1 - SSIM(R(theta), I)) + lambda_smooth(k) TV(textures)

(the combined objective of DESIGN, `ir.losses.Objective`), R the direct integrator's render at iteration k's
seed (fresh Monte Carlo samples every iteration: the gradient is unbiased for L2), with Adam on unconstrained
variables u mapped to the scene's values, its learning rates falling on a half cosine to LR_FINAL of their start:

    albedo          a = sigmoid(u) in (0, 1)^3                      the object's diffuse (base) colour
    albedo_texture  A = sigmoid(U) in (0, 1)^{T x T x 3}             the same, per texel of the mesh's uv layout
    roughness       r = R_MIN + (1 - R_MIN) sigmoid(u)               the GGX roughness of a Microfacet material
    sun             d = u_d / |u_d|, E = exp(u_E)                    the directional light's direction, irradiance
    environment     L = exp(U) in (0, inf)^{h x w x 3}               an equirectangular sky (Mitsuba's envmap layout)

Only the product albedo x irradiance is seen in an image of a diffuse surface, so when `sun` is fitted together
with an albedo the irradiance stays at its given value (and `FitResult.notes` says so).

Long runs are safe: every `checkpoint_every` iterations (and on Ctrl-C or SIGTERM) the variables, Adam's state
and the loss history are written atomically to OUT/checkpoint.pt; `resume=True` continues from it and, because
iteration k always renders with seed + k, gives the result of an uninterrupted run.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..losses import Cosine, Objective, huber, l1, l2, ssim_loss
from ..optim.control_variates import RecursiveControlVariate
from ..render.render import render
from ..scene.checks import check_settings
from ..scene.light import DirectionalLight, EnvironmentLight
from ..scene.material import Diffuse, Microfacet
from ..scene.scene import Scene
from .checkpoints import CHECKPOINT, RunInterrupted, digest, load_checkpoint, save_checkpoint
from .linear_fit import solve_linear

UNKNOWNS = ("albedo", "albedo_texture", "roughness", "sun", "environment")
PHOTOMETRIC = {"l1": l1, "l2": l2, "huber": huber}
SOLVERS = ("adam", "linear")
LINEAR_UNKNOWNS = ("albedo", "albedo_texture")  # what the image is linear in (tasks/linear_fit.py)
ROUGHNESS_MIN = 0.02  # the smallest roughness fitted: alpha = 4e-4, a near-mirror the samples still resolve
LR_FINAL = 0.1  # the learning rates fall on a half cosine to this fraction at the last iteration
LEARNING_RATES = {"albedo": 0.05, "albedo_texture": 0.1, "roughness": 0.05, "sun.direction": 0.02,
                  "sun.irradiance": 0.05, "environment": 0.05}


class FitInterrupted(RunInterrupted):
    """Raised by `fit` after Ctrl-C or SIGTERM, once the checkpoint and a partial result (FitResult) are saved."""


@dataclass
class FitSettings:
    """iterations: Adam steps in all (a resumed run goes on to this count); spp: samples per pixel of each
    iteration's render; seed: iteration k renders with seed + k; loss: the photometric term (l1, l2, huber) on
    linear radiance; ssim / smoothness: weights of 1 - SSIM and of the total variation of fitted textures;
    texture_size: T of a fitted albedo texture (T x T texels); environment_size: (h, w) of a fitted sky;
    learning_rate: a factor on LEARNING_RATES; checkpoint_every: iterations between checkpoints (0: none);
    views: views rendered per iteration, a random subset drawn from seed + k (0: all); control_variate: each
    iteration also renders the previous iteration's values with its own seed, and Adam takes the recursive
    control variate's gradient (optim/control_variates.py): two renders an iteration. solver: "adam" (any
    unknowns), or "linear" for an albedo or an albedo texture alone (the image is linear in it): iteratively
    reweighted least squares by conjugate gradients (tasks/linear_fit.py; `iterations` counts CG steps, the
    smoothness is the edge-keeping Charbonnier TV, the loss must be l2 without SSIM, `views` is the size of the
    view groups summed into each product, all of them every step)."""

    iterations: int = 200
    spp: int = 8
    seed: int = 0
    loss: str = "l2"
    ssim: float = 0.0
    smoothness: float = 0.0
    texture_size: int = 128
    environment_size: tuple[int, int] = (16, 32)
    learning_rate: float = 1.0
    checkpoint_every: int = 25
    views: int = 0
    control_variate: bool = False
    solver: str = "adam"

    def check(self) -> None:
        check_settings(self, {"iterations": 0, "spp": 1, "texture_size": 1, "checkpoint_every": 0, "seed": 0,
                              "views": 0}, ("ssim", "smoothness", "learning_rate"), ("learning_rate",))
        if not isinstance(self.control_variate, bool):
            raise ValueError(f"control_variate: expected True or False, got {self.control_variate!r}")
        if self.loss not in PHOTOMETRIC:
            raise ValueError(f"loss: expected one of {sorted(PHOTOMETRIC)}, got {self.loss!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {list(SOLVERS)}, got {self.solver!r}")
        if self.solver == "linear" and (self.loss != "l2" or self.ssim > 0 or self.control_variate):
            raise ValueError("solver: 'linear' solves the least-squares problem of the l2 loss (with the "
                             f"smoothness term); got loss={self.loss!r}, ssim={self.ssim}, control_variate="
                             f"{self.control_variate}: use solver 'adam' for those")
        h, w = self.environment_size
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 2 for v in (h, w)):
            raise ValueError(f"environment_size: expected two integers >= 2 (h, w), got {self.environment_size!r}")


@dataclass
class FitResult:
    """What `fit` found: the scene with the fitted values written into it (detached), the per-iteration loss
    history (`Objective.history` records), the iterations done, whether the run was interrupted, and notes."""

    scene: Scene
    history: list[dict]
    iterations: int
    interrupted: bool = False
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class _Variable:
    """An unconstrained leaf u and the map u -> the scene value it stands for, written by `write`."""

    name: str
    u: torch.Tensor
    value: Callable[[torch.Tensor], torch.Tensor]
    write: Callable[[torch.Tensor], None]
    lr: float


def _directional(scene: Scene) -> DirectionalLight:
    light = next((lt for lt in scene.lights if isinstance(lt, DirectionalLight)), None)
    if light is None:
        raise ValueError("unknowns: 'sun' needs a directional light in the scene (--light), and there is none")
    return light


def _environment(scene: Scene, size: tuple[int, int]) -> EnvironmentLight:
    """The scene's environment light with an [h, w, 3] radiance image (a constant one expanded; a missing one
    added with 0.1 W m^-2 sr^-1, a dim sky)."""
    light = next((lt for lt in scene.lights if isinstance(lt, EnvironmentLight)), None)
    if light is None:
        light = EnvironmentLight(0.1)
        scene.lights.append(light)
    L = light.radiance.detach()
    if L.dim() == 1:
        L = L.reshape(1, 1, 3).expand(*size, 3)
    else:
        L = torch.nn.functional.interpolate(L.permute(2, 0, 1)[None], size=size, mode="bilinear",
                                            align_corners=True)[0].permute(1, 2, 0)
    light.radiance = L.clamp_min(1e-4).contiguous()
    return light


def _variables(scene: Scene, unknowns: Sequence[str], s: FitSettings) -> tuple[list[_Variable], list[str]]:
    """The unconstrained variables of the unknowns (initial values: grey albedo 0.5, roughness 0.5, the given
    lights), with the scene's material replaced by the kind the unknowns need; and the notes on gauges."""
    notes = []
    obj = scene.objects[0]
    fitted_colour = "albedo" in unknowns or "albedo_texture" in unknowns
    colour = obj.material.albedo_at(None, 1)[0].detach() if not fitted_colour else torch.full((3,), 0.5)
    if "albedo_texture" in unknowns:
        if obj.mesh.uv is None:
            raise ValueError("unknowns: 'albedo_texture' needs a mesh with uv coordinates, and the mesh has none")
        colour = torch.full((s.texture_size, s.texture_size, 3), 0.5)
    if "roughness" in unknowns:
        rough = obj.material.roughness.detach() if isinstance(obj.material, Microfacet) else torch.tensor([0.5])
        obj.material = Microfacet(base_color=colour, roughness=rough.reshape(-1)[:1].clamp(ROUGHNESS_MIN, 1),
                                  metallic=0.0, specular=0.5, two_sided=obj.material.two_sided)
    elif fitted_colour:
        obj.material = Diffuse(colour, two_sided=obj.material.two_sided)
    mat = obj.material
    colour_attr = "base_color" if isinstance(mat, Microfacet) else "albedo"
    out: list[_Variable] = []

    def set_colour(v: torch.Tensor) -> None:
        setattr(mat, colour_attr, v)

    if fitted_colour:
        name = "albedo_texture" if "albedo_texture" in unknowns else "albedo"
        out.append(_Variable(name, torch.logit(getattr(mat, colour_attr).detach(), eps=1e-3), torch.sigmoid, set_colour,
                             LEARNING_RATES[name]))
    if "roughness" in unknowns:
        r = (mat.roughness.detach().clone() - ROUGHNESS_MIN) / (1 - ROUGHNESS_MIN)
        out.append(_Variable("roughness", torch.logit(r, eps=1e-3),
                             lambda u: ROUGHNESS_MIN + (1 - ROUGHNESS_MIN) * torch.sigmoid(u),
                             lambda v: setattr(mat, "roughness", v), LEARNING_RATES["roughness"]))
    if "sun" in unknowns:
        sun = _directional(scene)
        d = sun.direction.detach().clone()
        out.append(_Variable("sun.direction", d / d.norm(), lambda u: u / u.norm(),
                             lambda v: setattr(sun, "direction", v), LEARNING_RATES["sun.direction"]))
        if fitted_colour:
            notes.append("sun: only albedo x irradiance is seen in the images, so the irradiance stays at the given "
                         f"{sun.irradiance.detach().tolist()} and the albedo carries the scale")
        else:
            out.append(_Variable("sun.irradiance", sun.irradiance.detach().clamp_min(1e-6).log().clone(), torch.exp,
                                 lambda v: setattr(sun, "irradiance", v), LEARNING_RATES["sun.irradiance"]))
    if "environment" in unknowns:
        env = _environment(scene, s.environment_size)
        out.append(_Variable("environment", env.radiance.log().clone(), torch.exp,
                             lambda v: setattr(env, "radiance", v), LEARNING_RATES["environment"]))
    for v in out:
        v.u.requires_grad_(True)
        v.lr *= s.learning_rate
    return out, notes


def total_variation(tex: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of neighbouring texels of an image [H, W, C] (its smoothness, the L_smooth of a
    texture): (mean (T[i+1,j] - T[i,j])^2 + mean (T[i,j+1] - T[i,j])^2) / 2."""
    return 0.5 * ((tex[1:] - tex[:-1]).square().mean() + (tex[:, 1:] - tex[:, :-1]).square().mean())


def _objective(s: FitSettings, variables: list[_Variable]) -> Objective:
    images = [v for v in variables if v.name in ("albedo_texture", "environment")]
    photometric = PHOTOMETRIC[s.loss]
    terms = {s.loss: (lambda img, target: photometric(img, target), 1.0)}
    if s.ssim > 0:
        terms["ssim"] = (lambda img, target: ssim_loss(img, target), s.ssim)
    if s.smoothness > 0 and images:
        terms["smoothness"] = (lambda img, target: sum(total_variation(v.value(v.u)) for v in images), s.smoothness)
    return Objective(terms)


def fingerprint(scene: Scene, targets: torch.Tensor, unknowns: Sequence[str], s: FitSettings) -> str:
    """The digest (tasks/checkpoints.py) of what a fit depends on: the target images, the meshes, cameras, poses
    and initial values, the unknowns and every setting but `iterations` and `checkpoint_every`."""
    settings = {k: v for k, v in vars(s).items() if k not in ("iterations", "checkpoint_every")}
    return digest([("targets", targets), *sorted(scene.parameters().items())],
                  {**settings, "unknowns": sorted(unknowns)})


def _save(path: Path, k: int, variables: list[_Variable], opt: torch.optim.Optimizer, history: list[dict],
          run_digest: str, cv: RecursiveControlVariate | None) -> None:
    save_checkpoint(path, {"iteration": k, "history": history, "optimizer": opt.state_dict(),
                           "variables": {v.name: v.u.detach().clone() for v in variables},
                           "control_variate": None if cv is None else cv.state_dict()}, run_digest)


def _gradients(variables: list[_Variable], objective: Objective, k: int, view_scene: Scene,
               view_targets: torch.Tensor, s: FitSettings, log: bool = True) -> list[torch.Tensor]:
    """d L(theta; k) / d u for every variable at their current values, rendered with seed + k."""
    for v in variables:
        v.u.grad = None
    write_values(variables)
    img = render(view_scene, spp=s.spp, seed=s.seed + k)
    (objective if log else objective.value)(k, img, view_targets).backward()
    return [v.u.grad if v.u.grad is not None else torch.zeros_like(v.u) for v in variables]


@torch.no_grad()
def _set(variables: list[_Variable], values: list[torch.Tensor]) -> None:
    """The unconstrained leaves u set to `values`, in place (Adam's parameters stay the same tensors)."""
    for v, value in zip(variables, values):
        v.u.copy_(value)


def write_values(variables: list[_Variable], detach: bool = False) -> None:
    """Write each variable's constrained value into the scene (detached: the fitted values, no graph)."""
    for v in variables:
        value = v.value(v.u)
        v.write(value.detach().clone() if detach else value)


def fit(scene: Scene, targets: torch.Tensor, unknowns: Sequence[str], settings: FitSettings | None = None,
        out: str | Path | None = None, resume: bool = False, progress: bool = False,
        on_checkpoint: Callable[[int, Scene], None] | None = None) -> FitResult:
    """Fit `unknowns` (names from UNKNOWNS) of object 0's material and of the lights of `scene` to `targets`,
    linear radiance images [H, W, 3] (one camera) or [B, H, W, 3] (one per camera of the scene), by Adam on the
    objective of the module docstring. `scene` is changed in place: its material becomes the kind the unknowns
    need (Microfacet with roughness, else Diffuse), its lights take the fitted values (an environment light is
    added when 'environment' is fitted without one), detached once done.

    out: the folder of checkpoint.pt (None: no checkpoints, no resume). resume: continue from OUT/checkpoint.pt
    (refused when it belongs to other inputs or settings). progress: a tqdm bar with the loss. on_checkpoint(k,
    scene): called before the first iteration and after each checkpoint with the iterations done and the scene
    at its current values (progress images). Ctrl-C (KeyboardInterrupt) saves a checkpoint of the last
    finished iteration and raises FitInterrupted carrying the partial result."""
    from tqdm.auto import tqdm

    s = settings or FitSettings()
    s.check()
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected an ir.Scene, got {type(scene).__name__}")
    names = list(dict.fromkeys(unknowns))
    if not names or any(n not in UNKNOWNS for n in names):
        raise ValueError(f"unknowns: expected a non-empty subset of {list(UNKNOWNS)}, got {list(unknowns)!r}")
    if "albedo" in names and "albedo_texture" in names:
        raise ValueError("unknowns: give 'albedo' (one colour) or 'albedo_texture' (a texture), not both")
    if s.solver == "linear" and (len(names) != 1 or names[0] not in LINEAR_UNKNOWNS):
        raise ValueError(f"unknowns: solver 'linear' fits one of {list(LINEAR_UNKNOWNS)} alone (the image is "
                         f"linear in it), got {names}; use solver 'adam'")
    targets = _check_targets(scene, targets)
    run_digest = fingerprint(scene, targets, names, s)
    variables, notes = _variables(scene, names, s)
    path = Path(out) / CHECKPOINT if out is not None else None
    if resume and path is None:
        raise ValueError("resume: needs the output folder that holds the checkpoint (out)")
    if s.solver == "linear":
        return _fit_linear(scene, targets, variables[0], s, path, resume, run_digest, progress, on_checkpoint,
                           notes)
    opt = torch.optim.Adam([{"params": [v.u], "lr": v.lr, "name": v.name} for v in variables])
    objective = _objective(s, variables)
    decay = Cosine(1.0, LR_FINAL, max(s.iterations, 1))
    cv = RecursiveControlVariate() if s.control_variate else None
    start = 0
    if resume:
        if path.is_file():
            state = load_checkpoint(path, run_digest, "fit")
            if set(state["variables"]) != {v.name for v in variables}:
                raise ValueError(f"resume: the checkpoint {str(path)!r} holds {sorted(state['variables'])}")
            with torch.no_grad():
                for v in variables:
                    v.u.copy_(state["variables"][v.name])
            opt.load_state_dict(state["optimizer"])
            objective.history = list(state["history"])
            if cv is not None and state.get("control_variate") is not None:
                cv.load_state_dict(state["control_variate"])
            start = int(state["iteration"])
        else:
            notes.append(f"resume: no checkpoint in {str(path.parent)!r}, started from the beginning")
    clock = time.perf_counter()
    k = start
    if on_checkpoint is not None:
        write_values(variables, detach=True)
        on_checkpoint(k, scene)
    bar = tqdm(total=s.iterations, initial=start, desc="fit", disable=not progress, leave=False)
    try:
        while k < s.iterations:
            for group, v in zip(opt.param_groups, variables):  # Adam's step length on a cosine to a tenth
                group["lr"] = v.lr * decay(k)
            view_scene, view_targets = _views_of(scene, targets, s, k)
            F = _gradients(variables, objective, k, view_scene, view_targets, s)
            if cv is not None:  # the previous values with this iteration's random numbers
                here, H = [v.u.detach().clone() for v in variables], None
                if cv.previous is not None:
                    _set(variables, cv.previous)
                    H = _gradients(variables, objective, k, view_scene, view_targets, s, log=False)
                    _set(variables, here)
                F = cv.combine(F, H)
                cv.remember(here)
            for v, g in zip(variables, F):
                v.u.grad = g
            opt.step()
            k += 1
            bar.update(1)
            bar.set_postfix(loss=f"{objective.history[-1]['total']:.3e}")
            if path is not None and s.checkpoint_every and (k % s.checkpoint_every == 0 or k == s.iterations):
                _save(path, k, variables, opt, objective.history, run_digest, cv)
                if on_checkpoint is not None:
                    write_values(variables, detach=True)
                    on_checkpoint(k, scene)
    except KeyboardInterrupt:
        del objective.history[k:]  # an iteration cut short leaves no record
        if path is not None:
            _save(path, k, variables, opt, objective.history, run_digest, cv)
        write_values(variables, detach=True)
        raise FitInterrupted(FitResult(scene, objective.history, k, True, notes,
                                       time.perf_counter() - clock)) from None
    finally:
        bar.close()
    write_values(variables, detach=True)
    return FitResult(scene, objective.history, k, False, notes, time.perf_counter() - clock)


def _fit_linear(scene: Scene, targets: torch.Tensor, variable: _Variable, s: FitSettings, path: Path | None,
                resume: bool, run_digest: str, progress: bool, on_checkpoint: Callable[[int, Scene], None] | None,
                notes: list[str]) -> FitResult:
    """`fit` with solver "linear" (tasks/linear_fit.py): the albedo A itself is solved for; the variable's
    unconstrained u is set to logit(A) at the end, so the scene and a later Adam run see the same value."""
    from tqdm.auto import tqdm

    if resume and not path.is_file():
        notes.append(f"resume: no checkpoint in {str(path.parent)!r}, started from the beginning")
    clock = time.perf_counter()
    bar = tqdm(total=s.iterations, desc="fit (linear)", disable=not progress, leave=False)
    if on_checkpoint is not None:
        write_values([variable], detach=True)
        on_checkpoint(0, scene)

    def step(residual: float) -> None:
        bar.update(1)
        bar.set_postfix(residual=f"{residual:.2e}")

    def on_round(k: int, A: torch.Tensor) -> None:
        if on_checkpoint is not None:
            variable.write(A.clone())
            on_checkpoint(k, scene)

    try:
        with torch.no_grad():
            A0 = variable.value(variable.u).detach()
        B, n = len(scene.cameras), s.views
        groups = ([_scene_of_views(scene, targets, list(range(i, min(i + n, B)))) for i in range(0, B, n)]
                  if _views_can_be_split(scene, n) else [(scene, targets)])
        run = solve_linear(groups, A0, variable.write, s.iterations, s.spp, s.seed, s.smoothness,
                           path if s.checkpoint_every else None, run_digest, resume and path.is_file(), step,
                           on_round)
    finally:
        bar.close()
    with torch.no_grad():
        variable.u.copy_(torch.logit(run.A, eps=1e-6))
    write_values([variable], detach=True)
    result = FitResult(scene, run.history, run.iterations, run.interrupted, notes, time.perf_counter() - clock)
    if run.interrupted:
        raise FitInterrupted(result)
    return result


def _views_of(scene: Scene, targets: torch.Tensor, s: FitSettings, k: int) -> tuple[Scene, torch.Tensor]:
    """The scene and targets of iteration k: all views, or `s.views` of them drawn from seed + k."""
    if not _views_can_be_split(scene, s.views):
        return scene, targets
    gen = torch.Generator().manual_seed(s.seed + k)
    views = torch.randperm(len(scene.cameras), generator=gen)[:s.views].sort().values.tolist()
    return _scene_of_views(scene, targets, views)


def _views_can_be_split(scene: Scene, n: int) -> bool:
    """Whether n of the scene's views can be rendered alone: several cameras, 0 < n < their count, no batched
    object poses."""
    return (scene.batched and 0 < n < len(scene.cameras)
            and not any(o.pose.batch_size for o in scene.objects))


def _scene_of_views(scene: Scene, targets: torch.Tensor, views: list[int]) -> tuple[Scene, torch.Tensor]:
    """The scene seen by the cameras `views` alone, and their targets."""
    return Scene(scene.objects, scene.lights, [scene.cameras[i] for i in views], check=False), targets[views]


def _check_targets(scene: Scene, targets: torch.Tensor) -> torch.Tensor:
    if not isinstance(targets, torch.Tensor):
        raise ValueError(f"targets: expected a tensor of images, got {type(targets).__name__}")
    cam = scene.cameras[0]
    B = len(scene.cameras) if scene.batched else 1
    want = (B, cam.height, cam.width, 3) if scene.batched else (cam.height, cam.width, 3)
    if tuple(targets.shape) != want:
        raise ValueError(f"targets: expected images {list(want)} (one per camera, the cameras' size), got "
                         f"{list(targets.shape)}")
    if not bool(torch.isfinite(targets).all()):
        raise ValueError("targets: contain NaN or infinite values")
    return targets.detach().float()
