"""Objects, scenes and the named differentiable parameters of a scene."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch

from .camera import Camera
from .checks import SceneWarning, box_corners, boxes_in_view, winding_number
from .light import AreaLight, DirectionalLight, EnvironmentLight, PointLight
from .material import Diffuse, Microfacet
from .mesh import Mesh
from .pose import Pose

Light = PointLight | DirectionalLight | EnvironmentLight | AreaLight
Material = Diffuse | Microfacet
INSIDE_WINDING = 0.75  # |winding number| above which a point counts as inside a mesh (1 inside a closed one)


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
        textured = [k for k, v in material.parameters().items() if v.dim() == 3]
        if textured and mesh.uv is None:
            raise ValueError(f"material: its {', '.join(textured)} texture needs a mesh with uv coordinates, "
                             "and the mesh has none")
        self.mesh, self.material, self.pose = mesh, material, pose

    def parameters(self) -> dict[str, torch.Tensor]:
        out = {"mesh.vertices": self.mesh.vertices, "pose.rotation": self.pose.rotation.param,
               "pose.translation": self.pose.translation}
        out.update({f"material.{k}": v for k, v in self.material.parameters().items()})
        return out


class Scene:
    """Objects, lights and one camera (or a list of cameras with the same image size: a multi-view batch).

    Legal but probably mistaken scenes render as asked, after a SceneWarning (with `check`, see `warnings`):
    no light, a camera that sees no object or sits inside one, a point light inside an object.
    """

    def __init__(self, objects: Sequence[Object], lights: Sequence[Light], camera: Camera | Sequence[Camera],
                 check: bool = True):
        if isinstance(objects, Object):
            raise ValueError("objects: expected a list of ir.Object, got a single ir.Object (wrap it in a list)")
        self.objects = _as_list(objects, "objects")
        if not self.objects or not all(isinstance(o, Object) for o in self.objects):
            raise ValueError("objects: expected a non-empty list of ir.Object")
        self.lights = _as_list(lights, "lights")
        for i, light in enumerate(self.lights):
            if not isinstance(light, (PointLight, DirectionalLight, EnvironmentLight, AreaLight)):
                raise ValueError(f"lights[{i}]: expected an ir light, got {type(light).__name__}")
        self.camera = camera
        _ = self.batch_size  # raises on batch sizes that do not match
        if check:
            for message in self.warnings():
                warnings.warn(message, SceneWarning, stacklevel=2)

    @property
    def camera(self) -> Camera | list[Camera]:
        """The camera, or the list of cameras of a multi-view batch (`cameras` is always the list)."""
        return self._camera

    @camera.setter
    def camera(self, camera: Camera | list[Camera]) -> None:
        cams = [camera] if isinstance(camera, Camera) else _as_list(camera, "camera")
        if not cams or not all(isinstance(c, Camera) for c in cams):
            raise ValueError("camera: expected an ir.Camera or a non-empty list of them")
        if len({(c.width, c.height) for c in cams}) != 1:
            raise ValueError("camera: all cameras of a multi-view batch must have the same width and height")
        self._camera = camera
        self.cameras = cams

    def warnings(self) -> list[str]:
        """What makes this scene's image probably not the one meant, one line each naming the culprit:
        - "lights": no light at all (the image is black; AOVs are unaffected);
        - "camera" / "cameras": a view in which no object's (or area light's) bounding box reaches the image
          (behind the camera or beside the field of view: the image shows only the background), or a camera
          centre inside an object (|winding number| > INSIDE_WINDING: it sees the object's inside);
        - "lights[j]": a point light inside an object (its light reaches none of the object's outside).
        Inside-ness uses the generalised winding number, so a closed mesh is tested exactly and an open one
        (a sheet, a panel) never counts; a shell whose every face is repeated with the opposite winding sums
        to 0 and is not caught."""
        out = []
        if not self.lights:
            out.append("lights: the scene has no light; the image will be black (AOVs are unaffected)")
        B = self.batch_size
        multi = not isinstance(self.camera, Camera)
        cams = self.cameras if multi else [self.camera] * B
        where = "cameras" if multi else "camera"
        lo_hi = [box_corners(o.mesh.vertices)[[0, 7]] for o in self.objects]      # object-frame boxes
        Rs, ts = zip(*[_pose_per_view(o.pose, B) for o in self.objects])           # [B, 3, 3], [B, 3]
        boxes = [box_corners(lh) @ R.transpose(-1, -2) + t[:, None] for lh, R, t in zip(lo_hi, Rs, ts)]
        for light in self.lights:  # an area light's own faces are something to see
            if isinstance(light, AreaLight):
                R, t = _pose_per_view(light.pose, B)
                boxes.append(box_corners(light.mesh.vertices) @ R.transpose(-1, -2) + t[:, None])
        blind = [b for b in range(B) if not any(bool(boxes_in_view(cams[b], X[b:b + 1])[0]) for X in boxes)]
        if blind:
            what = f"views {blind[:6]}{' ...' if len(blind) > 6 else ''} of {B} see" if B > 1 else "sees"
            out.append(f"{where}: {what} no object (every object's bounding box lies behind the camera or beside "
                       "the image); the image will show only the background")

        def inside(point: torch.Tensor, b: int) -> tuple[int, float] | None:
            for i, (o, lh) in enumerate(zip(self.objects, lo_hi)):
                p = (point - ts[i][b]) @ Rs[i][b]                                    # X_o = R^T (X - t)
                if bool(((p >= lh[0]) & (p <= lh[1])).all()):
                    w = float(winding_number(o.mesh.vertices, o.mesh.faces, p[None])[0])
                    if abs(w) > INSIDE_WINDING:
                        return i, w
            return None

        for b in range(B):
            hit = inside(cams[b].center.detach().double(), b)
            if hit is not None:
                view = f" of view {b}" if B > 1 else ""
                out.append(f"{where}: the camera centre{view} lies inside object {hit[0]} (winding number "
                           f"{hit[1]:.2f}); the image will show the object's inside")
                break
        for j, light in enumerate(self.lights):
            if isinstance(light, PointLight):
                hit = next((h for b in range(B) if (h := inside(light.position.detach().double(), b))), None)
                if hit is not None:
                    out.append(f"lights[{j}]: the point light lies inside object {hit[0]} (winding number "
                               f"{hit[1]:.2f}); none of its light reaches the object's outside")
        return out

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
        return Scene(objects, self.lights, self.camera, check=False)

    def with_light(self, index: int, light: Light) -> Scene:
        """A new scene in which lights[index] is `light`; the objects, the other lights and the camera are shared,
        and this scene is left as it is."""
        lights = list(self.lights)
        lights[index] = light
        return Scene(self.objects, lights, self.camera, check=False)

    def sun_index(self) -> int:
        """The index of the scene's one DirectionalLight (the sun); ValueError when it has none or several."""
        suns = [j for j, light in enumerate(self.lights) if isinstance(light, DirectionalLight)]
        if len(suns) != 1:
            raise ValueError(f"lights: expected exactly one directional light (the sun) to estimate, got {len(suns)}"
                             f" among {[type(x).__name__ for x in self.lights]}")
        return suns[0]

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


def _pose_per_view(pose: Pose, views: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A pose's rotation [views, 3, 3] and translation [views, 3] (float64, detached), a single pose repeated."""
    R = pose.R.detach().double()
    t = pose.translation.detach().double()
    return R.expand(views, 3, 3), t.expand(views, 3)


def _as_list(items, name: str) -> list:
    """list(items) for a list or tuple; anything else raises ValueError(name: ...)."""
    if not isinstance(items, (list, tuple)):
        raise ValueError(f"{name}: expected a list, got {type(items).__name__}")
    return list(items)
