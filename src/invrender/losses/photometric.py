"""Photometric losses between a rendered image R and a target I, both [..., H, W, C] linear radiance:

    L1 = mean_m |R - I|,    L2 = mean_m (R - I)^2,
    Huber_delta = mean_m rho(R - I),  rho(r) = r^2 / 2 for |r| <= delta, delta (|r| - delta / 2) beyond,
    SSIM (Wang et al. 2004) = mean_m [(2 mu_R mu_I + C1)(2 sigma_RI + C2)] / [(mu_R^2 + mu_I^2 + C1)(sigma_R^2
        + sigma_I^2 + C2)], local statistics under an 11 x 11 Gaussian window (sigma 1.5 px), C1 = (0.01 D)^2,
        C2 = (0.03 D)^2, D the data range,

the means over the pixels and channels m that a mask [..., H, W] (bool, or weights >= 0) selects: weighted
means sum_m w_m l_m / sum_m w_m, every channel of a pixel with the pixel's weight. SSIM is written here (a
separable convolution, about thirty lines) rather than taken from `pytorch-msssim`: it needs the masked mean and
the images' [..., H, W, C] layout, and no extra dependency.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _pair(rendered: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    for name, x in (("rendered", rendered), ("target", target)):
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name}: expected a torch.Tensor [..., H, W, C], got {type(x).__name__}")
        if x.dim() < 3 or min(x.shape) == 0:
            raise ValueError(f"{name}: expected a non-empty image [..., H, W, C], got shape {list(x.shape)}")
        if not x.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point image, got dtype {x.dtype}")
    if rendered.shape != target.shape:
        raise ValueError(f"target: expected the rendered image's shape {list(rendered.shape)}, got "
                         f"{list(target.shape)}")
    return rendered, target.to(rendered.dtype)


def _weights(mask: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor | None:
    """The mask as per-pixel weights [..., H, W, 1] broadcastable to `like` [..., H, W, C]."""
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor) or tuple(mask.shape) != tuple(like.shape[:-1]):
        shape = list(mask.shape) if isinstance(mask, torch.Tensor) else type(mask).__name__
        raise ValueError(f"mask: expected a tensor of the image's pixel shape {list(like.shape[:-1])}, got {shape}")
    w = mask.to(like.dtype)
    if bool((w < 0).any()) or not bool(torch.isfinite(w).all()):
        raise ValueError("mask: expected booleans or finite weights >= 0")
    if float(w.sum()) <= 0:
        raise ValueError("mask: selects no pixel (all weights are 0)")
    return w[..., None]


def _mean(per_value: torch.Tensor, w: torch.Tensor | None) -> torch.Tensor:
    """mean over values, or sum w l / sum w (w over pixels, every channel counted)."""
    if w is None:
        return per_value.mean()
    w = w.expand_as(per_value)
    return (w * per_value).sum() / w.sum()


def l1(rendered: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """mean |R - I| over the (masked) pixels and channels: a scalar, differentiable in `rendered`."""
    R, I = _pair(rendered, target)
    return _mean((R - I).abs(), _weights(mask, R))


def l2(rendered: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """mean (R - I)^2 over the (masked) pixels and channels."""
    R, I = _pair(rendered, target)
    return _mean((R - I) ** 2, _weights(mask, R))


def huber(rendered: torch.Tensor, target: torch.Tensor, delta: float = 0.1, mask: torch.Tensor | None = None
          ) -> torch.Tensor:
    """mean rho_delta(R - I) (module docstring), delta > 0 in the images' units: quadratic for small residuals,
    linear beyond delta, so outliers (specular glints the model lacks) pull less."""
    if not isinstance(delta, (int, float)) or isinstance(delta, bool) or not math.isfinite(delta) or delta <= 0:
        raise ValueError(f"delta: expected a finite threshold > 0 (image units), got {delta!r}")
    R, I = _pair(rendered, target)
    a = (R - I).abs()
    rho = torch.where(a <= delta, 0.5 * a * a, delta * (a - 0.5 * delta))
    return _mean(rho, _weights(mask, R))


def gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Normalised 1D Gaussian [size] (float64), the separable factor of SSIM's window."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def ssim_map(rendered: torch.Tensor, target: torch.Tensor, data_range: float = 1.0, window: int = 11,
             sigma: float = 1.5) -> torch.Tensor:
    """Per-pixel, per-channel SSIM [..., H', W', C] (module docstring), H' = H - window + 1 (valid convolution:
    no padding, as in Wang et al.)."""
    R, I = _pair(rendered, target)
    if not isinstance(window, int) or window < 1 or window % 2 == 0:
        raise ValueError(f"window: expected an odd positive integer (pixels), got {window!r}")
    if min(R.shape[-3:-1]) < window:
        raise ValueError(f"rendered: SSIM's {window} x {window} window needs images at least that large, got "
                         f"{list(R.shape[-3:-1])}")
    if not data_range > 0:
        raise ValueError(f"data_range: expected the images' value range > 0, got {data_range!r}")
    lead, (H, W, C) = R.shape[:-3], R.shape[-3:]
    g = gaussian_window(window, sigma).to(R.dtype)

    def blur(x):  # [N, H, W, C] -> valid separable Gaussian filter, per channel
        y = x.reshape(-1, H, W, C).permute(0, 3, 1, 2).reshape(-1, 1, H, W)
        y = F.conv2d(F.conv2d(y, g.view(1, 1, -1, 1)), g.view(1, 1, 1, -1))
        return y.reshape(-1, C, *y.shape[-2:]).permute(0, 2, 3, 1)

    mu_r, mu_i = blur(R), blur(I)
    var_r = blur(R * R) - mu_r ** 2
    var_i = blur(I * I) - mu_i ** 2
    cov = blur(R * I) - mu_r * mu_i
    C1, C2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    s = ((2 * mu_r * mu_i + C1) * (2 * cov + C2)) / ((mu_r ** 2 + mu_i ** 2 + C1) * (var_r + var_i + C2))
    return s.reshape(*lead, *s.shape[1:])


def ssim(rendered: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None, data_range: float = 1.0,
         window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM in [-1, 1] (1: identical); a mask [..., H, W] weighs each window by its centre pixel."""
    s = ssim_map(rendered, target, data_range, window, sigma)
    w = _weights(mask, rendered)
    if w is not None:
        k = window // 2
        w = w[..., k:w.shape[-3] - k, k:w.shape[-2] - k, :]
        if float(w.sum()) <= 0:
            raise ValueError("mask: selects no pixel at least window // 2 from the image's border")
    return _mean(s, w)


def ssim_loss(rendered: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
              data_range: float = 1.0) -> torch.Tensor:
    """1 - SSIM, in [0, 2]: 0 for identical images."""
    return 1 - ssim(rendered, target, mask, data_range)
