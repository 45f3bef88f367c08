"""Figures of the diagnostics."""

from __future__ import annotations

from pathlib import Path

import torch

from ..imageio_utils import save_figure


def derivative_figure(path: str | Path, fd_images: torch.Tensor, ad_images: torch.Tensor, result) -> Path:
    """Rows: parameter components; columns: FD derivative image, autodiff derivative image, their difference
    (channel-summed, [..., H, W, 3] each, shared symmetric colour scale per row)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = fd_images.shape[0]
    fd = fd_images.reshape(K, -1, *fd_images.shape[-3:])[:, 0].sum(-1)
    ad = ad_images.reshape(K, -1, *ad_images.shape[-3:])[:, 0].sum(-1)
    rows = min(K, 12)
    fig, axes = plt.subplots(rows, 3, figsize=(9, 2.9 * rows), squeeze=False)
    for k in range(rows):
        v = float(max(fd[k].abs().max(), ad[k].abs().max(), 1e-12))
        for c, (img, title) in enumerate(((fd[k], "FD"), (ad[k], "autodiff"),
                                          (ad[k] - fd[k], "AD - FD"))):
            ax = axes[k, c]
            im = ax.imshow(img.numpy(), cmap="RdBu_r", vmin=-v, vmax=v)
            ax.set_title(f"[{k}] {title}", fontsize=8)
            ax.axis("off")
        fig.colorbar(im, ax=axes[k].tolist(), shrink=0.8)
    fig.suptitle(f"gradcheck {'PASS' if result.passed else 'FAIL'}: dI/dtheta per pixel (seed 0 autodiff, "
                 f"{result.seeds}-seed FD mean)", fontsize=9)
    return save_figure(path, fig)
