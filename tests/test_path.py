"""The path tracer (integrator="path"): its sampling routines against their densities, its estimates against
the direct integrator and closed forms, and its Path Replay Backpropagation against central finite differences
with common random numbers. (Images against Mitsuba 3's `path`: tests/test_crosscheck_mitsuba.py.)"""

from __future__ import annotations

import math

import pytest
import torch

import invrender as ir
from invrender.diagnostics.gradcheck import gradcheck, smooth_weights
from invrender.models import box, icosphere
from invrender.models.scenes import ceiling_panel, sphere_in_a_corner
from invrender.render.sampling import bsdf, uniform
from invrender.render.sampling.emitters import EnvironmentSampler


def corner(size: int = 24, env=None, sphere_material=None, lights=None) -> ir.Scene:
    return sphere_in_a_corner(size, size, env, sphere_material, lights)


def _frame_inputs(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    ns = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    wo = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    wo = torch.where(((ns * wo).sum(-1) < 0)[:, None], -wo, wo)
    return ns, wo


@pytest.mark.parametrize("material", [ir.Diffuse(0.5), ir.Microfacet(0.5, roughness=0.3, metallic=0.0),
                                      ir.Microfacet((0.9, 0.5, 0.2), roughness=0.7, metallic=1.0),
                                      ir.Microfacet(0.5, roughness=0.1, metallic=0.5)])
def test_bsdf_sampling_matches_its_density(material):
    """E[1 / p(w)] over w ~ p is the measure of p's support, the hemisphere: 2 pi (any mismatch between the
    sampling routine and the density it reports shows up here); and p integrates over the hemisphere to the share
    of samples drawn above it."""
    n = 400_000
    ns, wo = _frame_inputs(n)
    counter = torch.arange(n)
    u = [uniform(7, counter, d) for d in range(3)]
    params = material.parameters()
    wi, p = bsdf.sample(material, None, ns, wo, *u, params)
    assert torch.allclose(wi.norm(dim=-1), torch.ones(n), atol=1e-4)
    assert torch.allclose(p, bsdf.pdf(material, None, ns, wi, wo, params), rtol=1e-3, atol=1e-6)
    up = (p > 0) & ((wi * ns).sum(-1) > 0)
    assert float(up.float().mean()) > 0.8  # reflections off a rough lobe may fall below the horizon (f = 0 there)
    inv = torch.where(up, 1 / p.clamp_min(1e-30), torch.zeros_like(p)).double()
    est, se = float(inv.mean()), float(inv.std() / math.sqrt(n))
    assert abs(est - 2 * math.pi) < 4 * se + 0.01 * 2 * math.pi, (est, se)
    # p over the hemisphere (uniform quadrature) integrates to the share of samples that land above it
    w = torch.nn.functional.normalize(torch.randn(n, 3, generator=torch.Generator().manual_seed(3)), dim=-1)
    total = (bsdf.pdf(material, None, ns, w, wo, params) * 4 * math.pi).double()
    share = float(up.double().mean())
    assert abs(float(total.mean()) - share) < 4 * float(total.std()) / math.sqrt(n) + 0.005, (total.mean(), share)


@pytest.mark.parametrize("radiance", [torch.tensor([0.3, 0.4, 0.5]), "map"])
def test_environment_sampling_matches_its_density(radiance):
    if radiance == "map":
        g = torch.Generator().manual_seed(1)
        radiance = torch.rand(16, 32, 3, generator=g) ** 4 * 5  # a few bright texels, as a sky with a sun
        radiance[:, 5:9] = 0  # and a dark band, whose cells must never be sampled
    light = ir.EnvironmentLight(radiance)
    sampler = EnvironmentSampler(light, light.radiance)
    n = 300_000
    counter = torch.arange(n)
    w, p = sampler.sample(*(uniform(3, counter, d) for d in range(3)))
    assert torch.allclose(w.norm(dim=-1), torch.ones(n), atol=1e-4)
    assert torch.allclose(p, sampler.pdf(w), rtol=1e-3)
    inv = (1 / p).double()  # E[1/p] = the solid angle of the support
    Le = light.eval(w).amax(-1)
    support = 4 * math.pi if light.radiance.dim() == 1 else None
    if support is not None:
        assert abs(float(inv.mean()) - support) < 1e-3 * support
    # the estimate E[L(w) / p(w)] of the integral of the radiance over the sphere, against a uniform quadrature
    est = (light.eval(w) / p[:, None]).double().mean(0)
    m = 400_000
    g = torch.Generator().manual_seed(5)
    u = torch.nn.functional.normalize(torch.randn(m, 3, generator=g), dim=-1)
    ref = (light.eval(u) * 4 * math.pi).double().mean(0)
    assert torch.allclose(est, ref, rtol=0.02), (est, ref)
    if support is None:  # cells whose every texel is dark are never drawn
        col = torch.floor(torch.remainder(torch.atan2(w[:, 0], -w[:, 2]) / (2 * math.pi), 1.0) * 32)
        assert not bool(((col >= 6) & (col <= 7)).any())
        assert float((Le > 0).float().mean()) > 0.95


def test_white_furnace_sphere_reflects_the_sky_it_sees():
    """A convex white sphere under a uniform sky of radiance 1 looks exactly as bright as the sky (it sees only
    the sky): every pixel is 1 at any depth >= 2, in expectation. Catches MIS weights that do not sum to 1."""
    camera = ir.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=30.0, width=24, height=24)
    scene = ir.Scene([ir.Object(icosphere(3, 0.5), material=ir.Diffuse(1.0))], [ir.EnvironmentLight(1.0)], camera)
    for depth in (2, 4):
        img = ir.render(scene, integrator="path", spp=64, max_depth=depth)
        assert abs(float(img.mean()) - 1) < 0.01, (depth, float(img.mean()))
    mask = ir.render(scene, integrator="path", spp=4, aovs=("mask",))["mask"]
    assert float(mask.amax()) == 1.0 and float(mask.amin()) == 0.0  # the sphere's silhouette is in view


