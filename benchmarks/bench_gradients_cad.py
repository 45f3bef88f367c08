"""Pose gradients on the CAD spacecraft models (ISS, CubeSat, Atlas V), against Mitsuba 3's finite differences.

For each model and view, the loss is L = sum_p W_p . I_p (W: the fixed smooth weight image of
invrender.diagnostics.gradcheck.smooth_weights), and its gradient with respect to the object's pose is measured
in the camera frame: translation t (m) and a left rotation R <- exp([w]x) R about the object's origin (w: an
axis-angle vector in rad), evaluated at w = 0. Each row reports the 3-vectors of

- invrender autodiff at --spp: the total (interior + boundary) and the interior term alone (boundary=False);
  mean over --ad-seeds seeds;
- invrender's own central differences at --fd-spp (common random numbers: the same seed on both sides), mean
  over seeds;
- Mitsuba 3's central differences (`render_mitsuba`, `direct` integrator, --fd-spp, same seed on both sides)
  with their standard error over seeds: the reference;
- Mitsuba 3's `direct_projective` autodiff at --spp (boundary terms included), for reference;

the relative error |g - g_FD| / |g_FD| of each against Mitsuba's FD, and the FD's own noise |se| / |g_FD|.
Steps: one pixel of image motion per pose axis (tasks.pose.pixel_steps), or half a pixel where invrender's own FD
at one pixel and at half a pixel disagree beyond their noise (the image is not linear over the step: a shadow on a
surface the light grazes sweeps many pixels per pixel of motion); then both FDs use the half step.
Seeds: --seeds N fixes them; by default they are added until the FD noise of both 3-vectors is under 2 % (at most
--max-seeds, and no more once --fd-budget-s seconds went into one renderer's FD of one row); the output marks rows
where it is not.

Views (the camera at the origin looking down +z, OpenCV axes; 30 degree field of view):
  sunlit   directional light travelling 35 degrees off the viewing axis (from beside the camera), black sky;
  pose     the pose benchmark's scene (bench_pose.py: SETUPS, centred, random_truth seed 0, scene_for) at
           --pose-size px; the Atlas V gets an equivalent setup here (ATLAS_V);
  backlit  directional light travelling towards the camera, 25 degrees off axis: dark side and lit rims;
  point    a point light 1.6 bounding radii from the model's centre, between it and the camera.
The sunlit, backlit and point views place the centred model at a fixed generic rotation, its bounding sphere
filling about 90 % of the image height.

Also: forward render time with `ir.render(..., clean=True)` and `clean=False` (medians after a warm-up, in
alternation; the first clean render, which pays the one-time cleaning, is reported on its own), and the exact
feature Jacobian's column cosines and norm ratios against central differences (over half a pixel, 8 render
seeds) on the ISS pose scene (bench_jacobian.jacobian_columns). Writes benchmarks/results/bench_gradients_cad.json
and .md.

    .venv/bin/python benchmarks/bench_gradients_cad.py [--models iss,cubesat,atlas_v]
        [--views sunlit,pose,backlit,point] [--seeds N] [--spp 16] [--fd-spp 256] [--size 128]
        [--pose-size 256] [--fd-budget-s 60] [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import invrender as ir
from bench_jacobian import jacobian_columns
from bench_pose import SETUPS, Setup, centred, random_truth, scene_for
from invrender.diagnostics.gradcheck import smooth_weights
from invrender.scene.pose import so3_exp
from invrender.tasks.pose import pixel_steps

ROOT = Path(__file__).resolve().parent
DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
MODELS = ("iss", "cubesat", "atlas_v")
JACOBIAN_STEP_PX, JACOBIAN_SEEDS = 0.5, 8  # the ISS Jacobian check's FD step (px at level 1) and render seeds
VIEWS = ("sunlit", "pose", "backlit", "point")
FOV_DEG = 30.0
ALBEDO = 0.6
IRRADIANCE = 4.0  # W/m^2, as the pose benchmark's sun
VIEW_ROTATION = (0.35, -0.6, 0.25)  # axis-angle (rad) of the model in the sunlit / backlit / point views
NOISE_TARGET = 0.02

# The Atlas V (30 m tall, bounding radius 15 m) at 60 m: it fills the view about as the ISS does at 190 m.
ATLAS_V = Setup("atlas_v", lambda: ir.load_mesh(DATA / "spacecraft" / "atlas_v.glb"), 60.0, 30.0, 1.5, 0.04, 0.12,
                needs="spacecraft/atlas_v.glb")
POSE_SETUPS = {"iss": SETUPS["iss"], "cubesat": SETUPS["cubesat"], "atlas_v": ATLAS_V}


# ---- scenes -------------------------------------------------------------------------------------------------
def model_path(model: str) -> Path:
    return DATA / "spacecraft" / f"{model}.glb"


def load_model(model: str, normals: str) -> ir.Mesh:
    """The model's mesh, bounding-box centre at the origin (poses rotate it about its centre)."""
    return centred(ir.load_mesh(model_path(model), normals=normals))


