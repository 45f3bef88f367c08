"""Wide-basin pose starts: a multi-start search over all rotations, each placed by the image, ranked by a cheap
residual at a coarse pyramid level, the best few refined by Levenberg-Marquardt.

With no starting pose (or one tens of degrees off) the solver's basin does not reach the truth. The search

1. draws N rotations R_i spread evenly over SO(3): a super-Fibonacci spiral of unit quaternions (Alexa 2022),
   q_i = (r sin α_i, r cos α_i, r' sin β_i, r' cos β_i), s = i + ½, r = √(s/N), r' = √(1 − s/N),
   α_i = 2π s / √2, β_i = 2π s / ψ, ψ⁴ = ψ + 4. N balls of radius θ, N (θ − sin θ) / π = 1, have the volume of
   SO(3) (N = 512: θ = 19°); measured over 2000 probes, no rotation is more than 28° from the nearest of the 512
   (34° for 512 random ones, mean 15° against 17°);
2. places each where the image says the object is: rendered once at a reference depth d₀ on the optical axis,
   the lit pixels of rotation i cover A_i pixels around a centroid offset o_i from the principal point; the
   observed image's lit pixels cover A with centroid u. Apparent areas scale as 1/d², so
   d_i = d₀ √(A_i / A), and the origin projects to p_i = u − o_i d₀ / d_i, t_i = d_i K⁻¹ (p_i, 1);
3. renders every placed candidate and ranks them by the cost ‖f_ℓ(I_i) − f_ℓ(I)‖² of blurred intensities at
   pyramid level ℓ (2^ℓ times fewer pixels; by default the coarsest at which the object spans 32 pixels);
4. screens the `screen` best with a short Levenberg-Marquardt solve at level ℓ alone (`screen_iters` steps) and
   ranks them by the relative image residual ‖I(x) − I‖² / ‖I‖² (`relative_residual`): a coarse cost of an
   unrefined start does not tell a start 20° off the truth from a near-symmetric flip (the procedural satellite:
   the start 22° off ranked 26th of 512 by coarse cost, flips 160-180° off first; after 4 coarse steps its
   residual was 0.011 against 0.05 for the next and 0.13 for the best flip). 64 are screened: at 48 px the
   start that succeeds ranked 31st, too close to a smaller cut for other CPUs' rounding;
5. refines the `keep` best from level ℓ − 1 down to 0 and returns the one with the smallest residual.

Lit pixels are those brighter than `threshold` times the observed image's brightest, in the renders and in the
image alike, so a side the light leaves dark counts in neither. A rotation whose view shows no lit pixel at d₀
is skipped.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from tqdm.auto import tqdm

from ..backends.base import RendererBackend
from ..features import make_features
from ..features.base import luminance
from ..scene.camera import Camera
from ..scene.mesh import Mesh
from ..scene.pose import Pose, Rotation, quaternion_to_matrix
from .pose import PoseResult, check_reference, estimate_pose, relative_residual

PSI = 1.533751168755204288118041  # the real root > 1 of ψ⁴ = ψ + 4 (the spiral's second frequency)
MAX_BATCH_SAMPLES = 1 << 22       # camera samples per batched render of candidates


def super_fibonacci_rotations(n: int) -> torch.Tensor:
    """N rotation matrices [N, 3, 3] (float64) spread evenly over SO(3): the super-Fibonacci spiral of the module
    docstring (step 1)."""
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"rotations: expected an integer >= 1, got {n!r}")
    s = torch.arange(n, dtype=torch.float64) + 0.5
    r, r_ = torch.sqrt(s / n), torch.sqrt(1 - s / n)
    alpha, beta = 2 * math.pi * s / math.sqrt(2.0), 2 * math.pi * s / PSI
    q = torch.stack([r * torch.sin(alpha), r * torch.cos(alpha), r_ * torch.sin(beta), r_ * torch.cos(beta)], -1)
    return quaternion_to_matrix(q)


def covering_angle_deg(n: int) -> float:
    """The angle θ (deg) with N (θ − sin θ) / π = 1, at which N balls have the volume of SO(3) (the fraction within
    θ of a rotation is (θ − sin θ) / π): a lower bound of the largest distance from any rotation to the nearest
    of N, which an even set exceeds by about half."""
    lo, hi = 0.0, math.pi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if n * (mid - math.sin(mid)) / math.pi < 1 else (lo, mid)
    return math.degrees(hi)


def lit_mask(image: torch.Tensor, level: float) -> torch.Tensor:
    """Pixels of images [..., H, W, C] whose luminance exceeds `level` (linear radiance): [..., H, W] bool."""
    return luminance(image) > level


def _render_chunks(backend: RendererBackend, poses: Pose, progress: tqdm | None) -> torch.Tensor:
    """The backend's images [N, H, W, C] of a batched pose [N], in batches of at most MAX_BATCH_SAMPLES
    camera samples."""
    N = poses.batch_size
    spp = getattr(backend, "spp", 1)
    chunk = max(1, MAX_BATCH_SAMPLES // max(1, backend.width * backend.height * spp))
    images = []
    for k in range(0, N, chunk):
        images.append(backend.render(Pose(Rotation("matrix", poses.R[k:k + chunk]), poses.translation[k:k + chunk])))
        if progress is not None:
            progress.update(min(chunk, N - k))
    return torch.cat(images)


def camera_to_world(camera: Camera, R_c: torch.Tensor, t_c: torch.Tensor) -> Pose:
    """Object-to-world poses [N] (or one, unbatched) from object-to-camera R_c [N, 3, 3], t_c [N, 3]: R = R_wc⁻¹ R_c,
    t = R_wc⁻¹ (t_c − t_wc) for the camera's world-to-camera (R_wc, t_wc)."""
    Rwc, twc = camera.R.detach().double(), camera.t.detach().double()
    return Pose(Rotation("matrix", Rwc.T @ R_c), (t_c - twc) @ Rwc)


