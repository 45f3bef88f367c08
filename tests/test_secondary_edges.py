"""The contours seen from surface points (render/boundary/secondary_edges.py): the boundary term of a point's visibility
integral against its closed form and against central differences of a Monte Carlo estimate of it; in the direct
integrator (the sky past contours) and the path tracer (everything past them), whole gradients against central
differences with common random numbers."""

from __future__ import annotations

import importlib

import pytest
import torch

import invrender as ir
from invrender.diagnostics.gradcheck import gradcheck
from invrender.models import icosphere
from invrender.models.scenes import _quad, sphere_in_a_corner
from invrender.render.interaction import Surface
from invrender.render.sampling import frame, square_to_cosine_hemisphere
from invrender.render.world import trace

secondary = importlib.import_module("invrender.render.boundary.secondary_edges")
shadows_seen = importlib.import_module("invrender.render.boundary.secondary_shadows")
render_module = importlib.import_module("invrender.render.render")

ALBEDO = 0.8


def _floor_and_sphere(t: torch.Tensor, subdivisions: int = 3) -> ir.Scene:
    """A 6 m floor quad at y = 0 and a sphere of radius 0.3 m at t, under a sky of radiance 1."""
    floor = _quad([[-3, 0, -3], [-3, 0, 3], [3, 0, 3], [3, 0, -3]])
    sphere = icosphere(subdivisions, 0.3)
    sphere = ir.Mesh(sphere.vertices, sphere.faces)  # flat shaded
    camera = ir.Camera.look_at(eye=(0.5, 2.0, 0.0), target=(0.5, 0, 0), up=(1, 0, 0), fov_y_deg=40.0, width=8,
                               height=8)
    return ir.Scene([ir.Object(floor, ir.Diffuse(ALBEDO)), ir.Object(sphere, ir.Diffuse(0.5), ir.Pose(translation=t))],
                    [ir.EnvironmentLight(1.0)], camera)


def _world(scene: ir.Scene, detach: bool = False):
    """The rendered world of `scene` (its tensors as they are, or detached)."""
    P = scene.parameters()
    return render_module.make_job(scene, "direct", 1, 0, (), True, "auto", 1 << 20, None).world(
        {k: v.detach() for k, v in P.items()} if detach else P)


def _contour_gradient(scene: ir.Scene, t: torch.Tensor, x: torch.Tensor, n: torch.Tensor, N: int) -> torch.Tensor:
    """d/dt of I(x) = int f L_sky V dw at N copies of the point x [3] with normal n [3] (x may move with t), by
    the contour term alone (the integrand is constant elsewhere: a diffuse point under a uniform sky)."""
    world = _world(scene)
    X, nn = x[None].expand(N, 3), n[None].expand(N, 3).contiguous()
    S = Surface(X, nn, nn, None, torch.zeros(N, dtype=torch.bool), torch.zeros(N, 3))

    def sky(b, o, d, hits, counter):
        return torch.where((hits[1] < 0)[:, None], torch.ones_like(d), torch.zeros_like(d))

    rows, coef, motion = secondary.contour_samples(world, torch.zeros(N, dtype=torch.int64), S, nn, ir.Diffuse(ALBEDO),
                                                   {"albedo": torch.full((3,), ALBEDO)}, torch.arange(N), 7, sky)
    assert rows.numel() > 0.002 * N
    return torch.autograd.grad((coef[:, 0].detach() * motion).sum() / N, t)[0]


def _visibility_integral(scene: ir.Scene, x: torch.Tensor, n: torch.Tensor, M: int = 2_000_000) -> float:
    """I(x) by M cosine-distributed directions (the same M for every call: common random numbers)."""
    world = _world(scene, detach=True)
    g = torch.Generator().manual_seed(1)
    local = square_to_cosine_hemisphere(torch.rand(M, generator=g), torch.rand(M, generator=g))
    s, t = frame(n[None])
    d = local[:, :1] * s + local[:, 1:2] * t + local[:, 2:] * n[None]
    _, obj, _ = trace(world, torch.zeros(M, dtype=torch.int64), (x + 1e-4 * n)[None].expand(M, 3), d)
    return ALBEDO * float((obj < 0).float().mean())