def test_depth_two_is_the_direct_integrator():
    """With point and directional lights, two segments are direct light: the same next-event estimate."""
    lights = [ir.PointLight(position=(1.0, 2.5, 1.0), intensity=8.0), ir.DirectionalLight((0.3, -1, -0.4), 1.5)]
    scene = corner(lights=lights)
    path = ir.render(scene, integrator="path", spp=8, max_depth=2)
    direct = ir.render(scene, spp=8)
    assert torch.allclose(path, direct, rtol=1e-4, atol=1e-5)
    assert float(ir.render(scene, integrator="path", spp=8, max_depth=1).abs().max()) == 0  # no sky: black
    deeper = ir.render(scene, integrator="path", spp=8, max_depth=4)
    assert float(deeper.mean()) > 1.05 * float(path.mean())  # interreflections add light


def test_depth_two_with_a_sky_agrees_with_the_direct_integrators_estimate():
    """The direct integrator samples the sky by cosine; the path tracer by luminance and BRDF with MIS: two
    unbiased estimates of one image."""
    sky = torch.rand(8, 16, 3, generator=torch.Generator().manual_seed(0)) * 0.6
    scene = corner(env=sky)
    a = ir.render(scene, integrator="path", spp=64, max_depth=2)
    b = ir.render(scene, spp=64)
    assert abs(float(a.mean()) / float(b.mean()) - 1) < 0.01
    assert float((a - b).norm() / b.norm()) < 0.08


def test_russian_roulette_keeps_the_estimate():
    scene = corner(env=0.2)
    a = ir.render(scene, integrator="path", spp=64, max_depth=8, rr_depth=2)
    b = ir.render(scene, integrator="path", spp=64, max_depth=8, rr_depth=8)
    assert abs(float(a.mean()) / float(b.mean()) - 1) < 0.01


def _path_check(scene, name, spp=16, seeds=3, step=1e-2):
    result = gradcheck(scene, name, integrator="path", spp=spp, seeds=seeds, step=step, max_depth=4)
    assert result.passed, str(result)
    fd = torch.tensor(result.finite_difference)
    assert bool((fd.abs() > 0).all()), str(result)
    return result


