"""invrender's own renderer behind the RendererBackend interface: one rigidly moving object of an ir.Scene."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..render.render import ForwardRecord, forward_record
from ..scene.camera import Camera
from ..scene.light import DirectionalLight
from ..scene.pose import Pose, Rotation
from ..scene.scene import Object, Scene
from .base import split_poses


def stack_poses(poses: Pose | Sequence[Pose], dtype: torch.dtype = torch.float32) -> Pose:
    """One batched ir.Pose (R [B, 3, 3], t [B, 3], detached, `dtype`) from a pose, a batched pose or a list."""
    views = split_poses(poses)
    R = torch.stack([R for R, _ in views]).to(dtype)
    t = torch.stack([t for _, t in views]).to(dtype)
    return Pose(Rotation("matrix", R), t)


class InvrenderBackend:
    """ir.render as a black box of the pose of `scene.objects[object_index]` (RendererBackend).

    render(poses) places that object at each pose (object-to-world, X = R X_o + t; object-to-camera when the
    camera has identity extrinsics) and renders all B views in one batched ir.render call, with `spp` samples
    per pixel and the same `seed` for every call: common random numbers, so that the difference of two
    renders is the effect of the pose change and not Monte Carlo noise. The other objects, the lights and
    the camera stay as in `scene`, which is not modified. The forward pass of the last single-pose render is
    kept (`record_at`), so that an exact Jacobian at the pose a solver just accepted replays it.
    """

    MAX_KEPT_SAMPLES = 1 << 22  # a record costs 6 bytes per camera sample

    def __init__(self, scene: Scene, object_index: int = 0, spp: int = 8, seed: int = 0):
        if not isinstance(scene, Scene):
            raise ValueError(f"scene: expected an ir.Scene, got {type(scene).__name__}")
        if not isinstance(scene.camera, Camera):
            raise ValueError("scene: expected a scene with a single camera (not a multi-view list)")
        if not isinstance(object_index, int) or not 0 <= object_index < len(scene.objects):
            raise ValueError(f"object_index: expected an index in [0, {len(scene.objects)}), got {object_index!r}")
        if not isinstance(spp, int) or isinstance(spp, bool) or spp < 1:
            raise ValueError(f"spp: expected a positive integer, got {spp!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        self.scene, self.object_index, self.spp, self.seed = scene, object_index, spp, seed
        self._last: tuple[Pose, ForwardRecord] | None = None

    @property
    def width(self) -> int:
        return self.scene.camera.width

    @property
    def height(self) -> int:
        return self.scene.camera.height

    @property
    def camera(self) -> Camera:
        return self.scene.camera

    @property
    def object(self) -> Object:
        """The object the poses move."""
        return self.scene.objects[self.object_index]

    def render(self, poses: Pose | Sequence[Pose]) -> torch.Tensor:
        """Linear radiance images [B, H, W, 3] float32, one per pose, from one batched forward pass (the scene
        with the moving object at the B poses as a batched pose)."""
        pose = stack_poses(poses, self.object.mesh.vertices.dtype)
        record = forward_record(self.scene.with_pose(self.object_index, pose), spp=self.spp, seed=self.seed)
        kept = pose.batch_size == 1 and record.samples <= self.MAX_KEPT_SAMPLES
        self._last = (pose, record) if kept else None
        return record.image

    def with_sun(self, direction: torch.Tensor) -> InvrenderBackend:
        """The same renderer with the scene's sun (its one DirectionalLight, same irradiance) travelling along
        `direction` [3] (world frame): what a solver that estimates the light renders its perturbations with."""
        j = self.scene.sun_index()
        sun = DirectionalLight(direction.detach().to(self.object.mesh.vertices.dtype), self.scene.lights[j].irradiance)
        return InvrenderBackend(self.scene.with_light(j, sun), self.object_index, self.spp, self.seed)

    def record_at(self, pose: Pose) -> ForwardRecord | None:
        """The forward pass of the last render if it was of the single pose `pose` (same values), else None."""
        if self._last is None or not isinstance(pose, Pose) or pose.batch_size is not None:
            return None
        last, record = self._last
        dtype = last.translation.dtype
        same = (torch.equal(last.R[0], pose.R.detach().to(dtype))
                and torch.equal(last.translation[0], pose.translation.detach().to(dtype)))
        return record if same else None