def test_contour_term_under_a_sphere_matches_the_closed_form():
    """A floor point straight below a sphere (centre height h, radius R) sees the sky but for the sphere's cone:
    I = albedo L (1 - R^2 / h^2), so dI/dh = 2 albedo L R^2 / h^3 (2.25 at R = 0.3, h = 0.4); a faceted sphere's
    outline is a little smaller (5 subdivisions: within 1 %)."""
    t = torch.tensor([0.2, 0.4, 0.0], requires_grad=True)
    g = _contour_gradient(_floor_and_sphere(t, 5), t, torch.tensor([0.2, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]),
                          1_000_000)
    exact = 2 * ALBEDO * 0.3 ** 2 / 0.4 ** 3
    assert abs(float(g[1]) / exact - 1) < 0.03, (g, exact)
    assert float(g[[0, 2]].abs().max()) < 0.03 * exact, g


@pytest.mark.parametrize("case", ["floor point beside the sphere", "point on the moving sphere"])
def test_contour_term_matches_differences_of_the_visibility_integral(case):
    """Off the axis (no closed form), and at a point that moves with the sphere (its view of the floor's far edges
    shifts): the contour term against central differences of a Monte Carlo estimate with common directions."""
    t = torch.tensor([0.2, 0.4, 0.0], requires_grad=True)
    scene = _floor_and_sphere(t)
    if case == "point on the moving sphere":
        n = torch.nn.functional.normalize(torch.tensor([0.5, -0.7, 0.2]), dim=0)
        offset = 0.302 * n  # just outside the faceted sphere
        point = lambda tt: tt + offset  # noqa: E731
    else:
        n = torch.tensor([0.0, 1.0, 0.0])
        point = lambda tt: torch.tensor([0.5, 0.0, 0.0])  # noqa: E731
    g = _contour_gradient(scene, t, point(t), n, 300_000)
    h, fd = 0.01, []
    with torch.no_grad():
        for c in range(3):
            e = torch.zeros(3)
            e[c] = h
            sums = []
            for tt in (t.detach() + e, t.detach() - e):
                scene.objects[1].pose.translation = tt
                sums.append(_visibility_integral(scene, point(tt), n))
            fd.append((sums[0] - sums[1]) / (2 * h))
    fd = torch.tensor(fd)
    assert float((g - fd).norm() / fd.norm()) < 0.08, (g, fd)