def _camera(size: int) -> ir.Camera:
    f = 0.5 * size / math.tan(math.radians(FOV_DEG) / 2)
    return ir.Camera(f, f, size / 2, size / 2, size, size)


def _unit(*v: float) -> torch.Tensor:
    x = torch.tensor(v, dtype=torch.float32)
    return x / x.norm()


def _light(view: str, rho: float, t: torch.Tensor):
    """The view's light: sunlit / backlit directional (irradiance IRRADIANCE), or a point light 1.6 rho from the
    object's centre t [3] (m) giving IRRADIANCE there."""
    if view == "sunlit":  # travels along +z, 35 degrees off: the sun from beside the camera (upper left)
        s = math.sin(math.radians(35))
        return ir.DirectionalLight(_unit(s * math.cos(math.radians(30)), s * math.sin(math.radians(30)),
                                         math.cos(math.radians(35))), IRRADIANCE)
    if view == "backlit":  # travels towards the camera, 25 degrees off axis
        s = math.sin(math.radians(25))
        return ir.DirectionalLight(_unit(-s * math.cos(math.radians(40)), s * math.sin(math.radians(40)),
                                         -math.cos(math.radians(25))), IRRADIANCE)
    r = 1.6 * rho
    return ir.PointLight(t + r * _unit(-0.5, -0.6, -0.6), IRRADIANCE * r * r)


def view_scene(mesh: ir.Mesh, model: str, view: str, size: int, pose_size: int) -> ir.Scene:
    """The scene of one (model, view): camera at the origin, one diffuse object, one light (see the docstring)."""
    if view == "pose":
        setup = POSE_SETUPS[model]
        return scene_for(mesh, setup, pose_size, random_truth(setup, torch.Generator().manual_seed(0)))
    rho = float(mesh.vertices.norm(dim=1).max())
    distance = 1.1 * rho / math.tan(math.radians(FOV_DEG) / 2)
    t = torch.tensor([0.0, 0.0, distance])
    pose = ir.Pose(ir.Rotation.from_axis_angle(VIEW_ROTATION), t)
    return ir.Scene([ir.Object(mesh, ir.Diffuse(ALBEDO), pose)], [_light(view, rho, t)], _camera(size))


@dataclass
class Base:
    """The unperturbed pose of object 0: R0 [3, 3], t0 [3] (m), and FD steps [6] (t: m, then w: rad)."""

    R0: torch.Tensor
    t0: torch.Tensor
    steps: torch.Tensor


def base_of(scene: ir.Scene, step_px: float) -> Base:
    obj = scene.objects[0]
    R0, t0 = obj.pose.R.detach().clone(), obj.pose.translation.detach().clone()
    s = pixel_steps(obj.pose, scene.cameras[0], obj.mesh.vertices.double(), step_px)  # (w, w, w, t, t, t)
    return Base(R0, t0, torch.cat([s[3:], s[:3]]).float())


def place(scene: ir.Scene, base: Base, dt: torch.Tensor, dw: torch.Tensor) -> None:
    """Set object 0's pose to R = exp([dw]x) R0, t = t0 + dt (dt, dw [3]; differentiable in both)."""
    scene.objects[0].pose = ir.Pose(ir.Rotation("matrix", so3_exp(dw) @ base.R0), base.t0 + dt)