def reference_depth(camera: Camera, radius: float) -> float:
    """d₀ = 4 ρ max(f_x / W, f_y / H): the depth at which an object of radius ρ spans about half the image."""
    return 4 * radius * max(float(camera.fx) / camera.width, float(camera.fy) / camera.height)


def coarse_level(image: torch.Tensor, threshold: float = 0.05, pixels: int = 32) -> int:
    """The pyramid level ℓ of the ranking and screening: the coarsest at which the lit pixels of `image`
    [H, W, C] still span `pixels` or more (2^ℓ ≤ extent / pixels; 0 for a small object). Coarser was not
    discriminative: the procedural satellite spanning 30 px was found at ℓ = 0 and lost (a 180° flip) at ℓ = 1."""
    lit = lit_mask(image, threshold * float(luminance(image).max()))
    if not bool(lit.any()):
        return 0
    rows, cols = torch.nonzero(lit.any(1))[:, 0], torch.nonzero(lit.any(0))[:, 0]
    extent = max(int(rows[-1] - rows[0]) + 1, int(cols[-1] - cols[0]) + 1)
    return max(0, int(math.floor(math.log2(extent / pixels)))) if extent >= pixels else 0


def place_candidates(backend: RendererBackend, image: torch.Tensor, rotations: torch.Tensor, camera: Camera,
                     radius: float, threshold: float = 0.05,
                     progress: tqdm | None = None) -> tuple[Pose, torch.Tensor]:
    """Step 2 of the module docstring: object-to-world poses [N] (float64) with the rotations R_i [N, 3, 3]
    (object-to-camera orientations) placed where the observed `image` [H, W, C] shows the object, and a mask
    [N] bool of the rotations whose view at d₀ shows lit pixels. radius: the object's radius about its origin
    (scene units), which fixes d₀ (the object spanning half the image)."""
    level = threshold * float(luminance(image).max())
    observed = lit_mask(image, level)
    A = float(observed.sum())
    if A == 0 or level <= 0:
        raise ValueError("image: no pixel is brighter than the background; the object is not in view")
    H, W = observed.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5, torch.arange(W, dtype=torch.float64) + 0.5,
                          indexing="ij")
    centroid = torch.stack([(u * observed).sum(), (v * observed).sum()]) / A
    fx, fy, cx, cy = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    d0 = reference_depth(camera, radius)
    N = rotations.shape[0]
    t0 = torch.tensor([0.0, 0.0, d0], dtype=torch.float64).expand(N, 3)
    masks = lit_mask(_render_chunks(backend, camera_to_world(camera, rotations, t0), progress), level)   # [N, H, W]
    A_i = masks.sum((1, 2)).to(torch.float64)
    valid = A_i > 0
    o_i = torch.stack([(u * masks).sum((1, 2)), (v * masks).sum((1, 2))], -1) / A_i.clamp_min(1)[:, None] \
        - torch.tensor([cx, cy], dtype=torch.float64)
    d_i = d0 * torch.sqrt(A_i.clamp_min(1) / A)
    p_i = centroid - o_i * (d0 / d_i)[:, None]                           # where the origin projects [N, 2]
    t_c = torch.stack([(p_i[:, 0] - cx) / fx, (p_i[:, 1] - cy) / fy, torch.ones(N, dtype=torch.float64)], -1)
    return camera_to_world(camera, rotations, t_c * d_i[:, None]), valid