def test_path_replay_gradient_of_an_albedo_seen_only_through_bounces():
    """The red wall's albedo reaches the pixels of the floor and the sphere through the bounces: the gradient's
    indirect part must be there (it is a fifth of the gradient or more beyond the depth-2, direct-light one)."""
    scene = corner()
    r = _path_check(scene, "objects.1.material.albedo")
    rel = torch.tensor(r.relative_error)
    assert bool((rel < 0.01).all()), str(r)
    albedo = scene.objects[1].material.albedo
    albedo.requires_grad_(True)
    weights = smooth_weights((24, 24, 3))
    (ir.render(scene, integrator="path", spp=16, seed=0, max_depth=2) * weights).sum().backward()
    direct_only = albedo.grad.clone()
    albedo.requires_grad_(False)
    albedo.grad = None
    full = torch.tensor(r.autodiff)
    assert bool((full > 1.2 * direct_only).all()), (full, direct_only)


def test_path_replay_gradients_of_lights_and_sky():
    scene = corner(env=torch.tensor([0.3, 0.35, 0.4]),
                   lights=[ir.PointLight((1.0, 2.5, 1.0), 8.0), ir.DirectionalLight((0.3, -1, -0.4), 1.5)])
    for name in ("lights.0.intensity", "lights.1.irradiance", "lights.2.radiance"):
        r = _path_check(scene, name)
        assert bool((torch.tensor(r.relative_error) < 0.01).all()), str(r)


def test_path_replay_gradients_of_a_textured_sky_and_a_microfacet_material():
    sky = torch.rand(4, 8, 3, generator=torch.Generator().manual_seed(2)) + 0.1
    material = ir.Microfacet(base_color=(0.5, 0.6, 0.8), roughness=0.4, metallic=0.3)
    scene = corner(env=sky, sphere_material=material)
    _path_check(scene, "objects.3.material.base_color")
    _path_check(scene, "objects.3.material.roughness", seeds=6)
    light = scene.lights[-1]
    texel = light.radiance  # gradcheck takes at most 64 entries: check one row of the sky's texels
    texel.requires_grad_(True)
    (ir.render(scene, integrator="path", spp=8, seed=0, max_depth=4)).sum().backward()
    grad_all = texel.grad.clone()
    texel.requires_grad_(False)
    texel.grad = None
    k = int(grad_all.sum(-1).argmax())  # the texel row the picture depends on most
    row, col = divmod(k, texel.shape[1])
    h = 1e-2
    with torch.no_grad():
        base = texel[row, col].clone()
        texel[row, col] = base + h
        plus = ir.render(scene, integrator="path", spp=8, seed=0, max_depth=4).sum()
        texel[row, col] = base - h
        minus = ir.render(scene, integrator="path", spp=8, seed=0, max_depth=4).sum()
        texel[row, col] = base
    fd = (plus - minus) / (2 * h)
    assert torch.allclose(grad_all[row, col].sum(), fd, rtol=0.01), (grad_all[row, col], fd)


def test_path_tracer_checks_its_arguments():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="max_depth"):
            ir.render(corner(), integrator="path", spp=1, max_depth=bad)
    with pytest.raises(ValueError, match="rr_depth"):
        ir.render(corner(), integrator="path", spp=1, rr_depth=0)
    with pytest.raises(ValueError, match="out"):
        gradcheck(corner(), "lights.0.intensity", integrator="path", out="/tmp/unused")


# ---- geometry, pose and camera gradients ----------------------------------------------------------------------

def _grads(scene: ir.Scene, tensor: torch.Tensor, seeds: int, **kw) -> torch.Tensor:
    """d(sum W * render)/d(tensor) per seed [seeds, *tensor.shape], W = smooth_weights."""
    weights = smooth_weights((scene.camera.height, scene.camera.width, 3))
    tensor.requires_grad_(True)
    out = []
    for seed in range(seeds):
        tensor.grad = None
        (ir.render(scene, seed=seed, **kw) * weights).sum().backward()
        out.append(tensor.grad.clone())
    tensor.requires_grad_(False)
    tensor.grad = None
    return torch.stack(out)