# ---- gradients ------------------------------------------------------------------------------------------------
def invrender_autodiff(scene: ir.Scene, base: Base, W: torch.Tensor, spp: int, seed: int,
                       boundary: bool) -> np.ndarray:
    """dL/d(t, w) [6] by one backward pass of ir.render (boundary terms included when `boundary`)."""
    dt, dw = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
    place(scene, base, dt, dw)
    (ir.render(scene, spp=spp, seed=seed, boundary=boundary) * W).sum().backward()
    place(scene, base, torch.zeros(3), torch.zeros(3))
    return torch.cat([dt.grad, dw.grad]).double().numpy()


def central_differences(render: Callable[[ir.Scene, int], torch.Tensor], scene: ir.Scene, base: Base,
                        W: torch.Tensor, seed: int) -> np.ndarray:
    """(L(+h e_k) - L(-h e_k)) / 2h [6] for each pose axis k, both sides rendered with `seed` (common random
    numbers). render(scene, seed) -> image [H, W, 3]."""
    g = np.zeros(6)
    with torch.no_grad():
        for k in range(6):
            losses = []
            for sign in (1.0, -1.0):
                d = torch.zeros(6)
                d[k] = sign * base.steps[k]
                place(scene, base, d[:3], d[3:])
                losses.append(float((render(scene, seed).float() * W).sum(dtype=torch.float64)))
            g[k] = (losses[0] - losses[1]) / (2 * float(base.steps[k]))
    place(scene, base, torch.zeros(3), torch.zeros(3))
    return g


def noise(samples: np.ndarray) -> tuple[float, float]:
    """|se| / |mean| of the translation and rotation 3-vectors of per-seed gradients samples [S, 6]."""
    if len(samples) < 2:
        return math.inf, math.inf
    m, se = samples.mean(0), samples.std(0, ddof=1) / math.sqrt(len(samples))
    return tuple(float(np.linalg.norm(se[i:i + 3]) / max(np.linalg.norm(m[i:i + 3]), 1e-30)) for i in (0, 3))


def seeds_until_quiet(per_seed: Callable[[int], np.ndarray], fixed: int | None, max_seeds: int,
                      budget_s: float) -> np.ndarray:
    """Per-seed gradients [S, 6] for seeds 0, 1, ...: `fixed` of them, or (fixed None) until both noises are
    under NOISE_TARGET, max_seeds are done, or budget_s seconds are spent (at least 4 seeds)."""
    out, start = [], time.perf_counter()
    while True:
        out.append(per_seed(len(out)))
        n = len(out)
        if fixed is not None:
            if n >= fixed:
                break
            continue
        if n >= max_seeds or (n >= 4 and (max(noise(np.stack(out))) < NOISE_TARGET
                                          or time.perf_counter() - start > budget_s)):
            break
    return np.stack(out)


def mitsuba_projective(scene: ir.Scene, base: Base, W: torch.Tensor, spp: int, seeds: int) -> np.ndarray:
    """Mitsuba 3 `direct_projective` dL/d(t, w) [seeds, 6]: the shape's vertices (and normals) moved by a
    differentiable pose, X = X0 + dw x (X0 - t0) + dt (first order in dw: exact for the derivative at dw = 0)."""
    import drjit as dr

    from invrender.backends.mitsuba import load_mitsuba, scene_dict

    mi = load_mitsuba()
    mscene = mi.load_dict(scene_dict(scene, spp, integrator="direct_projective"))
    params = mi.traverse(mscene)
    key, nkey = "object_0.vertex_positions", "object_0.vertex_normals"
    X0 = np.array(params[key], dtype=np.float64).reshape(-1, 3) - base.t0.double().numpy()
    arm = mi.Vector3f(*(X0[:, i] for i in range(3)))  # X0 - t0, detached
    t0 = mi.Vector3f(*base.t0.tolist())
    smooth = nkey in params and len(params[nkey]) > 0
    N0 = np.array(params[nkey], dtype=np.float64).reshape(-1, 3) if smooth else None
    weights = mi.TensorXf(W.numpy())
    out = []
    for seed in range(seeds):
        dt, dw = mi.Vector3f(0.0), mi.Vector3f(0.0)
        dr.enable_grad(dt, dw)
        params[key] = dr.ravel(t0 + arm + dr.cross(dw, arm) + dt)
        if smooth:
            n = mi.Vector3f(*(N0[:, i] for i in range(3)))
            params[nkey] = dr.ravel(n + dr.cross(dw, n))
        params.update()
        image = mi.render(mscene, params, spp=spp, seed=seed, seed_grad=seed + 1000)
        dr.backward(dr.sum(image * weights, axis=None))
        g = [dr.grad(dt), dr.grad(dw)]
        dr.sync_thread()
        out.append([float(v[c][0]) for v in g for c in range(3)])
    return np.array(out)


