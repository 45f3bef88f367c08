"""The scene as the renderer sees it: per-view world-space tensors built from named parameters.

`build_world(scene, P)` reads every differentiable quantity from the dict P (name -> tensor, as given by
Scene.parameters()), so that the backward pass can rebuild the same world from fresh leaves and replay.
B is the number of views: cameras [B] and object poses [B] or [1] (broadcast).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..accel import RayAccel, make_accel
from ..scene.camera import Camera
from ..scene.cleaning import clean_mesh, warn_uncleaned
from ..scene.light import AreaLight, DirectionalLight, EnvironmentLight, PointLight
from ..scene.material import Diffuse
from ..scene.mesh import Mesh
from ..scene.pose import Rotation
from ..scene.scene import Object, Scene
from ..vecmath import normalize
from .sampling.emitters import AreaSampler, EnvironmentSampler


@dataclass
class ObjectWorld:
    """One object in every view: R [Bp, 3, 3], t [Bp, 3] (object to world), Bp in {1, B}."""

    source: Object
    mesh: Mesh  # the mesh rendered: the source's, or its cleaned visible surface (scene/cleaning.py)
    R: torch.Tensor
    t: torch.Tensor
    vertices: torch.Tensor  # [V, 3] object frame
    vertex_normals: torch.Tensor | None  # [V, 3] object frame (smooth shading) or None (flat)
    faces: torch.Tensor
    accel: RayAccel
    world_vertices: torch.Tensor  # [Bp, V, 3], X = R X_o + t
    _face_normals: torch.Tensor | None = None  # [F, 3] object frame, e1 x e2 (not unit), made on first use
    emission: torch.Tensor | None = None  # an area light's radiance [3] from its faces' front sides, else None

    def view(self, b: torch.Tensor) -> torch.Tensor:
        """Index of the pose used by views b [N]."""
        return b if self.R.shape[0] > 1 else torch.zeros_like(b)

    def triangles(self, b: torch.Tensor, prim: torch.Tensor) -> torch.Tensor:
        """World-space triangles [N, 3 (corner), 3] of primitives prim [N] in views b [N]."""
        Vw = self.world_vertices
        if Vw.shape[0] == 1:
            return Vw[0][self.faces[prim]]
        return Vw[self.view(b)[:, None], self.faces[prim]]

    @property
    def object_face_normals(self) -> torch.Tensor:
        """e1 x e2 [F, 3] of every face in the object frame (not unit, no gradient), made on first use."""
        if self._face_normals is None:
            tri = self.vertices.detach()[self.faces]
            self._face_normals = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return self._face_normals

    @property
    def cofactor(self) -> torch.Tensor:
        """det(R) R^-1 [Bp, 3, 3] (no gradient): for row vectors n, n @ cofactor = (cof(R) n)^T, the map that
        takes object-frame edge cross products to world-space ones for any invertible R (also a finite-difference
        step off a rotation matrix)."""
        R = self.R.detach()
        return torch.linalg.inv(R) * torch.linalg.det(R).sign()[:, None, None]

    def face_normals(self, b: torch.Tensor, prim: torch.Tensor) -> torch.Tensor:
        """Unit geometric normals [N, 3] (world, winding order, no gradient) of primitives prim [N] in views b."""
        cof = self.cofactor
        n = self.object_face_normals[prim]
        n = n @ cof[0] if cof.shape[0] == 1 else (n[:, None, :] @ cof[self.view(b)])[:, 0]
        return normalize(n)

    def rotate(self, b: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """Object-frame vectors n [N, 3] of views b to world coordinates, R n."""
        if self.R.shape[0] == 1:
            return n @ self.R[0].T
        return (self.R[self.view(b)] @ n[..., None])[..., 0]


@dataclass
class World:
    B: int
    H: int
    W: int
    fx: torch.Tensor  # [B]
    fy: torch.Tensor
    cx: torch.Tensor
    cy: torch.Tensor
    R_c: torch.Tensor  # [B, 3, 3] world to camera
    t_c: torch.Tensor  # [B, 3]
    objects: list[ObjectWorld]
    lights: list[tuple[str, dict[str, torch.Tensor], object]]
    extent: float  # scene size (m), for ray offsets
    material_params: list[dict[str, torch.Tensor]]  # per object, from P
    merged: tuple[RayAccel, torch.Tensor] | None = None  # one world-space BVH over all objects, face offsets [n+1]
    emitters: dict[int, int] = field(default_factory=dict)  # area light index -> its object's index in objects
    memo: dict = field(default_factory=dict)  # what the integrators derive from this world once: light samplers, ...

    @property
    def centers(self) -> torch.Tensor:
        """Camera centres in world coordinates [B, 3], C = -R^T t."""
        return -(self.R_c.transpose(-1, -2) @ self.t_c[..., None])[..., 0]

    @property
    def ray_eps(self) -> float:
        return 2e-5 * self.extent

    def area_sampler(self, l_idx: int) -> AreaSampler:
        """The point sampler of area light l_idx (made on first use)."""
        if ("area", l_idx) not in self.memo:
            ow = self.objects[self.emitters[l_idx]]
            self.memo["area", l_idx] = AreaSampler(ow.world_vertices[0][ow.faces])
        return self.memo["area", l_idx]

    def environment_sampler(self) -> EnvironmentSampler | None:
        """The direction sampler of the environment light (made on first use), or None without one."""
        if "environment" not in self.memo:
            env = next(((params, src) for kind, params, src in self.lights if kind == "environment"), None)
            self.memo["environment"] = None if env is None else EnvironmentSampler(env[1], env[0]["radiance"])
        return self.memo["environment"]

    def environment(self) -> EnvironmentLight | None:
        envs = [src for kind, _, src in self.lights if kind == "environment"]
        return envs[0] if envs else None


def build_world(scene: Scene, P: dict[str, torch.Tensor], backend: str = "auto", clean: bool = True) -> World:
    """World from the scene structure and parameter tensors P (see Scene.parameters()). clean: render each
    rigid object's cleaned visible surface (scene/cleaning.py: repeated faces dropped, closed parts united);
    an object whose vertices require gradients is rendered as given, with a warning when cleaning would have
    changed it."""
    B = scene.batch_size
    cams: list[Camera] = scene.cameras
    prefix = ["camera"] if len(cams) == 1 and isinstance(scene.camera, Camera) else [f"cameras.{i}" for i in
                                                                                       range(len(cams))]

    def stack(key):
        t = torch.stack([P[f"{p}.{key}"] for p in prefix])
        return t.expand(B, *t.shape[1:]) if t.shape[0] == 1 else t

    E = stack("extrinsics")
    objects = []
    lo, hi = [], []
    for i, o in enumerate(scene.objects):
        rot = Rotation(o.pose.rotation.kind, P[f"objects.{i}.pose.rotation"]).matrix
        t = P[f"objects.{i}.pose.translation"]
        R = rot.reshape(-1, 3, 3)
        t = t.reshape(-1, 3)
        Bp = max(R.shape[0], t.shape[0])
        R, t = R.expand(Bp, 3, 3), t.expand(Bp, 3)
        V = P[f"objects.{i}.mesh.vertices"]
        mesh = o.mesh
        if clean and not V.requires_grad:
            mesh = clean_mesh(mesh).mesh
            V = mesh.vertices
        elif clean:
            warn_uncleaned(mesh, f"objects[{i}]")
        if mesh.shading == "flat":
            vn = None
        elif mesh.normals is not None:
            vn = mesh.normals
        else:
            vn = mesh.vertex_normals(V)
        accel = make_accel(V, mesh.faces, backend)
        Vw = V[None] @ R.transpose(-1, -2) + t[:, None, :]
        objects.append(ObjectWorld(o, mesh, R, t, V, vn, mesh.faces, accel, Vw))
    emitters = {}
    for i, light in enumerate(scene.lights):  # area lights: black, opaque objects that emit from their front
        if isinstance(light, AreaLight):
            R = Rotation(light.pose.rotation.kind, P[f"lights.{i}.pose.rotation"]).matrix.reshape(1, 3, 3)
            t = P[f"lights.{i}.pose.translation"].reshape(1, 3)
            V = P[f"lights.{i}.mesh.vertices"]
            Vw = V[None] @ R.transpose(-1, -2) + t[:, None, :]
            emitters[i] = len(objects)
            objects.append(ObjectWorld(Object(light.mesh, Diffuse(0.0), light.pose), light.mesh, R, t, V, None,
                                       light.mesh.faces, make_accel(V, light.mesh.faces, backend), Vw,
                                       emission=P[f"lights.{i}.radiance"]))
    for ow in objects:
        lo.append(ow.world_vertices.detach().amin((0, 1)))
        hi.append(ow.world_vertices.detach().amax((0, 1)))
    extent = float((torch.stack(hi).amax(0) - torch.stack(lo).amin(0)).norm()) or 1.0
    lights = []
    for i, light in enumerate(scene.lights):
        kind = {PointLight: "point", DirectionalLight: "directional", EnvironmentLight: "environment",
                AreaLight: "area"}[type(light)]
        params = {k: P[f"lights.{i}.{k}"] for k in light.parameters()}
        lights.append((kind, params, light))
    material_params = [{k: P[f"objects.{i}.material.{k}"] for k in o.material.parameters()}
                       for i, o in enumerate(scene.objects)] + [{"albedo": torch.zeros(3)} for _ in emitters]
    return World(B, cams[0].height, cams[0].width, stack("fx"), stack("fy"), stack("cx"), stack("cy"),
                 E[:, :3, :3], E[:, :3, 3], objects, lights, extent, material_params, _merged(objects, backend),
                 emitters)


def _merged(objects: list[ObjectWorld], backend: str) -> tuple[RayAccel, torch.Tensor] | None:
    """For several objects with one pose each: a single world-space BVH over all their triangles (one ray query
    instead of one per object: a query costs about as much per ray for 2 triangles as for 20,000), cached on the
    world-space vertices, and the face offsets [n + 1] that map its triangle index back to (object, prim)."""
    if len(objects) < 2 or any(ow.world_vertices.shape[0] != 1 for ow in objects):
        return None
    offsets, vertices, faces, first_vertex = [0], [], [], 0
    for ow in objects:
        faces.append(ow.faces + first_vertex)
        vertices.append(ow.world_vertices[0].detach())
        first_vertex += ow.world_vertices.shape[1]
        offsets.append(offsets[-1] + ow.faces.shape[0])
    accel = make_accel(torch.cat(vertices), torch.cat(faces), backend)
    return accel, torch.tensor(offsets, dtype=torch.int64, device=faces[0].device)


def camera_rays(world: World, b: torch.Tensor, px: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through image points px [N, 2] (pixels, OpenCV) of views b [N]: origins, unit directions [N, 3]."""
    if world.B == 1:  # one view: broadcast instead of gathering a camera per ray
        dc = torch.stack([(px[:, 0] - world.cx[0]) / world.fx[0], (px[:, 1] - world.cy[0]) / world.fy[0],
                          torch.ones_like(px[:, 0])], -1)
        d = dc @ world.R_c[0]
        return world.centers[0].expand_as(d), normalize(d)
    dc = torch.stack([(px[:, 0] - world.cx[b]) / world.fx[b], (px[:, 1] - world.cy[b]) / world.fy[b],
                      torch.ones_like(px[:, 0])], -1)
    d = (world.R_c[b].transpose(-1, -2) @ dc[..., None])[..., 0]
    return world.centers[b], normalize(d)