def test_path_pose_gradient_at_depth_two_is_the_direct_integrators():
    """At max_depth=2 the path tracer's estimate is the direct integrator's, and so is its gradient, boundary terms
    (contours, shadow edges, pixel borders) included."""
    scene = corner()
    t = scene.objects[3].pose.translation
    path = _grads(scene, t, 1, integrator="path", spp=8, max_depth=2)
    direct = _grads(scene, t, 1, spp=8)
    assert torch.allclose(path, direct, rtol=1e-4, atol=1e-4 * float(direct.abs().max())), (path, direct)
    assert float(direct.abs().max()) > 1


def test_path_camera_translation_gradient_through_bounces():
    """A camera that moves changes the camera rays' hits and views, never a later bounce's visibility: the path
    tracer's gradient (the pixel-area density of the attached hits, the contours and pixel borders with paths'
    jumps) against central differences of the same renders, common random numbers."""
    scene = corner(size=24)
    E = scene.camera.extrinsics
    ad = _grads(scene, E, 4, integrator="path", spp=32, max_depth=4)[:, :3, 3]
    h, weights, fd = 0.02, smooth_weights((24, 24, 3)), []
    with torch.no_grad():
        for seed in range(4):
            row = []
            for c in range(3):
                sums = []
                for sign in (1.0, -1.0):
                    E[c, 3] += sign * h
                    sums.append(float((ir.render(scene, integrator="path", spp=32, seed=seed, max_depth=4)
                                       * weights).sum()))
                    E[c, 3] -= sign * h
                row.append((sums[0] - sums[1]) / (2 * h))
            fd.append(row)
    fd = torch.tensor(fd)
    se = torch.sqrt(ad.var(0) / 4 + fd.var(0) / 4)
    err = (ad.mean(0) - fd.mean(0)).abs()
    assert bool((err <= 4 * se + 0.03 * fd.mean(0).abs()).all()), (ad.mean(0), fd.mean(0), se)
    assert float(fd.mean(0).abs().max()) > 10