def mitsuba_available() -> str | None:
    """None when Mitsuba 3's LLVM variant loads, else the reason (its log is quietened to errors)."""
    try:
        from invrender.backends.mitsuba import load_mitsuba

        mi = load_mitsuba()
        mi.set_log_level(mi.LogLevel.Error)  # direct_projective's octree and sample_border notices
        return None
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"


# ---- one row --------------------------------------------------------------------------------------------------
def _rel(g: np.ndarray, ref: np.ndarray) -> float:
    return float(np.linalg.norm(g - ref) / max(np.linalg.norm(ref), 1e-30))


def step_dependent(g: np.ndarray, g_half: np.ndarray) -> bool:
    """Whether central differences at a step [S, 6] and at half that step [S', 6] disagree beyond their noise
    (some component over 4 standard errors apart, and the t or rot 3-vector by more than NOISE_TARGET): the image
    is not linear over the step there (a shadow on a surface the light grazes sweeps many pixels per pixel of
    motion), and the FD at the longer step is no derivative."""
    se = lambda x: x.std(0, ddof=1) / math.sqrt(len(x)) if len(x) > 1 else np.full(6, np.inf)  # noqa: E731
    m, mh = g.mean(0), g_half.mean(0)
    apart = np.abs(m - mh) > 4 * np.hypot(se(g), se(g_half))
    rel = [_rel(m[i:i + 3], mh[i:i + 3]) for i in (0, 3)]
    return bool(apart.any() and max(rel) > NOISE_TARGET)


def summarise(samples: np.ndarray) -> dict:
    """Mean and standard error [6] of per-seed gradients [S, 6], split into translation and rotation."""
    m = samples.mean(0)
    se = samples.std(0, ddof=1) / math.sqrt(len(samples)) if len(samples) > 1 else np.full(6, np.nan)
    return {"t": m[:3].tolist(), "w": m[3:].tolist(), "t_se": se[:3].tolist(), "w_se": se[3:].tolist(),
            "seeds": len(samples)}


def image_rrmse(scene: ir.Scene, spp: int) -> tuple[float, float]:
    """Relative RMSE ||I_ir - I_mi|| / ||I_mi|| of invrender's and Mitsuba's forward images (seed 0, MC noise of
    both included), and the same with the noise taken out: E||a - b||^2 = ||bias||^2 + E||a - a'||^2 / 2
    + E||b - b'||^2 / 2, a' and b' the seed-1 images (0 where the noise explains all of it)."""
    from invrender.backends.mitsuba import render_mitsuba

    with torch.no_grad():
        a, a1 = (ir.render(scene, spp=spp, seed=s).double() for s in (0, 1))
    b, b1 = (render_mitsuba(scene, spp=spp, seed=s).double() for s in (0, 1))
    norm = float(b.norm().clamp_min(1e-30))
    sq = lambda x: float((x * x).sum())  # noqa: E731
    bias2 = sq(a - b) - 0.5 * (sq(a - a1) + sq(b - b1))
    return math.sqrt(sq(a - b)) / norm, math.sqrt(max(bias2, 0.0)) / norm


