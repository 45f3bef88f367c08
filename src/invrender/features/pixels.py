"""Dense pixel features: intensity, RGB, image gradients and a chamfer edge-distance map, all torch-differentiable.

Each image I [H, W, C] (linear radiance) goes through the same chain, every step a torch op:

1. pyramid level ℓ: ℓ times a 2 × 2 box average, I_ℓ [⌊H/2^ℓ⌋, ⌊W/2^ℓ⌋, C] (odd rows / columns dropped);
2. Gaussian blur G_σ with σ = `blur_sigma` pixels of that level (separable, replicate padding);
3. the per-pixel feature φ(x) of `kind`:
   - "intensity": Y = 0.2126 R + 0.7152 G + 0.0722 B (Rec. 709 luminance of linear RGB), 1 value per pixel;
   - "rgb": the C channels;
   - "gradient": (∂Y/∂x, ∂Y/∂y) by the Sobel operator / 8 (a central difference smoothed across, per pixel);
   - "edge_distance": φ(x) = e(x) D_ref(x), the chamfer residual of the render's edges against the reference's:
     e(x) = √(|∇Y(x)|² + ε²) − ε is a soft edge strength of the image, D_ref(x) the Euclidean distance (pixels of
     the level) from x to the nearest Canny edge of the reference (cv2.Canny on its 8-bit sRGB luminance, then
     cv2.distanceTransform). Σ_x φ(x)² is a chamfer energy, large when the image's edges lie far from the
     reference's; D_ref is fixed by the reference, so φ is differentiable in the image, and φ(reference) is the
     reference feature, so r = 0 when the render equals the reference;
4. the pixels kept: all of them (mask="none"), or those where the reference or the render at the current estimate
   is foreground (mask="union": luminance at the level > `mask_threshold`, dilated by `mask_dilation` pixels),
   fixed in `linearize` so that M stays the same for every image of one iteration;
5. optionally (normalize=True) each image's vector is standardised, f ← (f − mean f) / (std f + 1e-8),
   making it invariant to an exposure gain and offset.

f [B, M] lists the kept pixels in row-major order with the channels of φ innermost.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
import torch.nn.functional as F_nn

from .base import FeatureError, check_image, luminance, srgb_encode

KINDS = ("intensity", "rgb", "gradient", "edge_distance")
MASKS = ("none", "union")
EDGE_EPS = 1e-3  # ε of the soft edge strength e = √(|∇Y|² + ε²) − ε, in radiance per pixel


def downsample(x: torch.Tensor, level: int) -> torch.Tensor:
    """`level` times a 2 × 2 box average of x [B, C, H, W]: [B, C, ⌊H/2^ℓ⌋, ⌊W/2^ℓ⌋] (one octave per level)."""
    for _ in range(level):
        x = F_nn.avg_pool2d(x, 2)
    return x


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of x [B, C, H, W] with standard deviation `sigma` pixels (truncated at 3σ,
    normalised to sum 1, replicate padding); sigma = 0 returns x."""
    if sigma == 0:
        return x
    r = math.ceil(3.0 * sigma)
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g = g / g.sum()
    C = x.shape[1]
    x = F_nn.conv2d(F_nn.pad(x, (r, r, 0, 0), mode="replicate"), g.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    return F_nn.conv2d(F_nn.pad(x, (0, 0, r, r), mode="replicate"), g.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)


def sobel(y: torch.Tensor) -> torch.Tensor:
    """Image gradient (∂Y/∂x, ∂Y/∂y) [B, 2, H, W] of y [B, 1, H, W] in units of Y per pixel: the Sobel kernels
    divided by 8, i.e. the central difference (Y(x+1) − Y(x−1)) / 2 smoothed by (1, 2, 1) / 4 across it."""
    d = torch.tensor([-0.5, 0.0, 0.5], dtype=y.dtype, device=y.device)
    s = torch.tensor([0.25, 0.5, 0.25], dtype=y.dtype, device=y.device)
    k = torch.stack([torch.outer(s, d), torch.outer(d, s)]).unsqueeze(1)  # [2, 1, 3, 3]: x is the column index
    return F_nn.conv2d(F_nn.pad(y, (1, 1, 1, 1), mode="replicate"), k)


def edge_distance_map(y: torch.Tensor, thresholds: tuple[float, float]) -> torch.Tensor:
    """D [H, W]: Euclidean distance in pixels from each pixel to the nearest Canny edge of the linear luminance
    y [H, W] (encoded to 8-bit sRGB first; `thresholds` are Canny's hysteresis thresholds on that scale)."""
    gray8 = (srgb_encode(y.detach().float()) * 255.0 + 0.5).floor().to(torch.uint8).cpu().numpy()
    edges = cv2.Canny(gray8, thresholds[0], thresholds[1], L2gradient=True)
    if not edges.any():
        raise FeatureError("edge_distance: the reference has no Canny edges at this pyramid level "
                           f"(thresholds {thresholds}); lower canny_thresholds or the pyramid level")
    D = cv2.distanceTransform(np.where(edges > 0, 0, 1).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return torch.from_numpy(D).to(device=y.device, dtype=y.dtype)


class DenseFeatures:
    """Dense, differentiable pixel features (see the module docstring for the math).

    kind: "intensity" | "rgb" | "gradient" | "edge_distance". level: pyramid level ℓ ≥ 0 (2× box downsampling
    per level). blur_sigma: Gaussian σ ≥ 0 in pixels of that level. mask: "none" | "union" (pixels where the
    reference or the nominal render has luminance > mask_threshold, in linear radiance, grown by mask_dilation
    pixels). normalize: standardise each feature vector. canny_thresholds: Canny's (low, high) on the 8-bit sRGB
    scale, for kind="edge_distance".

    Images are [H, W, C] / [B, H, W, C] linear radiance with C = 1 or 3, all of the reference's size.
    Until `linearize` is called, mask="union" keeps the reference's foreground alone.
    """

    differentiable = True
    weights = None

    def __init__(self, kind: str = "intensity", level: int = 0, blur_sigma: float = 0.0, mask: str = "none",
                 mask_threshold: float = 1e-3, mask_dilation: int = 1, normalize: bool = False,
                 canny_thresholds: tuple[float, float] = (30.0, 90.0)):
        if kind not in KINDS:
            raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
        if mask not in MASKS:
            raise ValueError(f"mask: expected one of {MASKS}, got {mask!r}")
        if not isinstance(level, int) or isinstance(level, bool) or level < 0:
            raise ValueError(f"level: expected an integer >= 0, got {level!r}")
        if not isinstance(mask_dilation, int) or isinstance(mask_dilation, bool) or mask_dilation < 0:
            raise ValueError(f"mask_dilation: expected an integer >= 0, got {mask_dilation!r}")
        if not (math.isfinite(blur_sigma) and blur_sigma >= 0):
            raise ValueError(f"blur_sigma: expected a finite number >= 0 (pixels), got {blur_sigma!r}")
        if not (math.isfinite(mask_threshold) and mask_threshold >= 0):
            raise ValueError(f"mask_threshold: expected a finite number >= 0 (linear radiance), got {mask_threshold!r}")
        lo, hi = canny_thresholds
        if not 0 <= lo <= hi:
            raise ValueError(f"canny_thresholds: expected 0 <= low <= high, got {canny_thresholds!r}")
        self.kind, self.level, self.blur_sigma, self.mask_mode = kind, level, float(blur_sigma), mask
        self.mask_threshold, self.mask_dilation, self.normalize = float(mask_threshold), mask_dilation, normalize
        self.canny_thresholds = (float(lo), float(hi))
        self._reference: torch.Tensor | None = None   # I_ref [H, W, C]
        self._D_ref: torch.Tensor | None = None       # reference edge distance [h, w] (kind="edge_distance")
        self._ref_fg: torch.Tensor | None = None      # reference foreground [h, w] bool
        self.mask: torch.Tensor | None = None         # pixels kept [h, w] bool, None for mask="none"

    # ---- the chain of the module docstring ----------------------------------------------------------------
    def _level(self, images: torch.Tensor) -> torch.Tensor:
        """Steps 1-2: images [B, H, W, C] -> blurred pyramid level [B, C, h, w]."""
        return gaussian_blur(downsample(images.permute(0, 3, 1, 2), self.level), self.blur_sigma)

    def _phi(self, x: torch.Tensor) -> torch.Tensor:
        """Step 3: the per-pixel feature φ [B, K, h, w] of a blurred level x [B, C, h, w]."""
        if self.kind == "rgb":
            return x
        Y = luminance(x.permute(0, 2, 3, 1)).unsqueeze(1)
        if self.kind == "intensity":
            return Y
        g = sobel(Y)
        if self.kind == "gradient":
            return g
        e = torch.sqrt((g * g).sum(1, keepdim=True) + EDGE_EPS**2) - EDGE_EPS
        return e * self._D_ref.to(e)

    def _foreground(self, image: torch.Tensor) -> torch.Tensor:
        """Foreground [h, w] bool of one image [H, W, C]: luminance at the level > mask_threshold, dilated."""
        Y = luminance(downsample(image.detach().permute(2, 0, 1)[None], self.level).permute(0, 2, 3, 1))
        fg = (Y > self.mask_threshold).to(Y.dtype)
        r = self.mask_dilation
        return F_nn.max_pool2d(fg[:, None], 2 * r + 1, stride=1, padding=r)[0, 0] > 0

    # ---- the Features protocol ----------------------------------------------------------------------------
    def set_reference(self, image: torch.Tensor) -> None:
        """Set the reference image [H, W, C] (linear); computes its Canny distance map for "edge_distance"."""
        I = check_image(image, "image", batched=False).detach()
        h, w = I.shape[0] >> self.level, I.shape[1] >> self.level
        if h == 0 or w == 0:
            raise ValueError(f"image: {I.shape[0]}x{I.shape[1]} pixels is too small for pyramid level {self.level}")
        self._reference = I
        if self.kind == "edge_distance":
            Y_ref = luminance(self._level(I[None]).permute(0, 2, 3, 1))[0]
            self._D_ref = edge_distance_map(Y_ref, self.canny_thresholds)
        if self.mask_mode == "union":
            self._ref_fg = self._foreground(I)
            self.mask = self._ref_fg

    def linearize(self, nominal: torch.Tensor) -> None:
        """mask="union": fix the kept pixels to the reference's foreground ∪ that of `nominal` [H, W, C]
        (the render at the current estimate) for this iteration; otherwise a no-op."""
        self._check_size(check_image(nominal, "nominal", batched=False)[None], "nominal")
        if self.mask_mode == "union":
            self.mask = self._ref_fg | self._foreground(nominal)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """Features f [B, M] of images [B, H, W, C] (linear radiance); differentiable in the images."""
        x = check_image(images, "images", batched=True)
        self._check_size(x, "images")
        return self._select(self._phi(self._level(x)))

    def reference(self) -> torch.Tensor:
        """f_ref [M]: the features of the reference image, with the current mask."""
        self._check_size(None, "reference")
        return self._select(self._phi(self._level(self._reference[None])))[0]

    def feature_maps(self, images: torch.Tensor) -> torch.Tensor:
        """φ [B, h, w, K] of images [B, H, W, C] before masking and normalisation (for display and debugging)."""
        x = check_image(images, "images", batched=True)
        self._check_size(x, "images")
        return self._phi(self._level(x)).permute(0, 2, 3, 1)

    # ---- helpers ------------------------------------------------------------------------------------------
    def _select(self, phi: torch.Tensor) -> torch.Tensor:
        """Steps 4-5: φ [B, K, h, w] -> f [B, M], kept pixels row-major, channels innermost."""
        phi = phi.permute(0, 2, 3, 1)
        f = (phi[:, self.mask] if self.mask is not None else phi).reshape(phi.shape[0], -1)
        if self.normalize:
            f = (f - f.mean(1, keepdim=True)) / (f.std(1, keepdim=True) + 1e-8)
        return f

    def _check_size(self, images: torch.Tensor | None, name: str) -> None:
        if self._reference is None:
            raise RuntimeError("DenseFeatures: call set_reference(image) first")
        if images is not None and images.shape[1:3] != self._reference.shape[:2]:
            raise ValueError(f"{name}: expected images of the reference's size {list(self._reference.shape[:2])}, "
                             f"got {list(images.shape[1:3])}")
