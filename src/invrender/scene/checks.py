"""Argument validation shared by the scene model: every bad input raises a ValueError naming the argument."""

from __future__ import annotations

from collections.abc import Sequence

import torch

Number = float | int
TensorLike = torch.Tensor | Sequence[float] | Number


def as_tensor(value: TensorLike, name: str, shape: tuple[int | None, ...] | None = None,
              positive: bool = False, nonnegative: bool = False) -> torch.Tensor:
    """Return `value` as a float tensor without copying a float tensor the caller handed in.

    `shape` lists the expected trailing sizes (None = any size); a tensor of the right shape is used as
    given, so that a leaf with requires_grad=True receives its .grad.
    """
    if isinstance(value, torch.Tensor):
        t = value if value.is_floating_point() else value.to(torch.float32)
    else:
        try:
            t = torch.as_tensor(value, dtype=torch.float32)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{name}: expected numbers, got {value!r}") from exc
    if shape is not None:
        ok = t.dim() >= len(shape) and all(
            s is None or t.shape[t.dim() - len(shape) + i] == s for i, s in enumerate(shape))
        if not ok:
            want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
            raise ValueError(f"{name}: expected shape {want} (optionally batched), got {list(t.shape)}")
    with torch.no_grad():
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or infinite values")
        if positive and not bool((t > 0).all()):
            raise ValueError(f"{name}: must be > 0, got {t.detach().flatten()[:6].tolist()}")
        if nonnegative and not bool((t >= 0).all()):
            raise ValueError(f"{name}: must be >= 0, got {t.detach().flatten()[:6].tolist()}")
    return t


def as_rgb(value: TensorLike, name: str, nonnegative: bool = True) -> torch.Tensor:
    """A scalar, an RGB triple [3] or a texture [H, W, C] with C in {1, 3}; scalars become [3]."""
    given = isinstance(value, torch.Tensor)
    t = as_tensor(value, name, nonnegative=nonnegative)
    if t.dim() == 0 or (t.dim() == 1 and t.shape[0] == 1):
        # a caller's tensor stays connected (its .grad sums the three channels); plain numbers get their own [3]
        return t.reshape(1).expand(3) if given else t.reshape(1).repeat(3)
    if t.dim() == 1 and t.shape[0] == 3:
        return t
    if t.dim() == 3 and t.shape[-1] in (1, 3) and t.shape[0] > 0 and t.shape[1] > 0:
        return t
    raise ValueError(f"{name}: expected a number, an RGB triple [3] or a texture [H, W, 1|3], "
                     f"got shape {list(t.shape)}")