def gradient_row(model: str, view: str, scene: ir.Scene, args: argparse.Namespace) -> dict:
    """Every gradient of one (model, view) and their errors against Mitsuba's FD (see the module docstring)."""
    from invrender.backends.mitsuba import render_mitsuba

    cam = scene.cameras[0]
    W = smooth_weights((cam.height, cam.width, 3))
    base = base_of(scene, args.step_px)
    spp, row = args.spp, {"model": model, "view": view, "size": cam.width, "spp": args.spp,
                          "fd_spp": args.fd_spp, "steps": base.steps.tolist()}
    clock = time.perf_counter()
    total = np.stack([invrender_autodiff(scene, base, W, spp, s, True) for s in range(args.ad_seeds)])
    interior = np.stack([invrender_autodiff(scene, base, W, spp, s, False) for s in range(args.ad_seeds)])
    row["seconds_autodiff"] = time.perf_counter() - clock
    clock = time.perf_counter()
    own = seeds_until_quiet(lambda s: central_differences(
        lambda sc, seed: ir.render(sc, spp=args.fd_spp, seed=seed), scene, base, W, s),
        args.seeds, args.max_seeds, args.fd_budget_s)
    half = base_of(scene, args.step_px / 2)
    own_half = seeds_until_quiet(lambda s: central_differences(
        lambda sc, seed: ir.render(sc, spp=args.fd_spp, seed=seed), scene, half, W, s),
        args.seeds, args.max_seeds, args.fd_budget_s)
    row["seconds_own_fd"] = time.perf_counter() - clock
    row.update(autodiff=summarise(total), interior=summarise(interior), boundary=summarise(total - interior),
               own_fd=summarise(own), own_fd_half=summarise(own_half))
    row["step_dependent"] = step_dependent(own, own_half)
    ref_base = half if row["step_dependent"] else base  # a step short enough that the FD is a derivative
    row["fd_step_px"] = args.step_px / 2 if row["step_dependent"] else args.step_px
    if args.mitsuba_error is None:
        clock = time.perf_counter()
        mfd = seeds_until_quiet(lambda s: central_differences(
            lambda sc, seed: render_mitsuba(sc, spp=args.fd_spp, seed=seed), scene, ref_base, W, s),
            args.seeds, args.max_seeds, args.fd_budget_s)
        row["seconds_mitsuba_fd"] = time.perf_counter() - clock
        clock = time.perf_counter()
        proj = mitsuba_projective(scene, base, W, spp, args.ad_seeds)
        row["seconds_mitsuba_projective"] = time.perf_counter() - clock
        row.update(mitsuba_fd=summarise(mfd), mitsuba_projective=summarise(proj),
                   **dict(zip(("image_rrmse", "image_bias"), image_rrmse(scene, args.fd_spp))))
        ref = mfd.mean(0)
        row["noise"] = dict(zip(("t", "w"), noise(mfd)))
        row["noise_ok"] = max(row["noise"].values()) < NOISE_TARGET
        own_ref = own_half if row["step_dependent"] else own
        for name, g in (("autodiff", total), ("interior", interior), ("own_fd", own_ref),
                        ("mitsuba_projective", proj)):
            m = g.mean(0)
            row[f"err_{name}"] = {"t": _rel(m[:3], ref[:3]), "w": _rel(m[3:], ref[3:])}
    own_ref = (own_half if row["step_dependent"] else own).mean(0)
    row["err_autodiff_vs_own_fd"] = {"t": _rel(total.mean(0)[:3], own_ref[:3]),
                                     "w": _rel(total.mean(0)[3:], own_ref[3:])}
    row["own_noise"] = dict(zip(("t", "w"), noise(own_half if row["step_dependent"] else own)))
    return row


# ---- forward time ---------------------------------------------------------------------------------------------
def forward_times(model: str, scene: ir.Scene, spp: int, repeats: int) -> dict:
    """Forward render time (s) of `scene` with clean=False and clean=True: the first render of each (one-time
    work: BVH builds, and for clean=True the mesh cleaning; call this before anything else renders the mesh),
    then the medians of `repeats` renders in alternation."""
    from invrender.scene.cleaning import clean_mesh

    def once(clean: bool) -> float:
        t = time.perf_counter()
        with torch.no_grad():
            ir.render(scene, spp=spp, seed=0, clean=clean)
        return time.perf_counter() - t

    first_raw, first_clean = once(False), once(True)
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeats):
        for clean in (False, True):
            times[clean].append(once(clean))
    report = clean_mesh(scene.objects[0].mesh).report  # cached by now: free
    med_raw, med_clean = statistics.median(times[False]), statistics.median(times[True])
    return {"model": model, "size": scene.cameras[0].width, "spp": spp, "repeats": repeats,
            "first_raw_s": first_raw, "first_clean_s": first_clean, "raw_s": med_raw, "clean_s": med_clean,
            "ratio": med_clean / med_raw, "cleaning": str(report)}


