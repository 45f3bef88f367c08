"""The project's benchmark scenes: an object in front of a backdrop that catches its shadow from a point light,
and a sphere in a corner of coloured walls for the path tracer (light bouncing between surfaces).

World frame (metres): the object is centred at the origin, the camera looks at it from +z (image up = world
+y), the backdrop is the plane z = -backdrop_distance facing the camera, and the point light sits up and to
the right of the camera so that the shadow falls down and to the left of the object, beside it.
scene.objects[0] is the object, scene.objects[1] the backdrop.
"""

from __future__ import annotations

import math

import torch

from ..scene.camera import Camera
from ..scene.light import AreaLight, EnvironmentLight, PointLight
from ..scene.material import Diffuse
from ..scene.mesh import Mesh
from ..scene.pose import Pose, Rotation
from ..scene.scene import Light, Material, Object, Scene
from .primitives import backdrop, box, icosphere
from .spacecraft import satellite


def _object_on_backdrop(mesh: Mesh, pose: Pose, size: float, width: int, height: int, albedo) -> Scene:
    """`mesh` of about `size` metres across, with a backdrop 0.9 size behind it and a point light whose
    intensity gives the lit backdrop a radiance of about 0.5 (albedo 0.8)."""
    distance = 3.0 * size  # camera to object centre
    wall = 0.9 * size
    light_pos = torch.tensor([0.45, 0.4, 1.0]) * (6 * size / math.sqrt(1.3625))
    d2 = float((light_pos - torch.tensor([0.0, 0.0, -wall])).square().sum())
    cos = float(light_pos[2] + wall) / math.sqrt(d2)
    intensity = 0.5 * math.pi * d2 / (0.8 * cos)  # L = albedo I cos / (pi d^2) = 0.5 where the light lands
    camera = Camera.look_at(eye=(0, 0, distance), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=40.0,
                            width=width, height=height)
    objects = [Object(mesh, Diffuse(albedo), pose), Object(backdrop(8 * size, -wall), Diffuse(0.8))]
    return Scene(objects, [PointLight(light_pos, intensity)], camera)


def sphere_on_backdrop(width: int = 256, height: int = 256, subdivisions: int = 5) -> Scene:
    """Benchmark scene (a): a smooth unit icosphere (20,480 faces at subdivisions=5, radius 1 m) in front of
    a backdrop catching its shadow, lit by a point light; camera 6 m away, 40 degrees vertical fov."""
    return _object_on_backdrop(icosphere(subdivisions, 1.0), Pose(), 2.0, width, height, (0.8, 0.45, 0.3))


def satellite_on_backdrop(width: int = 256, height: int = 256, seed: int = 0) -> Scene:
    """Benchmark scene (b): the flat-shaded satellite (about 3.8 m across) turned to show three sides, in front
    of a backdrop catching its shadow, lit by a point light."""
    pose = Pose(Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1])))
    return _object_on_backdrop(satellite(seed), pose, 3.0, width, height, (0.75, 0.72, 0.65))


def sphere_in_a_corner(width: int = 64, height: int = 64, sky=None, sphere_material: Material | None = None,
                       lights: list[Light] | None = None) -> Scene:
    """A sphere (radius 0.6 m, objects[3]) on a grey floor (objects[0]) in the corner of a red wall (objects[1],
    x = -2 m) and a green one (objects[2], z = -2 m), lit by a point light (8 W/sr at (1, 2.5, 1) m) or
    `lights`, plus an EnvironmentLight(sky) when `sky` is given: the colour bleeding between the walls, floor
    and sphere is light that only a path tracer carries."""
    camera = Camera.look_at(eye=(2.5, 2.0, 3.5), target=(0, 0.6, 0), up=(0, 1, 0), fov_y_deg=45.0, width=width,
                            height=height)
    objects = [Object(box((4, 0.1, 4), (0, -0.05, 0)), Diffuse((0.7, 0.7, 0.7))),
               Object(box((0.1, 3, 4), (-2.05, 1.5, 0)), Diffuse((0.8, 0.2, 0.2))),
               Object(box((4, 3, 0.1), (0, 1.5, -2.05)), Diffuse((0.2, 0.8, 0.2))),
               Object(icosphere(3, 0.6), sphere_material or Diffuse((0.8, 0.8, 0.3)),
                      Pose(translation=torch.tensor([0.0, 0.6, 0.0])))]
    lights = [PointLight((1.0, 2.5, 1.0), 8.0)] if lights is None else list(lights)
    if sky is not None:
        lights.append(EnvironmentLight(sky))
    return Scene(objects, lights, camera)


def ceiling_panel(size: float = 1.2, height: float = 2.8) -> Mesh:
    """A square quad of side `size` (m) at y = `height`, centred on the y axis and facing down (-y): an area
    light's mesh for sphere_in_a_corner."""
    h = size / 2
    V = torch.tensor([[-h, height, -h], [h, height, -h], [h, height, h], [-h, height, h]])
    return Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3]]))


def _quad(corners) -> Mesh:
    """Two triangles over four corners [4, 3] given in order around the quad."""
    return Mesh(torch.tensor(corners, dtype=torch.float32), torch.tensor([[0, 1, 2], [0, 2, 3]]))


def cornell_box(width: int = 256, height: int = 256) -> Scene:
    """The Cornell box: a 2 m room (x in [-1, 1], y in [0, 2], z in [-1, 1], open towards +z) with a white floor,
    ceiling and back wall (objects 0-2), a red left wall (3) and a green right wall (4), a tall and a short
    white box (5, 6), lit by a 0.5 m square area light under the ceiling facing down (radiance (17, 12, 4) W
    m^-2 sr^-1); the camera looks in from 3.9 m in front (40 degrees vertical fov). The reflectances are the
    classic ones' RGB values; light reaches most of the room only by bouncing."""
    white, red, green = Diffuse((0.73, 0.73, 0.73)), Diffuse((0.63, 0.065, 0.05)), Diffuse((0.14, 0.45, 0.091))
    walls = [([[-1, 0, 1], [1, 0, 1], [1, 0, -1], [-1, 0, -1]], white),       # floor, facing +y
             ([[-1, 2, -1], [1, 2, -1], [1, 2, 1], [-1, 2, 1]], white),       # ceiling, facing -y
             ([[-1, 0, -1], [1, 0, -1], [1, 2, -1], [-1, 2, -1]], white),     # back wall, facing +z
             ([[-1, 0, 1], [-1, 0, -1], [-1, 2, -1], [-1, 2, 1]], red),       # left wall, facing +x
             ([[1, 0, -1], [1, 0, 1], [1, 2, 1], [1, 2, -1]], green)]         # right wall, facing -x
    objects = [Object(_quad(c), m) for c, m in walls]
    for size, turn, place in (((0.6, 1.2, 0.6), 0.3, (-0.35, 0.0, -0.3)), ((0.6, 0.6, 0.6), -0.3, (0.35, 0.0, 0.35))):
        pose = Pose(Rotation.from_axis_angle(torch.tensor([0.0, turn, 0.0])), torch.tensor(place))
        objects.append(Object(box(size, (0, size[1] / 2, 0)), Diffuse((0.73, 0.73, 0.73)), pose))
    panel = _quad([[-0.25, 1.98, -0.25], [0.25, 1.98, -0.25], [0.25, 1.98, 0.25], [-0.25, 1.98, 0.25]])
    camera = Camera.look_at(eye=(0, 1, 3.9), target=(0, 1, 0), up=(0, 1, 0), fov_y_deg=40.0, width=width,
                            height=height)
    return Scene(objects, [AreaLight(panel, (17.0, 12.0, 4.0))], camera)
