"""`ir.gradcheck`: the renderer's autodiff gradient (interior and boundary terms reported apart) against
central finite differences with common random numbers, as mean +- standard error over several seeds.

Loss: L(theta) = sum_p w_p . I_p(theta) with a fixed weight image w (random by default, so that every pixel's
derivative counts). For each seed s: g_AD(s) = dL/dtheta from one backward pass, g_FD(s) = (L(theta + h e_k; s) -
L(theta - h e_k; s)) / 2h with the same seed on both sides (common random numbers). The verdict compares the
seed means with z = |mean_AD - mean_FD| / sqrt(se_AD^2 + se_FD^2).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ..render.derivatives import render_derivatives
from ..render.render import render
from ..scene.checks import as_real
from ..scene.scene import Scene


@dataclass
class GradcheckResult:
    parameter: str
    autodiff: list[float]  # mean over seeds, per component
    autodiff_se: list[float]
    interior: list[float]
    boundary: list[float]
    finite_difference: list[float]
    finite_difference_se: list[float]
    z: list[float]
    relative_error: list[float]
    passed: bool
    seeds: int
    spp: int
    step: float

    def to_json(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        rows = [f"gradcheck {self.parameter}: {'PASS' if self.passed else 'FAIL'} ({self.seeds} seeds, {self.spp} spp,"
                f" h={self.step:g})", "  k   autodiff (interior + boundary)        finite differences      z    rel"]
        for k in range(len(self.autodiff)):
            rows.append(f"  {k}  {self.autodiff[k]:+11.4g} +- {self.autodiff_se[k]:.2g} ({self.interior[k]:+.4g} "
                        f"{self.boundary[k]:+.4g})  "
                        f"{self.finite_difference[k]:+11.4g} +- {self.finite_difference_se[k]:.2g}  "
                        f"{self.z[k]:5.2f}  {self.relative_error[k]:6.2%}")
        return "\n".join(rows)


def smooth_weights(shape: torch.Size, cycles: int = 3, seed: int = 1234) -> torch.Tensor:
    """A fixed smooth random weight image [..., H, W, C] in [0, 1]: a few random sinusoids of at most `cycles`
    periods across the image. Smooth weights keep L(theta) smooth at the pixel scale, so that central
    differences with steps of a pixel's motion estimate dL/dtheta (white-noise weights make L kinked at every
    pixel border an edge crosses, and finite differences then disagree with any exact derivative)."""
    gen = torch.Generator().manual_seed(seed)
    H, W = shape[-3], shape[-2]
    y, x = torch.meshgrid(torch.arange(H) / H, torch.arange(W) / W, indexing="ij")
    w = torch.zeros(*shape)
    for _ in range(6):
        f = (torch.rand(2, generator=gen) * 2 - 1) * cycles
        phase = torch.rand(shape[-1], generator=gen) * 6.2832
        w = w + torch.cos(6.2832 * (f[0] * x + f[1] * y)[..., None] + phase) / 6
    return 0.5 + 0.5 * w


def _loss(scene: Scene, weights: torch.Tensor, spp: int, seed: int, boundary: bool, **kw) -> torch.Tensor:
    return (render(scene, spp=spp, seed=seed, boundary=boundary, **kw) * weights).sum()


def gradcheck(scene: Scene, parameter: str, integrator: str = "direct", spp: int = 64, seeds: int = 4,
              step: float | None = None, weights: torch.Tensor | None = None, z_max: float = 4.0,
              rel_tol: float = 0.02, out: str | Path | None = None, **render_kw) -> GradcheckResult:
    """Compare d(sum w * render)/d(parameter) by autodiff and by central differences.

    parameter: a name of scene.parameters(). step: FD step h in the parameter's units (default 1e-2 times
    max(1, |theta|)). A component passes when z <= z_max or its relative error <= rel_tol. With `out`, writes
    gradcheck.json and gradcheck.png (per-pixel derivative images, FD next to autodiff, for each component).
    """
    params = scene.parameters()
    if parameter not in params:
        raise ValueError(f"parameter: {parameter!r} is not a scene parameter; expected one of {sorted(params)}")
    if not isinstance(seeds, int) or isinstance(seeds, bool) or seeds < 2:
        raise ValueError(f"seeds: expected an integer >= 2 (the standard error needs them), got {seeds!r}")
    if step is not None and not as_real(step, "step") > 0:
        raise ValueError(f"step: expected a finite step > 0, got {step!r}")
    if out is not None and integrator != "direct":
        raise ValueError(f"out: the derivative images are drawn in forward mode, which integrator={integrator!r} "
                         "does not have; leave out out= (the numbers are checked all the same)")
    render_kw = dict(render_kw, integrator=integrator)
    theta = params[parameter]
    if theta.numel() > 64:
        raise ValueError(f"parameter: {parameter!r} has {theta.numel()} entries; gradcheck checks at most 64 "
                         "(check a texel or vertex through a smaller tensor)")
    base = theta.detach().clone()
    h = step if step is not None else 1e-2 * max(1.0, float(base.abs().max()))
    probe = render(scene, spp=1, seed=0, boundary=False, **render_kw)
    if weights is None:
        weights = smooth_weights(probe.shape)
    if weights.shape != probe.shape:
        raise ValueError(f"weights: expected shape {list(probe.shape)}, got {list(weights.shape)}")
    ad, ad_int, fd = [], [], []
    fd_images = torch.zeros(base.numel(), *probe.shape)
    was = theta.requires_grad
    try:
        for s in range(seeds):
            for boundary, store in ((True, ad), (False, ad_int)):
                theta.grad = None
                with torch.no_grad():
                    theta.copy_(base)
                theta.requires_grad_(True)
                _loss(scene, weights, spp, s, boundary, **render_kw).backward()
                store.append(theta.grad.detach().reshape(-1).clone())
            g = torch.zeros(base.numel())
            with torch.no_grad():
                for k in range(base.numel()):
                    e = torch.zeros(base.numel())
                    e[k] = h
                    theta.copy_(base + e.reshape(base.shape))
                    plus = render(scene, spp=spp, seed=s, **render_kw)
                    theta.copy_(base - e.reshape(base.shape))
                    minus = render(scene, spp=spp, seed=s, **render_kw)
                    diff = (plus - minus) / (2 * h)
                    fd_images[k] += diff / seeds
                    g[k] = (diff * weights).sum()
            fd.append(g)
    finally:
        with torch.no_grad():
            theta.copy_(base)
        theta.grad = None
        theta.requires_grad_(was)
    AD, AI, FD = torch.stack(ad), torch.stack(ad_int), torch.stack(fd)
    n = float(seeds) ** 0.5
    m_ad, m_fd = AD.mean(0), FD.mean(0)
    se_ad, se_fd = AD.std(0) / n, FD.std(0) / n
    z = (m_ad - m_fd).abs() / torch.sqrt(se_ad**2 + se_fd**2).clamp_min(1e-12)
    rel = (m_ad - m_fd).abs() / m_fd.abs().clamp_min(1e-12)
    ok = (z <= z_max) | (rel <= rel_tol)
    result = GradcheckResult(parameter, m_ad.tolist(), se_ad.tolist(), AI.mean(0).tolist(),
                             (m_ad - AI.mean(0)).tolist(), m_fd.tolist(), se_fd.tolist(), z.tolist(), rel.tolist(),
                             bool(ok.all()), seeds, spp, h)
    if out is not None:
        _write_report(Path(out), result, scene, parameter, fd_images, spp, render_kw)
    return result


def _write_report(out: Path, result: GradcheckResult, scene: Scene, parameter: str, fd_images: torch.Tensor,
                  spp: int, render_kw: dict) -> None:
    """gradcheck.json and gradcheck.png: for each component k, the finite-difference derivative image next to
    the autodiff one (forward mode, render_derivatives, interior + boundary) and their difference."""
    from ..imageio_utils import write_json
    from .plots import derivative_figure

    theta = scene.parameters()[parameter]
    directions = []
    for k in range(theta.numel()):
        e = torch.zeros(theta.numel())
        e[k] = 1.0
        directions.append({parameter: e.reshape(theta.shape)})
    kw = {k: v for k, v in render_kw.items() if k != "integrator"}
    _, ad_images = render_derivatives(scene, directions, spp=spp, seed=0, **kw)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "gradcheck.json", result.to_json())
    derivative_figure(out / "gradcheck.png", fd_images, ad_images, result)
