"""The feature-extractor protocol f = F(R(θ)) of the pose pipeline, and the colour conversions its extractors share.

The solver minimises ½‖r‖², r = f_ref − f(θ), with the Jacobian J = ΔF ΔΘᵀ (ΔΘ ΔΘᵀ)⁻¹ estimated from a batch of
perturbed renders, ΔF = [f_1 − f_0 … f_Ns − f_0]. Every extractor therefore maps a batch of images [B, H, W, C] to
vectors of one fixed length M within a linearisation (one solver iteration), in the ordering of f_ref.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import torch

# the sRGB transfer function of linear values clamped to [0, 1] (one copy, shared with the image writers)
from ..imageio_utils import linear_to_srgb as srgb_encode

# Rec. 709 / sRGB primaries: Y = 0.2126 R + 0.7152 G + 0.0722 B on linear RGB.
REC709_LUMA = (0.2126, 0.7152, 0.0722)


class FeatureError(ValueError):
    """Features could not be extracted from the images given (e.g. too few keypoint matches survived)."""


@runtime_checkable
class Features(Protocol):
    """A feature extractor f = F(I) used by the Gauss-Newton / Levenberg-Marquardt pose solver.

    Extractors may also expose `weights`: a tensor [B, M] of per-entry weights from the last `__call__`
    (0 = entry invalid in that image, e.g. a lost keypoint track), or None when every entry is valid.
    """

    differentiable: bool
    """True when `__call__` is a torch-differentiable function of the images (exact autodiff Jacobians)."""

    def set_reference(self, image: torch.Tensor) -> None:
        """Set the reference (observed) image [H, W, C], linear radiance."""
        ...

    def linearize(self, nominal: torch.Tensor) -> None:
        """Fix the feature set for one solver iteration from the render at the current estimate [H, W, C]
        (dense features: a no-op unless their mask depends on the render; sparse: the set of matches)."""
        ...

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """Features f [B, M] of images [B, H, W, C] (linear radiance) in the current linearisation."""
        ...

    def reference(self) -> torch.Tensor:
        """Reference features f_ref [M], in the ordering of `__call__`."""
        ...


def check_image(image: torch.Tensor, name: str, batched: bool) -> torch.Tensor:
    """Validate a linear image [H, W, C] (batched: [B, H, W, C]) and return it as a floating tensor.

    A floating tensor is used as given (so gradients flow); integers become float32.
    """
    dims = 4 if batched else 3
    want = "[B, H, W, C]" if batched else "[H, W, C]"
    if not isinstance(image, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor {want}, got {type(image).__name__}")
    if image.dim() != dims or min(image.shape) == 0:
        raise ValueError(f"{name}: expected a non-empty image {want}, got shape {list(image.shape)}")
    if image.shape[-1] not in (1, 3):
        raise ValueError(f"{name}: expected C = 1 (grey) or 3 (linear RGB) channels, got C = {image.shape[-1]}")
    x = image if image.is_floating_point() else image.to(torch.float32)
    if not bool(torch.isfinite(x.detach()).all()):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return x


def luminance(image: torch.Tensor) -> torch.Tensor:
    """Luminance Y = 0.2126 R + 0.7152 G + 0.0722 B of linear RGB [..., 3] (a grey image [..., 1] is its own
    luminance); returns [...] in the units of the input (linear radiance)."""
    if image.shape[-1] == 1:
        return image[..., 0]
    w = torch.tensor(REC709_LUMA, dtype=image.dtype, device=image.device)
    return image @ w


def to_gray8(image: torch.Tensor) -> np.ndarray:
    """8-bit sRGB grey image [H, W] uint8 of a linear image [H, W, C].

    The luminance Y of the linear RGB (Rec. 709 weights) is sRGB-encoded and quantised as round(255 V);
    radiance above 1 saturates at 255, as an 8-bit camera would. Taking Y before the transfer function keeps
    the grey level a function of the physical luminance alone (OpenCV's RGB2GRAY would mix encoded values).
    """
    V = srgb_encode(luminance(image.detach().to(torch.float32)))
    return (V * 255.0 + 0.5).floor().clamp(0, 255).to(torch.uint8).cpu().numpy()