@dataclass
class MultiStartResult:
    """pose: the best refined pose; result: its PoseResult; residual: its relative image residual; candidates:
    rotations searched; ranked: (candidate index, coarse cost) of the refined starts, best first, with each
    refinement's residual and message; renders: all views rendered (search and refinements); seconds."""

    pose: Pose
    result: PoseResult
    residual: float
    candidates: int
    renders: int
    seconds: float
    ranked: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"pose": self.pose.to_json(), "residual": self.residual, "candidates": self.candidates,
                "renders": self.renders, "seconds": self.seconds, "ranked": self.ranked}


def multistart_pose(backend: RendererBackend, image: torch.Tensor, camera: Camera, mesh: Mesh,
                    rotations: int = 512, screen: int = 64, screen_iters: int = 4, keep: int = 2,
                    level: int | None = None,
                    features: str = "intensity", threshold: float = 0.05, max_iters: int = 10,
                    blur_sigma: float = 2.0, progress: bool = True, truth: Pose | None = None,
                    **solve_options) -> MultiStartResult:
    """The pose of the backend's object in `image` [H, W, C] (linear radiance) with no starting pose (module
    docstring). camera: the backend's camera (intrinsics, extrinsics); mesh: the object's mesh (its radius fixes
    the reference depth). rotations: N of the super-Fibonacci set; screen, screen_iters: the candidates screened
    by a short solve at `level` and its trial steps; keep: the screened starts refined to level 0; level: the
    pyramid level of the ranking and the screening (None: `coarse_level` of the image); features, max_iters
    (per refinement level), blur_sigma, truth and solve_options: passed to `estimate_pose`. Raises ValueError
    naming the argument."""
    if not (isinstance(screen, int) and 1 <= screen <= rotations):
        raise ValueError(f"screen: expected an integer in [1, rotations = {rotations}], got {screen!r}")
    if not (isinstance(keep, int) and 1 <= keep <= screen):
        raise ValueError(f"keep: expected an integer in [1, screen = {screen}], got {keep!r}")
    if level is not None and not (isinstance(level, int) and level >= 0):
        raise ValueError(f"level: expected None or an integer >= 0, got {level!r}")
    if not 0 < threshold < 1:
        raise ValueError(f"threshold: expected a fraction in (0, 1) of the brightest pixel, got {threshold}")
    image = check_reference(image, backend)
    level = coarse_level(image, threshold) if level is None else level
    start = time.perf_counter()
    R = super_fibonacci_rotations(rotations)
    radius = float(mesh.vertices.detach().double().norm(dim=1).max())
    bar = tqdm(total=2 * rotations, desc="multi-start", disable=not progress, leave=False)
    poses, valid = place_candidates(backend, image, R, camera, radius, threshold, bar)
    ranking = make_features("intensity", level=level, blur_sigma=blur_sigma)
    ranking.set_reference(image)
    cost = ((ranking(_render_chunks(backend, poses, bar)) - ranking.reference()) ** 2).sum(1).to(torch.float64)
    bar.close()
    cost[~valid] = math.inf
    order = [int(k) for k in torch.argsort(cost)[:screen] if bool(valid[k])]
    if not order:
        raise ValueError("image: no rotation of the model shows lit pixels from this camera and light")
    renders = 2 * rotations
    options = dict(features=features, blur_sigma=blur_sigma, progress=False, truth=truth, camera=camera,
                   mesh=mesh, **solve_options)
    dtype = mesh.vertices.dtype

    def solve(x0: Pose, pyramid: tuple[int, ...], iters: int) -> tuple[float, PoseResult]:
        nonlocal renders
        res = estimate_pose(backend, reference_image=image, init_pose=x0, max_iters=iters, pyramid=pyramid,
                            **options)
        renders += res.renders + 1
        return relative_residual(backend.render(res.pose)[0], image), res

    screened = []
    for k in tqdm(order, desc="screening", disable=not progress, leave=False):
        x0 = Pose(Rotation("matrix", poses.R[k].to(dtype)), poses.translation[k].to(dtype))
        rho, res = solve(x0, (level,), screen_iters)
        screened.append((rho, k, res))
    screened.sort(key=lambda s: s[0])
    best, ranked = None, []
    for rho0, k, res0 in screened[:keep]:
        rho, res = solve(res0.pose, tuple(range(level - 1, -1, -1)) or (0,), max_iters)
        ranked.append({"candidate": k, "coarse_cost": float(cost[k]), "screened_residual": rho0, "residual": rho,
                       "message": res.message})
        if best is None or rho < best[0]:
            best = (rho, res)
    rho, res = best
    return MultiStartResult(pose=res.pose, result=res, residual=rho, candidates=rotations, renders=renders,
                            seconds=time.perf_counter() - start, ranked=ranked)
