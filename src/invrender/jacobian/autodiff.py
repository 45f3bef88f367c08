"""The exact feature Jacobian from the renderer's own derivatives (boundary terms included), for dense
differentiable features.

For the pose of object i held as (R₀, t₀) and the local step δ = (δω, δt) of the manifold (R ← exp([δω]×) R₀,
t ← t₀ + δt), the tangents of the scene parameters along the P = 6 axes e_k are

    ∂R/∂δω_k = [e_k]× R₀,   ∂t/∂δt_k = e_k                                         (the retraction at δ = 0)

`ir.render_derivatives` gives the image I(x) and its K = 6 directional derivatives ∂I/∂δ_k (interior term by
forward-mode autodiff of the integrand, boundary term by edge sampling), and the chain rule through the
features f = F(I) gives the columns

    J[:, k] = ∂F/∂I · ∂I/∂δ_k,

computed as one Jacobian-vector product of the (batched) feature map at the K-fold repeated image, whose
tangent batch is the K derivative images (each image of a batch is featurised on its own). With the light
(`optim.LitPose`, P = 9) the sun's direction adds two tangents along the basis of the manifold's tangent plane,
and the exposure s, as the image is s I, the column ∂F/∂I · s I.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch

from ..optim.jacobian_source import JacobianEstimate, JacobianSource, check_f0
from ..optim.manifold import LitPose, tangent_basis
from ..render.derivatives import render_derivatives
from ..render.render import ForwardRecord
from ..scene.light import DirectionalLight
from ..scene.pose import Pose, Rotation, hat
from ..scene.scene import Scene

if TYPE_CHECKING:
    from ..features.base import Features
    from ..optim.problem import LeastSquaresProblem


def pose_directions(scene: Scene, object_index: int) -> list[dict[str, torch.Tensor]]:
    """The K = 6 tangent directions of the pose step δ = (δω, δt) at the object's pose, for render_derivatives:
    dω = e_k -> {rotation: [e_k]× R₀ [3, 3]}, dt = e_k -> {translation: e_k [3]}, with the rotation held as a
    matrix (Rotation kind "matrix"). The unused parameter of each direction gets a zero tangent."""
    pose = scene.objects[object_index].pose
    if pose.rotation.kind != "matrix":
        raise ValueError(f"scene: object {object_index}'s rotation must be held as a matrix, got {pose.rotation.kind}")
    R0, t0 = pose.R, pose.translation
    rot, trans = f"objects.{object_index}.pose.rotation", f"objects.{object_index}.pose.translation"
    E = torch.eye(3, dtype=R0.dtype, device=R0.device)
    dR = hat(E) @ R0                                                   # [e_k]× R₀ [3, 3, 3]
    zR, zt = torch.zeros_like(R0), torch.zeros_like(t0)
    return ([{rot: dR[k], trans: zt} for k in range(3)]
            + [{rot: zR, trans: E[k].to(t0.dtype)} for k in range(3)])


class AutodiffJacobian(JacobianSource):
    """J = ∂F/∂I ∂I/∂δ [M, 6] from ir.render_derivatives (see the module docstring), for the pose problem of
    `scene.objects[object_index]`.

    scene: the ir.Scene the problem renders (e.g. `InvrenderBackend.scene`); only the moving object's pose
        is replaced by x at each call. features: the problem's extractor (the same object, so that it is
        linearised at x as the problem is); it must be torch-differentiable (`features.differentiable`).
    spp, seed: the render's samples per pixel and seed (the problem's own, for the same image noise).
    forward_records: where to look for a forward pass already rendered at x with this spp and seed, e.g.
        `InvrenderBackend.record_at` (the solver's trial render at the pose it just accepted), replayed instead of
        rendering the image once more.
    `renders` counts one differentiable render pass per call (the K derivative images come with it).
    """

    def __init__(self, scene: Scene, features: Features, object_index: int = 0, spp: int = 8, seed: int = 0,
                 boundary: bool = True, boundary_samples: int | None = None,
                 forward_records: Callable[[Pose], ForwardRecord | None] | None = None):
        if not isinstance(scene, Scene):
            raise ValueError(f"scene: expected an ir.Scene, got {type(scene).__name__}")
        if not isinstance(object_index, int) or not 0 <= object_index < len(scene.objects):
            raise ValueError(f"object_index: expected an index in [0, {len(scene.objects)}), got {object_index!r}")
        if not getattr(features, "differentiable", False):
            raise ValueError(f"features: {type(features).__name__} is not torch-differentiable; the autodiff "
                             "Jacobian needs dense features (intensity, rgb, gradient, edge_distance, mobilenet_v2)")
        self.scene, self.features, self.object_index = scene, features, object_index
        self.spp, self.seed, self.boundary, self.boundary_samples = spp, seed, boundary, boundary_samples
        self.forward_records = forward_records

    def scene_at(self, x: Pose) -> Scene:
        """The scene with the moving object at the single pose x, its rotation held as a matrix."""
        if not isinstance(x, Pose) or x.batch_size is not None:
            raise ValueError(f"x: expected a single (unbatched) ir.Pose, got {x!r:.80}")
        dtype = self.scene.objects[self.object_index].mesh.vertices.dtype
        pose = Pose(Rotation("matrix", x.R.detach().to(dtype)), x.translation.detach().to(dtype))
        return self.scene.with_pose(self.object_index, pose)

    def _lit_scene(self, x: LitPose) -> tuple[Scene, list[dict[str, torch.Tensor]]]:
        """The scene at x's pose and sun, and the 8 tangent directions of δ = (δω, δt, δa, δb): the pose's, then
        the sun's direction along the tangent basis (e₁, e₂) of `lit_pose_manifold` (the light's direction is
        normalised where it is used, so a unit tangent ⊥ d turns it at unit rate)."""
        scene = self.scene_at(x.pose)
        j = scene.sun_index()
        dtype = self.scene.objects[self.object_index].mesh.vertices.dtype
        sun = x.sun.detach().to(dtype)
        scene = scene.with_light(j, DirectionalLight(sun, scene.lights[j].irradiance))
        e1, e2 = tangent_basis(sun.double())
        name = f"lights.{j}.direction"
        return scene, pose_directions(scene, self.object_index) + [{name: e1.to(dtype)}, {name: e2.to(dtype)}]

    def __call__(self, problem: LeastSquaresProblem, x: Any, f0: torch.Tensor) -> JacobianEstimate:
        check_f0(f0)
        lit = isinstance(x, LitPose)
        if problem.num_params != (9 if lit else 6):
            raise ValueError(f"problem: expected a pose problem with {9 if lit else 6} DoF, got {problem.num_params}")
        if lit:
            scene, directions = self._lit_scene(x)
            forward = None
        else:
            scene = self.scene_at(x)
            directions = pose_directions(scene, self.object_index)
            forward = None if self.forward_records is None else self.forward_records(x)
        image, d_images = render_derivatives(scene, directions, spp=self.spp, seed=self.seed, boundary=self.boundary,
                                             boundary_samples=self.boundary_samples, forward=forward)
        image, d_images = image.detach(), d_images.detach().to(image.dtype)
        if lit:  # the image s I: ∂(s I)/∂δ_k = s ∂I/∂δ_k, ∂(s I)/∂log s = s I
            s = torch.exp(x.log_exposure.detach().to(image.dtype))
            image, d_images = s * image, torch.cat([s * d_images, (s * image)[None]])
        K = d_images.shape[0]
        primal = image.expand(K, *image.shape).contiguous()             # [K, H, W, 3]
        _, df = torch.func.jvp(self.features, (primal,), (d_images,))    # [K, M]
        J = df.T                                                        # J[:, k] = ∂F/∂I ∂I/∂δ_k [M, 6]
        if J.shape[0] != f0.numel():
            raise ValueError(f"features: the Jacobian has {J.shape[0]} rows, f0 {f0.numel()}")
        return JacobianEstimate(J.to(f0.dtype), renders=1)
