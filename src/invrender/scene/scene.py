"""Objects, scenes and the named differentiable parameters of a scene."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .camera import Camera
from .light import DirectionalLight, EnvironmentLight, PointLight
from .material import Diffuse, Microfacet
from .mesh import Mesh
from .pose import Pose

Light = PointLight | DirectionalLight | EnvironmentLight
Material = Diffuse | Microfacet


class Object:
    """A mesh placed in the scene: `pose` maps object to world (camera) coordinates, X = R X_o + t."""

    def __init__(self, mesh: Mesh, material: Material | None = None, pose: Pose | None = None):
        if not isinstance(mesh, Mesh):
            raise ValueError(f"mesh: expected an ir.Mesh, got {type(mesh).__name__}")
        if material is None:
            material = Diffuse(0.5)
        if not isinstance(material, (Diffuse, Microfacet)):
            raise ValueError(f"material: expected ir.Diffuse or ir.Microfacet, got {type(material).__name__}")
        if pose is None:
            pose = Pose()
        if not isinstance(pose, Pose):
            raise ValueError(f"pose: expected an ir.Pose, got {type(pose).__name__}")
        self.mesh, self.material, self.pose = mesh, material, pose

    def parameters(self) -> dict[str, torch.Tensor]:
        out = {"mesh.vertices": self.mesh.vertices, "pose.rotation": self.pose.rotation.param,
               "pose.translation": self.pose.translation}
        out.update({f"material.{k}": v for k, v in self.material.parameters().items()})
        return out


class Scene:
    """Objects, lights and one camera (or a list of cameras with the same image size: a multi-view batch)."""

    def __init__(self, objects: Sequence[Object], lights: Sequence[Light], camera: Camera | Sequence[Camera]):
        if isinstance(objects, Object):
            raise ValueError("objects: expected a list of ir.Object, got a single ir.Object (wrap it in a list)")
        self.objects = list(objects)
        if not self.objects or not all(isinstance(o, Object) for o in self.objects):
            raise ValueError("objects: expected a non-empty list of ir.Object")
        self.lights = list(lights)
        for i, light in enumerate(self.lights):
            if not isinstance(light, (PointLight, DirectionalLight, EnvironmentLight)):
                raise ValueError(f"lights[{i}]: expected an ir light, got {type(light).__name__}")
        cams = [camera] if isinstance(camera, Camera) else list(camera)
        if not cams or not all(isinstance(c, Camera) for c in cams):
            raise ValueError("camera: expected an ir.Camera or a non-empty list of them")
        if len({(c.width, c.height) for c in cams}) != 1:
            raise ValueError("camera: all cameras of a multi-view batch must have the same width and height")
        self.camera = camera
        self.cameras = cams
        _ = self.batch_size  # raises on batch sizes that do not match

    @property
    def batched(self) -> bool:
        """True when rendering returns [B, H, W, 3]: several cameras or batched object poses."""
        return not isinstance(self.camera, Camera) or any(o.pose.batch_size is not None for o in self.objects)

    @property
    def batch_size(self) -> int:
        sizes = {len(self.cameras)} if not isinstance(self.camera, Camera) else set()
        sizes |= {o.pose.batch_size for o in self.objects if o.pose.batch_size is not None}
        if len(sizes) > 1:
            raise ValueError(f"scene: the batch sizes of the cameras and object poses differ: {sorted(sizes)}")
        return sizes.pop() if sizes else 1

    def with_pose(self, index: int, pose: Pose) -> Scene:
        """A new scene in which objects[index] (same mesh and material) stands at `pose` (single or batched);
        the other objects, the lights and the camera are shared, and this scene is left as it is."""
        objects = list(self.objects)
        obj = objects[index]
        objects[index] = Object(obj.mesh, obj.material, pose)
        return Scene(objects, self.lights, self.camera)

    def parameters(self) -> dict[str, torch.Tensor]:
        """Every differentiable tensor of the scene by name, e.g. "objects.0.pose.translation"."""
        out: dict[str, torch.Tensor] = {}
        for i, o in enumerate(self.objects):
            out.update({f"objects.{i}.{k}": v for k, v in o.parameters().items()})
        for i, light in enumerate(self.lights):
            out.update({f"lights.{i}.{k}": v for k, v in light.parameters().items()})
        for i, c in enumerate(self.cameras):
            prefix = "camera" if isinstance(self.camera, Camera) else f"cameras.{i}"
            out.update({f"{prefix}.{k}": getattr(c, k) for k in ("fx", "fy", "cx", "cy", "extrinsics")})
        return out