# ---- output ---------------------------------------------------------------------------------------------------
def machine() -> str:
    return (f"{platform.node()} {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
            f"torch {torch.__version__}, {torch.get_num_threads()} threads").replace("  ", " ")


def git_state() -> str:
    """HEAD's hash, and the files with uncommitted changes under src/ (the renderer measured) with a hash of
    their diff. Taken when the run starts, when the modules are imported."""
    def git(*a: str) -> str:
        try:
            return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        except Exception:
            return ""

    head = git("rev-parse", "HEAD").strip() or "unknown"
    dirty = git("status", "--porcelain", "--", str(ROOT.parent / "src"))
    files = [line[3:] for line in dirty.splitlines() if len(line) > 3]
    digest = hashlib.sha1(git("diff", "HEAD", "--", str(ROOT.parent / "src")).encode()).hexdigest()[:10]
    return head + (f" + uncommitted changes in {', '.join(files)} (diff sha1 {digest})" if files else "")


def _vec(v: list[float]) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


def _pct(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def _step(row: dict) -> str:
    """The reference FDs' step, and the own FD at the step and half of it (rot) where they disagree."""
    if not row.get("step_dependent"):
        return f"{row['fd_step_px']:g} px"
    return (f"{row['fd_step_px']:g} px (rot {_vec(row['own_fd']['w'])} vs {_vec(row['own_fd_half']['w'])}; "
            f"t {_vec(row['own_fd']['t'])} vs {_vec(row['own_fd_half']['t'])})")


def ad_noise(row: dict, q: str) -> float:
    """|se| / |g_FD| of the autodiff 3-vector q ("t" or "w") over its seeds: the error it would show if unbiased."""
    se = np.array(row["autodiff"][q + "_se"])
    return float(np.linalg.norm(se) / max(np.linalg.norm(row["mitsuba_fd"][q]), 1e-30))


def gradient_lines(rows: list[dict]) -> list[str]:
    lines = ["| model | view | px | q | invrender AD (interior + boundary) | own FD | Mitsuba FD +- se (seeds) | "
             "Mitsuba direct_projective | err AD | AD noise | err own FD | err proj. | FD noise |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for q, label in (("t", "t"), ("w", "rot")):
            ad = f"{_vec(r['autodiff'][q])} = {_vec(r['interior'][q])} + {_vec(r['boundary'][q])}"
            o = r["own_fd_half" if r.get("step_dependent") else "own_fd"]
            own = f"{_vec(o[q])} ({o['seeds']})"
            if "mitsuba_fd" in r:
                m = r["mitsuba_fd"]
                mfd = f"{_vec(m[q])} +- {_vec(m[q + '_se'])} ({m['seeds']})"
                proj = _vec(r["mitsuba_projective"][q])
                errs = [_pct(r[f"err_{k}"][q]) for k in ("autodiff", "own_fd", "mitsuba_projective")]
                errs.insert(1, _pct(ad_noise(r, q)))
                nz = _pct(r["noise"][q]) + ("" if r["noise"][q] < NOISE_TARGET else " (over 2 %)")
            else:
                mfd, proj, errs, nz = "n/a", "n/a", ["n/a"] * 4, "n/a"
            lines.append(f"| {r['model']} | {r['view']} | {r['size']} | {label} | {ad} | {own} | {mfd} | {proj} | "
                         f"{' | '.join(errs)} | {nz} |")
    return lines


def markdown(meta: dict, rows: list[dict], forward: list[dict], jacobian: dict | None) -> str:
    lines = [f"# CAD gradients ({meta['date']})", "", f"- machine: {meta['machine']}", f"- commit: {meta['commit']}",
             f"- command: `{meta['command']}`", f"- settings: {json.dumps(meta['settings'])}",
             f"- wall time: {meta['wall_seconds']:.0f} s", "",
             "L = sum(W * image), W = smooth_weights; gradients in the camera frame: t (per m) and a left rotation "
             "exp([w]x) R (per rad). err = |g - g_FD| / |g_FD| of the 3-vector against Mitsuba's central "
             "differences; AD noise and FD noise = |se| / |g_FD| of the autodiff and of Mitsuba's FD. AD and Mitsuba's "
             "direct_projective: mean over "
             f"{meta['settings']['ad_seeds']} seeds. Seeds of the FDs in parentheses.", ""]
    lines += gradient_lines(rows)
    extra = [f"| {r['model']} | {r['view']} | {_pct(r.get('image_rrmse'))} / {_pct(r.get('image_bias'))} | "
             f"{_step(r)} | "
             f"{_pct(r['err_autodiff_vs_own_fd']['t'])} | {_pct(r['err_autodiff_vs_own_fd']['w'])} | "
             f"{_pct(r['own_noise']['t'])} / {_pct(r['own_noise']['w'])} | "
             f"{r['seconds_autodiff']:.0f} / {r['seconds_own_fd']:.0f} / {r.get('seconds_mitsuba_fd', 0):.0f} |"
             for r in rows]
    lines += ["", "Forward images (FD spp, relative RMSE invrender vs Mitsuba: seed 0 with the MC noise of both, and "
              "with the noise taken out using seed 1), the FD step, autodiff against invrender's own FD, the own FD's "
              "noise, and the time of each part:", "",
              "| model | view | image rRMSE / without noise | FD step (own FD at 1 and 1/2 step) | "
              "err AD vs own FD (t) | (rot) | own FD noise t / rot | seconds AD / own FD / Mitsuba FD |",
              "|---|---|---|---|---|---|---|---|"] + extra
    if forward:
        lines += ["", "Forward render time (s), `ir.render(..., clean=...)`, no gradient; medians in alternation after "
                  "the first render of each (which builds the BVH; the first clean render also cleans the mesh):", "",
                  "| model | px | spp | first raw | first clean (cleaning) | raw | clean | clean / raw | cleaning |",
                  "|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {f['model']} | {f['size']} | {f['spp']} | {f['first_raw_s']:.3f} | {f['first_clean_s']:.3f} | "
                  f"{f['raw_s']:.3f} | {f['clean_s']:.3f} | {f['ratio']:.2f} | {f['cleaning']} |" for f in forward]
    if jacobian is not None:
        s = jacobian["settings"]
        lines += ["", f"Exact feature Jacobian vs central differences, ISS pose scene ({s['size']} px, level "
                  f"{s['level']}, {s['spp']} spp, FD over {s.get('step_px', 1)} px, mean over "
                  f"{s.get('render_seeds', 1)} render seeds; bench_jacobian.jacobian_columns):", "",
                  "| axis | " + " | ".join(jacobian["axes"]) + " |", "|---" * (1 + len(jacobian["axes"])) + "|",
                  "| cosine | " + " | ".join(f"{c:.3f}" for c in jacobian["cosine"]) + " |",
                  "| norm ratio | " + " | ".join(f"{c:.3f}" for c in jacobian["norm_ratio"]) + " |"]
    lines += [""] + [f"- {m}" for m in meta["notes"]]
    return "\n".join(lines) + "\n"


# ---- main -----------------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--views", default=",".join(VIEWS))
    ap.add_argument("--seeds", type=int, default=None,
                    help="FD seeds per renderer and row (default: until the FD noise is under 2 %%)")
    ap.add_argument("--max-seeds", type=int, default=32)
    ap.add_argument("--fd-budget-s", type=float, default=60.0,
                    help="with the default --seeds: stop adding seeds to one FD after this many seconds")
    ap.add_argument("--ad-seeds", type=int, default=8, help="seeds of the autodiff gradients")
    ap.add_argument("--spp", type=int, default=16, help="samples per pixel of the autodiff renders")
    ap.add_argument("--fd-spp", type=int, default=256,
                    help="samples per pixel of the FD renders (their noise falls as 1 / sqrt(spp), their time "
                         "more slowly: per-render overheads dominate at 16 spp)")
    ap.add_argument("--size", type=int, default=128, help="image side (px) of the sunlit, backlit and point views")
    ap.add_argument("--pose-size", type=int, default=256, help="image side (px) of the pose view")
    ap.add_argument("--step-px", type=float, default=1.0, help="FD step: image motion in pixels per pose axis")
    ap.add_argument("--normals", default="file", choices=("file", "smooth", "flat"), help="ir.load_mesh normals")
    ap.add_argument("--repeats", type=int, default=5, help="timed forward renders per setting")
    ap.add_argument("--no-jacobian", action="store_true", help="skip the ISS exact-Jacobian check")
    ap.add_argument("--quick", action="store_true", help="smoke run: 64 px, 2 seeds, one view per model")
    ap.add_argument("--out", default=str(ROOT / "results"))
    args = ap.parse_args(argv)
    if args.quick:
        args.size = args.pose_size = 64
        args.seeds, args.repeats, args.fd_spp = 2, 2, args.spp
        args.views = args.views.split(",")[0] if args.views != ",".join(VIEWS) else "sunlit"
    for name, allowed in (("models", MODELS), ("views", VIEWS)):
        bad = [v for v in getattr(args, name).split(",") if v not in allowed]
        if bad:
            ap.error(f"--{name}: unknown {bad}; expected names from {list(allowed)}")
    if args.seeds is not None and args.seeds < 2:
        ap.error("--seeds: at least 2 (the standard error needs them)")
    return args


def run(args: argparse.Namespace) -> tuple[list[dict], list[dict], dict | None, list[str]]:
    """(gradient rows, forward times, Jacobian check, notes) of the requested models and views."""
    args.mitsuba_error = mitsuba_available()
    notes = [] if args.mitsuba_error is None else [f"Mitsuba unavailable, its columns are n/a: {args.mitsuba_error}"]
    rows, forward, jacobian = [], [], None
    for model in args.models.split(","):
        if not model_path(model).is_file():
            notes.append(f"{model}: skipped, {model_path(model)} is absent (the shared data folder is not here)")
            print(notes[-1], flush=True)
            continue
        mesh = load_model(model, args.normals)
        views = args.views.split(",")
        first = view_scene(mesh, model, views[0], args.size, args.pose_size)
        forward.append(forward_times(model, first, args.spp, args.repeats))
        print(json.dumps(forward[-1]), flush=True)
        for view in views:
            clock = time.perf_counter()
            row = gradient_row(model, view, view_scene(mesh, model, view, args.size, args.pose_size), args)
            row["seconds"] = time.perf_counter() - clock
            rows.append(row)
            print("\n".join(gradient_lines([row])[2:]), f"  [{row['seconds']:.0f} s]", flush=True)
            if "noise_ok" in row and not row["noise_ok"]:
                notes.append(f"{model} {view}: Mitsuba's FD noise is over 2 % after {row['mitsuba_fd']['seeds']} "
                             f"seeds (t {_pct(row['noise']['t'])}, rot {_pct(row['noise']['w'])})")
    if not args.no_jacobian and "iss" in args.models.split(","):
        size = args.pose_size
        # half a pixel (a one-pixel FD is a secant across the ISS's struts) and the seeds its noise needs
        res = jacobian_columns("iss", size=size, level=1, spp=8, step_px=JACOBIAN_STEP_PX, render_seeds=JACOBIAN_SEEDS)
        if res is None:
            notes.append("ISS Jacobian check skipped: the ISS model is absent")
        else:
            jacobian = {**res, "settings": {"size": size, "level": 1, "spp": 8, "seed": 0,
                                            "step_px": JACOBIAN_STEP_PX, "render_seeds": JACOBIAN_SEEDS}}
            print(json.dumps(jacobian), flush=True)
    return rows, forward, jacobian, notes


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    start, commit = time.perf_counter(), git_state()
    command = " ".join([".venv/bin/python", "benchmarks/bench_gradients_cad.py", *(sys.argv[1:] if argv is None
                                                                                   else argv)])
    settings = {k: v for k, v in vars(args).items() if k != "out"}
    rows, forward, jacobian, notes = run(args)
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine(),
            "commit": commit, "command": command, "settings": settings,
            "wall_seconds": time.perf_counter() - start, "notes": notes}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_gradients_cad.json").write_text(json.dumps({**meta, "rows": rows, "forward": forward,
                                                              "jacobian": jacobian}, indent=2) + "\n")
    text = markdown(meta, rows, forward, jacobian)
    (out / "bench_gradients_cad.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
