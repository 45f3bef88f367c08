"""The interface every black-box renderer of the Jacobian pipeline implements, and pose-list handling."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch

from ..scene.pose import Pose


@runtime_checkable
class RendererBackend(Protocol):
    """A renderer seen as a function of object poses: `render(poses)` returns images [B, H, W, C]
    (linear radiance, float32), one per pose, each `height` x `width` pixels."""

    @property
    def width(self) -> int: ...

    @property
    def height(self) -> int: ...

    def render(self, poses: Pose | Sequence[Pose]) -> torch.Tensor: ...


def split_poses(poses: Pose | Sequence[Pose]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """A list of poses or one (possibly batched) ir.Pose -> [(R [3, 3], t [3]), ...], detached float64 CPU."""
    if isinstance(poses, Pose):
        R = poses.R.detach().to("cpu", torch.float64)
        t = poses.translation.detach().to("cpu", torch.float64)
        if poses.batch_size is None:
            return [(R, t)]
        B = poses.batch_size
        R, t = R.expand(B, 3, 3), t.expand(B, 3)
        return [(R[i], t[i]) for i in range(B)]
    if isinstance(poses, (str, bytes)) or not isinstance(poses, Sequence):
        raise ValueError(f"poses: expected an ir.Pose or a list of them, got {type(poses).__name__}")
    out = []
    for i, p in enumerate(poses):
        if not isinstance(p, Pose):
            raise ValueError(f"poses[{i}]: expected an ir.Pose, got {type(p).__name__}")
        out.extend(split_poses(p))
    if not out:
        raise ValueError("poses: expected at least one pose")
    return out