def to_camera(world: World, b: torch.Tensor, X: torch.Tensor, translate: bool = True) -> torch.Tensor:
    """World points X [N, 3] in the camera frames of views b [N], R_c X + t_c (without `translate`: vectors,
    R_c X)."""
    if world.B == 1:
        Xc = X @ world.R_c[0].T
        return Xc + world.t_c[0] if translate else Xc
    Xc = (world.R_c[b] @ X[..., None])[..., 0]
    return Xc + world.t_c[b] if translate else Xc


def project(world: World, b: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World points X [N, 3] seen in views b [N] -> pixels [N, 2], depth [N]."""
    Xc = to_camera(world, b, X)
    z = Xc[:, 2]
    zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    return torch.stack([world.fx[b] * Xc[:, 0] / zs + world.cx[b], world.fy[b] * Xc[:, 1] / zs + world.cy[b]], -1), z


def project_jacobian(world: World, b: torch.Tensor, y: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """d pi(y) = J_pi(y) dy [N, 2] pixels for world points y [N, 3] and displacements dy [N, 3], the cameras held
    fixed (differentiable in dy only)."""
    R_c, t_c = world.R_c.detach()[b], world.t_c.detach()[b]
    Yc = (R_c @ y.detach()[..., None])[..., 0] + t_c
    dYc = (R_c @ dy[..., None])[..., 0]
    Z = Yc[:, 2]
    fx, fy = world.fx.detach()[b], world.fy.detach()[b]
    return torch.stack([fx * (dYc[:, 0] / Z - Yc[:, 0] * dYc[:, 2] / Z**2),
                        fy * (dYc[:, 1] / Z - Yc[:, 1] * dYc[:, 2] / Z**2)], -1)


@torch.no_grad()
def trace(world: World, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, s_max: torch.Tensor | None = None,
          barycentrics: bool = False) -> tuple[torch.Tensor, ...]:
    """Nearest hit of rays (world frame) of views b over all objects -> (s [N], object [N] (-1: miss), prim [N]),
    and with `barycentrics` the hit's (b1, b2) [N, 2] in its triangle."""
    if world.merged is not None:
        accel, offsets = world.merged
        s, p, *b12 = accel.intersect(o.detach(), d.detach(), s_max, barycentrics)
        obj = torch.searchsorted(offsets[1:], p, right=True)
        miss = p < 0
        out = s, torch.where(miss, -1, obj), torch.where(miss, -1, p - offsets[obj.clamp_max(len(offsets) - 2)])
        return (*out, *b12)
    N = o.shape[0]
    s_best = torch.full((N,), float("inf"), device=o.device)
    obj = torch.full((N,), -1, dtype=torch.int64, device=o.device)
    prim = torch.full((N,), -1, dtype=torch.int64, device=o.device)
    b_best = torch.zeros(N, 2, device=o.device)
    for j, ow in enumerate(world.objects):
        oo, dd = _to_object(ow, b, o.detach(), d.detach())
        s, p, *b12 = ow.accel.intersect(oo, dd, s_max, barycentrics)
        better = s < s_best
        s_best = torch.where(better, s, s_best)
        obj = torch.where(better, torch.full_like(obj, j), obj)
        prim = torch.where(better, p, prim)
        if barycentrics:
            b_best = torch.where(better[:, None], b12[0], b_best)
    return (s_best, obj, prim, b_best) if barycentrics else (s_best, obj, prim)


@torch.no_grad()
def occluded(world: World, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor, s_max: torch.Tensor | None = None,
             from_surface: bool = False) -> torch.Tensor:
    """bool [N]: the segment o + s d, 0 < s < s_max, hits any object. `from_surface`: the rays leave surface
    points o (no offset) and the faces whose plane passes within ray_eps of o are not counted (RayAccel.occluded)."""
    start_eps = world.ray_eps if from_surface else 0.0
    if world.merged is not None:
        return world.merged[0].occluded(o.detach(), d.detach(), s_max, start_eps)
    hit = torch.zeros(o.shape[0], dtype=torch.bool, device=o.device)
    for ow in world.objects:
        oo, dd = _to_object(ow, b, o.detach(), d.detach())
        hit |= ow.accel.occluded(oo, dd, s_max, start_eps)
    return hit


def _to_object(ow: ObjectWorld, b: torch.Tensor, o: torch.Tensor, d: torch.Tensor):
    """World rays to the object's frame, X_o = R^-1 (X - t). The map is affine, so the ray parameter s is the
    same in both frames (exactly, even for a matrix that is not quite a rotation, e.g. a finite-difference step)."""
    Rinv = torch.linalg.inv(ow.R.detach()).transpose(-1, -2)  # rows: (R^-1)^T, for row vectors
    t = ow.t.detach()
    if Rinv.shape[0] == 1:
        if o.shape[0] and o.stride(0) == 0:  # one shared origin (camera rays): transform it once
            return ((o[:1] - t[0]) @ Rinv[0]).expand_as(o), d @ Rinv[0]
        return (o - t[0]) @ Rinv[0], d @ Rinv[0]
    bi = ow.view(b)
    Rb = Rinv[bi]
    return ((o - t[bi])[:, None, :] @ Rb)[:, 0], (d[:, None, :] @ Rb)[:, 0]
