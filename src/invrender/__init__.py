"""invrender: differentiable and inverse rendering with exact visibility gradients, and pose estimation
with any renderer."""

from .memory import keep_freed_memory
from .scene.camera import Camera
from .scene.light import AreaLight, DirectionalLight, EnvironmentLight, PointLight
from .scene.material import Diffuse, Microfacet
from .scene.mesh import Mesh, load_mesh
from .scene.pose import Pose, Rotation
from .scene.scene import Object, Scene
from .scenefiles import load_scene

__version__ = "0.1.0"

keep_freed_memory()

__all__ = ["AreaLight", "Camera", "DirectionalLight", "Diffuse", "EnvironmentLight", "Mesh", "Microfacet", "Object",
           "PointLight", "Pose", "Rotation", "Scene", "load_mesh", "load_scene"]

from . import losses, optim  # noqa: E402
from .diagnostics.gradcheck import gradcheck  # noqa: E402
from .diagnostics.inspect import inspect_mesh  # noqa: E402
from .render.derivatives import render_derivatives  # noqa: E402
from .render.render import forward_record, render  # noqa: E402

__all__ += ["forward_record", "gradcheck", "inspect_mesh", "losses", "optim", "render", "render_derivatives"]