def test_shadow_seen_from_a_wall_point_matches_differences():
    """A point beside the floor sees the sphere's shadow on it (a point light) and the sphere itself: the light it
    receives from the floor changes where the shadow edge moves over the floor (secondary_shadows.py) and where the
    sphere's contour moves over the lit floor (secondary_edges.py). Their sum against central differences of a
    Monte Carlo estimate of int f L_floor dw with common directions (each term alone is far from it)."""
    from invrender.render.integrators.direct import shadow_ray
    from invrender.render.interaction import surface
    from invrender.render.world import occluded

    t = torch.tensor([0.2, 0.4, 0.0], requires_grad=True)
    scene = _floor_and_sphere(t)
    light = torch.tensor([1.0, 2.0, 0.5])
    scene.lights = [ir.PointLight(light, 5.0)]
    x, n = torch.tensor([-1.5, 0.8, 0.3]), torch.nn.functional.normalize(torch.tensor([1.0, -0.5, 0.0]), dim=0)
    N = 300_000
    world = _world(scene)
    X, nn = x[None].expand(N, 3), n[None].expand(N, 3).contiguous()
    S = Surface(X, nn, nn, None, torch.zeros(N, dtype=torch.bool), torch.zeros(N, 3))
    b0 = torch.zeros(N, dtype=torch.int64)
    material, mp = ir.Diffuse(ALBEDO), {"albedo": torch.full((3,), ALBEDO)}

    def floor_light(w, b, o, d, prim):
        """The point light's contribution at the floor points hit by rays (o, d), towards o [n]."""
        Sy = surface(w, 0, b, o, d, prim)
        wi, Li, dist = shadow_ray(w, Sy, "point", {"position": light, "intensity": torch.tensor(5.0)})
        V = ~occluded(w, b, Sy.x + Sy.ng * 1e-4, wi, dist - 2e-4)
        return ALBEDO / torch.pi * (Sy.ns * wi).sum(-1).clamp_min(0) * Li[:, 0] * V

    def past(b, o, d, hits, counter):
        out = torch.zeros(o.shape[0], 3)
        on = (hits[1] == 0).nonzero()[:, 0]
        if on.numel():
            out[on] = floor_light(world, b[on], o[on], d[on], hits[2][on])[:, None]
        return out

    _, c1, m1 = shadows_seen.shadow_samples(world, b0, S, nn, material, mp, torch.arange(N), 7, 0)
    _, c2, m2 = secondary.contour_samples(world, b0, S, nn, material, mp, torch.arange(N), 9, past)
    shadow = torch.autograd.grad((c1[:, 0] * m1).sum() / N, t)[0]
    contour = torch.autograd.grad((c2[:, 0] * m2).sum() / N, t)[0]

    def integral(tt: torch.Tensor, M: int = 2_000_000) -> float:
        scene.objects[1].pose.translation = tt
        w = _world(scene, detach=True)
        g = torch.Generator().manual_seed(1)
        local = square_to_cosine_hemisphere(torch.rand(M, generator=g), torch.rand(M, generator=g))
        s1, s2 = frame(n[None])
        d = local[:, :1] * s1 + local[:, 1:2] * s2 + local[:, 2:] * n[None]
        b, o = torch.zeros(M, dtype=torch.int64), (x + 1e-4 * n)[None].expand(M, 3)
        _, obj, prim = trace(w, b, o, d)
        on = (obj == 0).nonzero()[:, 0]
        return ALBEDO * float(floor_light(w, b[on], o[on], d[on], prim[on]).sum()) / M

    h, fd = 0.01, []
    with torch.no_grad():
        for c in range(3):
            e = torch.zeros(3)
            e[c] = h
            fd.append((integral(t.detach() + e) - integral(t.detach() - e)) / (2 * h))
    fd = torch.tensor(fd)
    assert float((shadow + contour - fd).norm() / fd.norm()) < 0.08, (shadow, contour, fd)
    for part in (shadow, contour):
        assert float((part - fd).norm() / fd.norm()) > 0.3, (shadow, contour, fd)


def test_direct_integrator_sky_seen_past_contours(monkeypatch):
    """A sphere hovering over a floor under a sky, seen from the side: the floor beneath it sees less sky where the
    sphere's contour moves. The direct integrator's gradient with the sky contours' term against central
    differences; without it the autodiff was (-17.7, -106, -55.5) against (-9.7, -72.5, -84.4) +- (5.1, 3.4, 4.2)
    (32 px, 64 spp, 12 seeds)."""
    scene = _floor_and_sphere(torch.tensor([0.2, 0.4, 0.0]))
    scene.camera = ir.Camera.look_at(eye=(0.2, 0.6, 2.5), target=(0.2, 0.3, 0), up=(0, 1, 0), fov_y_deg=40.0,
                                     width=32, height=32)
    r = gradcheck(scene, "objects.1.pose.translation", spp=64, seeds=8)
    assert r.passed, str(r)
    boundary = importlib.import_module("invrender.render.boundary")
    monkeypatch.setattr(boundary, "sky_contour_loss", lambda *a: torch.zeros(()))
    without = gradcheck(scene, "objects.1.pose.translation", spp=64, seeds=8)
    assert not without.passed, str(without)  # the check can tell


def test_path_tracer_gradient_under_a_sky_through_bounces():
    """sphere_in_a_corner lit by a sky alone, depth 3: the light the sphere takes from, and throws on, the walls
    changes where they see its contour. Without the contour term the autodiff is (4.0, 3.4, 7.9) against central
    differences (-3.2, 2.0, -7.5) (32 px, 64 spp, depth 2, 16 seeds)."""
    scene = sphere_in_a_corner(24, 24, sky=0.5, lights=[])
    r = gradcheck(scene, "objects.3.pose.translation", integrator="path", spp=32, seeds=8, max_depth=3)
    assert r.passed, str(r)