def _grid_wall(n: int = 3) -> ir.Mesh:
    """The green wall of `corner` as an n x n grid of quads in the plane z = -2 (interior vertices)."""
    xs, ys = torch.linspace(-2, 2, n + 1), torch.linspace(0, 3, n + 1)
    V = torch.stack(torch.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    V = torch.cat([V, torch.full((V.shape[0], 1), -2.0)], -1)
    F = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1
            F += [[a, b, c], [a, c, d]]
    return ir.Mesh(V.contiguous(), torch.tensor(F))


def test_a_vertex_sliding_in_its_plane_changes_nothing_through_bounces():
    """An interior vertex of a flat wall moved within the wall's plane leaves the scene as it is: the derivative
    is 0. The attached vertices of later bounces that land on the wall move with it, and the estimator's area
    factors (|n . wi| |e1 x e2| / r^2 of each segment) must cancel that motion: the in-plane components are 0
    within noise while the out-of-plane one (a fold) is not."""
    scene = corner(size=24)
    scene.objects[2] = ir.Object(_grid_wall(), ir.Diffuse((0.2, 0.8, 0.2)))
    V = scene.objects[2].mesh.vertices
    g = _grads(scene, V, 6, integrator="path", spp=32, max_depth=4)[:, 5]  # vertex 5: (-2/3, 1, -2), interior
    mean, se = g.mean(0), g.std(0) / 6 ** 0.5
    assert bool((mean[:2].abs() <= 4 * se[:2] + 0.01 * mean[2].abs()).all()), (mean, se)
    assert float(mean[2].abs()) > 20 * float(se[2]), (mean, se)


def test_path_replay_equals_plain_autodiff_for_geometry():
    """PRB in the material form (every vertex attached to its triangle, each segment's factor g_k / stopgrad(g_k))
    equals plain autodiff of the same walk, for a pose, a mesh's vertices and the camera."""
    from invrender.render.integrators.path import PathSettings, trace_paths
    from invrender.render.render import make_job
    from invrender.render.world import camera_rays

    scene = corner(size=12, env=0.3, sphere_material=ir.Microfacet((0.5, 0.6, 0.8), roughness=0.4, metallic=0.3))
    tensors = {"objects.3.pose.translation": scene.objects[3].pose.translation,
               "objects.0.mesh.vertices": scene.objects[0].mesh.vertices, "camera.extrinsics": scene.camera.extrinsics}
    g = smooth_weights((12, 12, 3))
    for t in tensors.values():
        t.requires_grad_(True)
    img = ir.render(scene, integrator="path", spp=4, max_depth=5, rr_depth=3, boundary=False)
    job = make_job(scene, "path", 4, 0, (), False, "auto", 1 << 20, None, True, PathSettings(5, 3))
    prb = torch.autograd.grad((img * g).sum(), list(tensors.values()))
    world = job.world(scene.parameters())
    i, b, pix, px = job.samples(world, 0, 12 * 12 * 4)
    o, d = camera_rays(world, b, px)
    L = trace_paths(world, b, o, d, i, 0, job.path, graph=True)[0]
    plain = torch.autograd.grad((L * g.reshape(-1, 3)[pix]).sum() / 4, list(tensors.values()))
    for t in tensors.values():
        t.requires_grad_(False)
    for name, a, c in zip(tensors, prb, plain):
        assert torch.allclose(a, c, rtol=1e-4, atol=1e-4 * float(c.abs().max())), (name, a, c)
        assert float(c.abs().max()) > 0, name


def test_pose_gradient_through_bounces_includes_indirect_shadows():
    """The sphere of the corner moved: its own pixels and the shadow the camera sees are exact at depth 2; through
    bounces the walls see its contour (secondary_edges.py) and its shadow on the floor move (secondary_shadows.py).
    Measured at 32 px, 64 spp, 8 seeds, depth 4: autodiff (0.74, 19.5, 0.38) +- (0.33, 0.26, 0.33) against
    central differences (0.53, 19.5, 1.34) +- (0.39, 1.3, 1.4) and Mitsuba's `path` FD (0.95, 19.5, -0.27) +-
    (1.0, 0.7, 1.2); without the shadows seen through bounces (3.61, 20.9, 3.63), without the contours too
    (4.27, 19.9, 4.00)."""
    r = gradcheck(corner(size=24), "objects.3.pose.translation", integrator="path", spp=32, seeds=6, max_depth=3)
    assert r.passed, str(r)


# ---- area lights ------------------------------------------------------------------------------------------------

def _panel_scene(size: int = 24, radiance=6.0, extra=()) -> ir.Scene:
    scene = sphere_in_a_corner(size, size, lights=[ir.AreaLight(ceiling_panel(), radiance), *extra])
    scene.camera = ir.Camera.look_at(eye=(2.5, 2.9, 3.5), target=(0, 0.9, 0), up=(0, 1, 0), fov_y_deg=55.0,
                                     width=size, height=size)
    return scene


def test_area_light_seen_from_its_front_only():
    """Camera rays that meet the panel's front see its radiance; from above, its back is black."""
    panel = ceiling_panel()
    camera = ir.Camera.look_at(eye=(0, 0.5, 0.01), target=(0, 2.8, 0), up=(0, 0, -1), fov_y_deg=30.0, width=16,
                               height=16)
    floor = ir.Object(box((4, 0.1, 4), (0, -0.05, 0)), material=ir.Diffuse(0.5))
    scene = ir.Scene([floor], [ir.AreaLight(panel, (2.0, 3.0, 4.0))], camera)
    for integrator in ("direct", "path"):
        img = ir.render(scene, integrator=integrator, spp=4)
        assert torch.allclose(img[8, 8], torch.tensor([2.0, 3.0, 4.0]))
    above = ir.Camera.look_at(eye=(0, 5, 0.01), target=(0, 2.8, 0), up=(0, 0, -1), fov_y_deg=30.0, width=16,
                              height=16)
    img = ir.render(ir.Scene([floor], [ir.AreaLight(panel, 2.0)], above), integrator="path", spp=4)
    assert float(img[8, 8].abs().max()) == 0


def test_area_light_direct_and_path_at_depth_two_agree():
    """The direct integrator samples the panel by area only; the path tracer combines that with BRDF hits by
    MIS: two unbiased estimates of the same direct light."""
    scene = _panel_scene(radiance=(5.0, 4.0, 3.0))
    a = ir.render(scene, integrator="path", spp=128, max_depth=2)
    b = ir.render(scene, spp=128)
    assert abs(float(a.mean()) / float(b.mean()) - 1) < 0.01
    assert float((a - b).norm() / b.norm()) < 0.05


def test_area_light_radiance_gradient_path_and_direct():
    scene = _panel_scene(extra=[ir.PointLight((1.0, 2.5, 1.0), 3.0)])
    r = _path_check(scene, "lights.0.radiance")
    assert bool((torch.tensor(r.relative_error) < 0.01).all()), str(r)
    r = gradcheck(scene, "lights.0.radiance", spp=16, seeds=3, step=1e-2)
    assert r.passed and bool((torch.tensor(r.relative_error) < 0.01).all()), str(r)
    r = _path_check(scene, "objects.0.material.albedo")  # the floor, lit by the panel directly and by bounces
    assert bool((torch.tensor(r.relative_error) < 0.01).all()), str(r)


@pytest.mark.parametrize("integrator", ["direct", "path"])
def test_soft_shadow_of_a_moving_sphere_under_a_panel(integrator):
    """The sphere's soft shadow on the floor and walls under the ceiling panel moves with it: the boundary term of
    the panel's next-event integral (the hard shadows of point lights at stratified points of the panel) against
    central differences, common random numbers. Without it the gradient is the interior term alone: (-0.30, 4.1,
    -0.71) against (-4.3, -3.6, -8.9) +- (1.6, 0.6, 1.3) (direct, 24 px, 32 spp, 4 seeds)."""
    scene = _panel_scene(24)
    kw = {"max_depth": 2} if integrator == "path" else {}  # the path tracer's FD is noisier (MIS): more seeds
    r = gradcheck(scene, "objects.3.pose.translation", integrator=integrator, spp=32,
                  seeds=4 if integrator == "direct" else 8, **kw)
    assert r.passed, str(r)
    interior, fd = torch.tensor(r.interior), torch.tensor(r.finite_difference)
    assert float((interior - fd).norm() / fd.norm()) > 0.5, str(r)  # the soft shadows' term is most of it


def test_area_light_motion_refused():
    scene = _panel_scene()
    scene.lights[0].pose.translation.requires_grad_(True)
    with pytest.raises(ValueError, match="lights.0.pose.translation"):
        ir.render(scene, spp=1)
    with pytest.raises(ValueError, match="mesh"):
        ir.AreaLight("panel.obj", 1.0)
    with pytest.raises(ValueError, match="radiance"):
        ir.AreaLight(ceiling_panel(), -1.0)
    batch = ir.Pose(translation=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="pose"):
        ir.AreaLight(ceiling_panel(), 1.0, batch)


def test_path_replay_equals_plain_autodiff_of_the_whole_walk():
    """PRB's gradient is the gradient of the same estimate, not an approximation of it: on a small scene it
    equals plain autodiff through the whole walk (the graph kept across all bounces) to float rounding."""
    from invrender.render.integrators.path import PathSettings, trace_paths
    from invrender.render.render import make_job
    from invrender.render.world import camera_rays

    scene = _panel_scene(12, extra=[ir.PointLight((1.0, 2.5, 1.0), 3.0), ir.EnvironmentLight(0.2)])
    scene.objects[3].material = ir.Microfacet((0.5, 0.6, 0.8), roughness=0.4, metallic=0.3)
    names = ["objects.1.material.albedo", "objects.3.material.roughness", "lights.0.radiance", "lights.2.radiance"]
    P = scene.parameters()
    leaves = {n: P[n].detach().clone().requires_grad_(True) for n in names}
    g = smooth_weights((12, 12, 3))
    prb = torch.autograd.grad((ir.render(_with(scene, leaves), integrator="path", spp=4, max_depth=5, rr_depth=3)
                               * g).sum(), list(leaves.values()))
    job = make_job(scene, "path", 4, 0, (), False, "auto", 1 << 20, None, True, PathSettings(5, 3))
    world = job.world({**{n: t.detach() for n, t in P.items()}, **leaves})
    i, b, pix, px = job.samples(world, 0, 12 * 12 * 4)
    o, d = camera_rays(world, b, px)
    L = trace_paths(world, b, o, d, i, 0, job.path, graph=True, attached=False)[0]  # as the replay of these
    plain = torch.autograd.grad((L * g.reshape(-1, 3)[pix]).sum() / 4, list(leaves.values()))
    for name, a, c in zip(names, prb, plain):
        assert torch.allclose(a, c, rtol=1e-4, atol=1e-4 * float(c.abs().max())), (name, a, c)
        assert float(c.abs().max()) > 0, name


def _with(scene: ir.Scene, leaves: dict) -> ir.Scene:
    """The scene with the named material / light tensors replaced by `leaves` (same structure)."""
    for name, t in leaves.items():
        kind, i, *rest = name.split(".")
        owner = scene.objects[int(i)].material if kind == "objects" else scene.lights[int(i)]
        setattr(owner, rest[-1], t)
    return scene


# ---- the compiled forward loop ------------------------------------------------------------------------------------

def _torch_only(monkeypatch):
    from invrender.render.compiled import path_fused

    monkeypatch.setattr(path_fused, "supported", lambda *a, **k: False)


@pytest.mark.parametrize("case", ["sky", "panel+point+sun", "metal+sky map", "one-sided+roulette", "two views"])
def test_compiled_paths_equal_the_torch_paths(case, monkeypatch):
    """render/compiled/path_fused.py walks the same paths as render/integrators/path.py (same random numbers,
    samples, weights): the images agree to float rounding, light by light and material by material."""
    sky = torch.rand(6, 12, 3, generator=torch.Generator().manual_seed(4)) * 0.5
    sky[1:3, 2:4] = 4.0
    if case == "sky":
        scene, depth = corner(env=0.3), 5
    elif case == "panel+point+sun":
        scene, depth = _panel_scene(extra=[ir.PointLight((1.0, 2.5, 1.0), 3.0),
                                           ir.DirectionalLight((0.3, -1, -0.4), 0.5)]), 4
    elif case == "metal+sky map":
        scene, depth = corner(env=sky, sphere_material=ir.Microfacet((0.9, 0.6, 0.3), 0.35, metallic=1.0)), 3
        scene.objects[0].material = ir.Microfacet((0.6, 0.6, 0.6), roughness=0.6, metallic=0.0, specular=0.8)
    elif case == "one-sided+roulette":
        scene, depth = corner(env=0.2), 8
        scene.objects[2].material = ir.Diffuse((0.2, 0.8, 0.2), two_sided=False)
    else:
        scene, depth = corner(env=sky), 4
        other = ir.Camera.look_at(eye=(-1.5, 2.0, 3.5), target=(0, 0.6, 0), up=(0, 1, 0), fov_y_deg=45.0,
                                  width=24, height=24)
        scene = ir.Scene(scene.objects, scene.lights, [scene.camera, other])
    from invrender.render.compiled import path_fused
    from invrender.render.render import make_job

    job = make_job(scene, "path", 1, 0, (), False, "auto", 1 << 20, None)
    assert path_fused.supported(job.world(scene.parameters()), torch.arange(4))  # the compiled loop runs
    kw = dict(integrator="path", spp=8, max_depth=depth, rr_depth=3)
    compiled = ir.render(scene, **kw)
    _torch_only(monkeypatch)
    reference = ir.render(scene, **kw)
    assert float(reference.mean()) > 0
    assert torch.allclose(compiled, reference, rtol=1e-4, atol=1e-5), float((compiled - reference).abs().max())


def test_compiled_paths_leave_textured_materials_to_torch():
    from invrender.render.compiled import path_fused
    from invrender.render.render import make_job

    V = torch.tensor([[-2.0, 0, 2], [2, 0, 2], [2, 0, -2], [-2, 0, -2]])
    floor = ir.Object(ir.Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3]]), uv=V[:, [0, 2]] / 4 + 0.5),
                      ir.Diffuse(torch.rand(4, 4, 3, generator=torch.Generator().manual_seed(0))))
    scene = corner()
    textured = ir.Scene([floor, *scene.objects[1:]], scene.lights, scene.camera)
    for s, expected in ((scene, True), (textured, False)):
        job = make_job(s, "path", 1, 0, (), False, "auto", 1 << 20, None)
        assert path_fused.supported(job.world(s.parameters()), torch.arange(4)) is expected
    assert float(ir.render(textured, integrator="path", spp=2, max_depth=3).mean()) > 0
