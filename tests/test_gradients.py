"""Autodiff gradients of ir.render against central finite differences with common random numbers.

Every case goes through ir.gradcheck: seed means +- standard errors of both estimates, and a verdict that a
component passes when z = |AD - FD| / se <= 4 or the relative error is <= 2%. Cases where the boundary term
carries a measurable share (contours over lit surfaces, shadows, surfaces crossing pixel borders) also check that
the interior term alone would fail, so a broken boundary estimator cannot pass unnoticed. In the material form
(render/interaction.py) an object on a black sky moves mostly through its interior term, so such cases leave
that check out.
"""

from __future__ import annotations

import importlib
import math

import pytest
import torch

import invrender as ir
from invrender.diagnostics.gradcheck import gradcheck
from invrender.models import backdrop, box, icosphere
from invrender.models.primitives import box_part, cylinder_part, lathe_part, merge, rotation, to_mesh, transform
from invrender.models.scenes import satellite_on_backdrop, sphere_on_backdrop

H = 32


def _camera(size: int = H):
    return ir.Camera.look_at((0, 0, 6), (0, 0, 0), (0, 1, 0), 40.0, size, size)


def _interior_would_fail(result) -> bool:
    """The interior term alone is outside the tolerance for at least one component."""
    fd = torch.tensor(result.finite_difference)
    se = torch.tensor(result.finite_difference_se) + torch.tensor(result.autodiff_se)
    interior = torch.tensor(result.interior)
    return bool((((interior - fd).abs() / se.clamp_min(1e-9)) > 6).any())


def _check(scene, name, spp=32, seeds=4, step=0.05, visibility=True):
    result = gradcheck(scene, name, spp=spp, seeds=seeds, step=step)
    assert result.passed, str(result)
    if visibility:
        assert _interior_would_fail(result), "the boundary term made no measurable difference:\n" + str(result)
    return result


def test_flat_box_translation_and_rotation_point_light():
    t = torch.tensor([0.3, 0.2, 1.5])
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.5, 0.6, 0.1]))
    scene = ir.Scene([ir.Object(box(1.5), ir.Diffuse(0.8), ir.Pose(rot, t))], [ir.PointLight((2.0, 2.0, 6.0), 30.0)],
                     _camera())
    _check(scene, "objects.0.pose.translation")
    _check(scene, "objects.0.pose.rotation", step=0.02, visibility=False)  # on a black sky: mostly interior


def test_cad_like_box_split_vertices_double_sided_shell_inconsistent_winding():
    """A box as CAD files give it: every face with its own corner vertices, repeated with the opposite winding
    (a double-sided shell), and the first copy's winding flipped on every other face. Its silhouettes must be
    found once each (welding, coincident faces left out of the adjacency, winding-free fold test)."""
    b = box(1.5)
    V = b.vertices[b.faces].reshape(-1, 3)
    F = torch.arange(V.shape[0]).reshape(-1, 3)
    F[::2] = F[::2].flip(1)
    mesh = ir.Mesh(V, torch.cat([F, F.flip(1)]), shading="flat")
    t = torch.tensor([0.3, 0.2, 1.5])
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.5, 0.6, 0.1]))
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.8), ir.Pose(rot, t))], [ir.PointLight((2.0, 2.0, 6.0), 30.0)],
                     _camera())
    _check(scene, "objects.0.pose.translation")


def test_plate_with_a_fin_edge_of_three_faces():
    """A plate with a fin standing on its middle line: that edge has three faces (the jump there shows the
    nearest face on each side; the shadow estimator traces both light paths)."""
    V = torch.tensor([[-0.6, -0.5, 0], [0, -0.5, 0], [0.6, -0.5, 0], [-0.6, 0.5, 0], [0, 0.5, 0], [0.6, 0.5, 0],
                      [0, -0.5, 0.6], [0, 0.5, 0.6]])
    F = torch.tensor([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [1, 4, 7], [1, 7, 6]])
    mesh = ir.Mesh(V, F, shading="flat")
    assert mesh.edges()[1].shape[1] == 3
    rot = ir.Rotation.from_axis_angle(torch.tensor([-0.6, 0.5, 0.2]))
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.8), ir.Pose(rot, torch.tensor([0.2, 0.1, 1.5]))),
                      ir.Object(backdrop(8.0), ir.Diffuse(0.5))], [ir.PointLight((2.0, 2.0, 6.0), 30.0)], _camera())
    _check(scene, "objects.0.pose.translation", seeds=8, step=0.02)


def test_smooth_sphere_against_backdrop_casting_shadow():
    t = torch.tensor([0.3, 0.2, 1.5])
    scene = ir.Scene([ir.Object(icosphere(3), ir.Diffuse((0.7, 0.5, 0.3)), ir.Pose(translation=t)),
                      ir.Object(backdrop(8.0), ir.Diffuse(0.8))], [ir.PointLight((2.0, 2.0, 6.0), 30.0)], _camera())
    _check(scene, "objects.0.pose.translation")


def test_flat_sphere_terminator_directional_light():
    """Fine facets, a visible terminator and sub-pixel slivers at the silhouette."""
    t = torch.tensor([0.3, 0.2, 1.5])
    sphere = icosphere(3)
    flat = ir.Mesh(sphere.vertices, sphere.faces, shading="flat")
    scene = ir.Scene([ir.Object(flat, ir.Diffuse((0.7, 0.5, 0.3)), ir.Pose(translation=t))],
                     [ir.DirectionalLight((-1.0, -1.0, -1.0), 3.0)], _camera())
    _check(scene, "objects.0.pose.translation")


def _shadow_scene(light):
    occluder = ir.Mesh(torch.tensor([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0.0]]),
                       torch.tensor([[0, 1, 2], [0, 2, 3]]))
    t = torch.tensor([0.0, 2.5, 1.5])  # above the view: only its shadow is seen
    return ir.Scene([ir.Object(occluder, ir.Diffuse(0.5), ir.Pose(translation=t)),
                     ir.Object(backdrop(8.0), ir.Diffuse(0.8))], [light], _camera())


def test_shadow_edge_moves_with_occluder_and_point_light():
    scene = _shadow_scene(ir.PointLight(torch.tensor([0.0, 5.0, 4.0]), 40.0))
    # The shadow's left edge lies 0.14 px right of a pixel border: a step of 0.05 m moves it 0.6 px, across the
    # border, and central differences then average the slopes of two pixels (a kink of L, 20 % of the x
    # derivative, which is the small difference of the two side edges). 0.01 m keeps it within its pixel.
    _check(scene, "objects.0.pose.translation", step=0.01, seeds=8)
    _check(scene, "lights.0.position", step=0.01, seeds=8)


def test_shadow_edge_moves_with_sun_direction():
    scene = _shadow_scene(ir.DirectionalLight(torch.tensor([0.0, -1.0, -1.0]), 3.0))
    _check(scene, "lights.0.direction", step=0.02)


def test_camera_intrinsics():
    scene = ir.Scene([ir.Object(box(1.5), ir.Diffuse(0.8),
                                ir.Pose(ir.Rotation.from_axis_angle([0.5, 0.6, 0.1]), [0.3, 0.2, 1.5]))],
                     [ir.PointLight((2.0, 2.0, 6.0), 30.0)], _camera())
    _check(scene, "camera.fx", step=0.5)
    _check(scene, "camera.cx", spp=128, step=1.0, seeds=6)  # all in the pixel-border term (interior 0)


def test_texel_and_light_intensity_interior_terms():
    tex = torch.rand(4, 4, 3, generator=torch.Generator().manual_seed(0))
    quad = ir.Mesh(torch.tensor([[-4, -4, 0], [4, -4, 0], [4, 4, 0], [-4, 4, 0.0]]),
                   torch.tensor([[0, 1, 2], [0, 2, 3]]), uv=torch.tensor([[0, 0], [1, 0], [1, 1], [0, 1.0]]))
    scene = ir.Scene([ir.Object(quad, ir.Diffuse(tex))], [ir.PointLight((1.0, 1.0, 5.0), 30.0)], _camera())
    texel = scene.parameters()["objects.0.material.albedo"]
    img = ir.render(scene, spp=4, seed=0)
    w = torch.rand(img.shape, generator=torch.Generator().manual_seed(1))
    texel.requires_grad_(True)
    (ir.render(scene, spp=4, seed=0) * w).sum().backward()
    ad = texel.grad.clone()
    texel.requires_grad_(False)
    # the image is linear in the texels: one central difference per texel is exact up to float rounding
    for idx in [(0, 0, 0), (1, 2, 1), (3, 3, 2)]:
        with torch.no_grad():
            texel[idx] += 0.1
            up = (ir.render(scene, spp=4, seed=0) * w).sum()
            texel[idx] -= 0.2
            down = (ir.render(scene, spp=4, seed=0) * w).sum()
            texel[idx] += 0.1
        assert float(ad[idx]) == pytest.approx(float((up - down) / 0.2), rel=1e-3, abs=1e-3)
    _check(scene, "lights.0.intensity", spp=4, seeds=2, step=1.0, visibility=False)


def test_vertex_positions_of_a_crease():
    """A tent of two flat faces: moving its vertices moves the ridge crease and the outline."""
    V = torch.tensor([[-1, -1, 0], [0, -1, 0.5], [1, -1, 0], [-1, 1, 0], [0, 1, 0.5], [1, 1, 0.0]])
    tent = ir.Mesh(V, torch.tensor([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]]), shading="flat")
    scene = ir.Scene([ir.Object(tent, ir.Diffuse(0.8), ir.Pose(ir.Rotation.from_axis_angle([0.2, 0.1, 0.3]),
                                                               [0.3, 0.2, 1.5]))],
                     [ir.DirectionalLight((-1.0, 0.0, -0.3), 3.0)], _camera())
    _check(scene, "objects.0.mesh.vertices", spp=32, seeds=5, step=0.03)


@pytest.mark.slow
@pytest.mark.parametrize("make", [sphere_on_backdrop, satellite_on_backdrop], ids=["sphere", "satellite"])
def test_benchmark_scenes_translation(make):
    scene = make(64, 64)
    _check(scene, "objects.0.pose.translation", spp=16, seeds=4, step=0.05)


def test_a_square_facing_the_camera_moves_by_its_pixel_borders():
    """The material form's split (render/interaction.py), exactly: a square facing the camera under a light
    along the view has one radiance f everywhere, so its attached samples keep their radiance, their pixel-area
    density J = fx fy / depth^2 is the same sideways and grows as it comes closer, and the black sky past its
    outline carries no contour term. The interior term alone (boundary=False) is therefore (0, 0, 2 sum(I) /
    depth) to float precision; the sideways motion lies wholly in the pixel-border term, checked against finite
    differences."""
    depth = 4.0
    t = torch.tensor([0.13, -0.07, 6.0 - depth], requires_grad=True)
    scene = ir.Scene([ir.Object(backdrop(1.5), ir.Diffuse(0.8), ir.Pose(translation=t))],
                     [ir.DirectionalLight((0.0, 0.0, -1.0), 3.0)], _camera())
    image = ir.render(scene, spp=8, seed=0, boundary=False)
    image.sum().backward()
    expected = torch.tensor([0.0, 0.0, 2 * float(image.detach().sum()) / depth])
    assert torch.allclose(t.grad, expected, rtol=1e-4, atol=1e-3), (t.grad, expected)
    t.requires_grad_(False)
    result = _check(scene, "objects.0.pose.translation", spp=64, seeds=4, step=0.02, visibility=False)
    se = result.finite_difference_se[0] + result.autodiff_se[0]
    assert abs(result.autodiff[0] - result.interior[0]) > 4 * se, str(result)


def test_batched_views_share_random_numbers_and_gradients():
    """A batch of B poses renders what B single renders give, and its gradient is their sum."""
    ts = torch.tensor([[0.3, 0.2, 1.5], [0.1, -0.2, 1.0]], requires_grad=True)
    scene = ir.Scene([ir.Object(box(1.5), ir.Diffuse(0.8), ir.Pose(translation=ts))],
                     [ir.PointLight((2.0, 2.0, 6.0), 30.0)], _camera())
    batch = ir.render(scene, spp=8, seed=3)
    batch.sum().backward()
    for k in range(2):
        tk = ts.detach()[k].clone().requires_grad_(True)
        single_scene = ir.Scene([ir.Object(box(1.5), ir.Diffuse(0.8), ir.Pose(translation=tk))],
                                [ir.PointLight((2.0, 2.0, 6.0), 30.0)], _camera())
        single = ir.render(single_scene, spp=8, seed=3)
        assert torch.allclose(single, batch[k].detach(), atol=1e-5)
        single.sum().backward()
        assert torch.allclose(tk.grad, ts.grad[k], rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("name", ["objects.0.pose.translation", "camera.fx"])
def test_forward_mode_derivative_images_agree_with_the_reverse_pass(name):
    """render_derivatives (forward mode, with the interior pass restricted to the samples a pose direction can
    change) against the reverse pass on the same samples: sum_p w_p dI_p/dtheta = d(w . I)/dtheta, at float
    precision; a forward record of the scene replays to the same derivatives."""
    scene = sphere_on_backdrop(24, 24)
    P = scene.parameters()
    theta = P[name]
    v = torch.zeros_like(theta)
    v.view(-1)[0] = 1.0
    w = torch.rand(24, 24, 3, generator=torch.Generator().manual_seed(0))
    theta.requires_grad_(True)
    (ir.render(scene, spp=4, seed=5) * w).sum().backward()
    theta.requires_grad_(False)
    reverse = float(theta.grad.view(-1)[0])
    image, dI = ir.render_derivatives(scene, [{name: v}], spp=4, seed=5)
    assert torch.allclose(image, ir.render(scene, spp=4, seed=5))
    assert float((dI[0] * w).sum()) == pytest.approx(reverse, rel=1e-4, abs=1e-3)
    image2, dI2 = ir.render_derivatives(scene, [{name: v}], spp=4, seed=5,
                                        forward=ir.forward_record(scene, spp=4, seed=5))
    assert torch.equal(image2, image) and torch.allclose(dI2, dI)
    with pytest.raises(ValueError, match="forward: recorded with spp=4"):
        ir.render_derivatives(scene, [{name: v}], spp=8, seed=5, forward=ir.forward_record(scene, spp=4, seed=5))


def _boom_in_a_box(sink: float = 0.05) -> ir.Scene:
    """A box with a thin square boom sunk `sink` into one face (a CAD assembly): the image shows the curve where
    the boom pierces the face, on no mesh edge. The box face's diagonal y = z crosses the boom's section twice."""
    parts = [box_part((1.0, 1.0, 1.0)), box_part((0.6, 0.08, 0.08), (0.8 - sink, 0.15, 0.17))]
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.35, -0.6, 0.1]))
    camera = ir.Camera.look_at((0, 0, 4.0), (0.3, 0, 0), (0, 1, 0), 35.0, 64, 64)
    objects = [ir.Object(to_mesh(merge(parts), "flat"), ir.Diffuse(0.7), ir.Pose(rot, torch.zeros(3))),
               ir.Object(backdrop(10.0, -1.5), ir.Diffuse(0.8))]
    return ir.Scene(objects, [ir.PointLight((2.5, 2.2, 5.0), 60.0)], camera)


def test_boom_sunk_into_a_box_intersection_curve():
    """The curve where a boom enters a box moves with the assembly: without the intersection curves' boundary term
    this fails (tests/test_accel.py checks that the curve is whole; a missing piece of it put the procedural
    satellite's x gradient 6 % off)."""
    _check(_boom_in_a_box(), "objects.0.pose.translation", spp=32, seeds=6, step=0.01)


def test_shadow_of_a_bar_at_a_low_phase_angle():
    """A bar floating off a box's face, lit from near the camera (about 18 degrees off the view): its shadow is
    a sliver beside its silhouette on a face the light grazes. The lit side's light path is checked against the
    receiver's plane along that path (the old test against the camera point's distance failed on grazing
    receivers: at 6 degrees, 38 of the bar's 92 visible shadow samples got no jump)."""
    parts = [box_part((1.0, 1.2, 1.0)), box_part((0.15, 0.06, 0.06), (0.63, 0.0, 0.0))]
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.35, -0.4, 0.1]))
    camera = ir.Camera.look_at((0, 0, 9.0), (0, 0, 0), (0, 1, 0), 40.0, 128, 128)
    objects = [ir.Object(to_mesh(merge(parts), "flat"), ir.Diffuse(0.75), ir.Pose(rot, torch.zeros(3))),
               ir.Object(backdrop(24.0, -2.7), ir.Diffuse(0.8))]
    scene = ir.Scene(objects, [ir.PointLight((3.0, 0.0, 9.0), 400.0)], camera)
    _check(scene, "objects.0.pose.translation", spp=32, seeds=6, step=0.02)


def test_smooth_coarse_sphere_terminator():
    """Smooth normals light the faces the light's silhouette turns away, which the sphere itself shadows: the
    radiance jumps across those edges (the terminator), whose normals are shared. Without them as primary
    candidates x was 13 % off (a thin smooth rod of the ISS model: -13 against FD -0.7)."""
    t = torch.tensor([0.2, 0.1, 1.5])
    scene = ir.Scene([ir.Object(icosphere(1), ir.Diffuse(0.7), ir.Pose(translation=t))],
                     [ir.DirectionalLight((-1.0, -0.3, -0.4), 3.0)], _camera(48))
    _check(scene, "objects.0.pose.translation", spp=32, seeds=6, step=0.02)


@pytest.mark.parametrize("gap", [1e-4, 1e-3, 1e-2])
def test_two_sheets_a_hair_apart(gap):
    """A panel as CAD spacecraft model it: two sheets `gap` apart (1e-4: below the shadow rays' offset, so the
    back sheet is lit; 1e-3 and 1e-2: the front sheet shadows it, and a dark sliver shows beside the outline,
    lit near the back sheet's own edge). The probes through the edge itself see the back sheet poking out by a
    hundredth of a pixel, a shadow cast a few millimetres from its caster counts, and the back sheet's outline
    is shaded just past it, in the lit strip (the old offset probes counted the outline twice: x -109 and -186
    against FD -19 and -20; shading 4 ray epsilons in gave x +158 against -18 at 1e-3)."""
    q = torch.tensor([[-0.7, -0.5, 0], [0.7, -0.5, 0], [0.7, 0.5, 0], [-0.7, 0.5, 0]])
    V = torch.cat([q, q + torch.tensor([0, 0, -gap])])
    sheets = ir.Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]]), shading="flat")
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.4, 0.7, 0.1]))
    scene = ir.Scene([ir.Object(sheets, ir.Diffuse(0.8), ir.Pose(rot, torch.tensor([0.1, 0.05, 1.0]))),
                      ir.Object(backdrop(8.0, -1.0), ir.Diffuse(0.5))],
                     [ir.DirectionalLight((-0.3, -0.2, -1.0), 3.0)], _camera(48))
    _check(scene, "objects.0.pose.translation", seeds=4, step=0.02)


def test_two_prisms_crossing_at_a_shallow_angle():
    """Two flat-shaded six-sided prisms (radius 0.1, length 2) through a common point, 16 degrees apart, one
    object, a directional light: their top and bottom flats share planes and their side faces cross at a shallow
    angle, as the ISS's rods and wires do. Rendered as given, the boundary term came out x -162 against FD -25;
    the cleaned surface (the prisms united, scene/cleaning.py) has ordinary creases where they cross."""
    prism = cylinder_part(0.1, 2.0, 6)
    parts = [transform(prism, rotation("x", 1.5708)), transform(prism, rotation("z", 0.28) @ rotation("x", 1.5708))]
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.4, 0.3, 0.2]))
    scene = ir.Scene([ir.Object(to_mesh(merge(parts), "flat"), ir.Diffuse(0.8), ir.Pose(rot, torch.tensor(
        [0.05, 0.02, 1.0])))], [ir.DirectionalLight((-0.4, -0.3, -1.0), 3.0)], _camera(96))
    _check(scene, "objects.0.pose.translation", seeds=12, step=0.01, visibility=False)
    _check(scene, "objects.0.pose.rotation", seeds=12, step=0.01, visibility=False)


def test_part_poking_4_mm_out_of_a_plate():
    """A block sunk into a plate up to 4 mm below its top (a mast through a dish, as in the procedural
    satellite): the light, grazing, casts a shadow sliver beside the block's outline, on the plate right at the
    curve where the parts cross (that curve moves with both parts and carries no term; the sliver's edge on the
    plate moves with the plate where it touches the block). On a black sky: mostly interior."""
    parts = [box_part((1.6, 1.6, 0.1)), box_part((0.3, 0.3, 0.4), (0.1, 0.05, 0.05 + 0.004 - 0.2))]
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.5, -0.3, 0.1]))
    camera = ir.Camera.look_at((0, 0, 4.0), (0, 0, 0), (0, 1, 0), 35.0, 64, 64)
    scene = ir.Scene([ir.Object(to_mesh(merge(parts), "flat"), ir.Diffuse(0.7), ir.Pose(rot, torch.zeros(3)))],
                     [ir.DirectionalLight((0.3, 1.5, -1.0), 3.0)], camera)
    _check(scene, "objects.0.pose.translation", seeds=4, step=0.01, visibility=False)


# ---- CAD assemblies: the cleaned visible surface (scene/cleaning.py) -------------------------------------------

def _assembly(mesh: ir.Mesh) -> ir.Scene:
    """`mesh` turned and moved in front of a backdrop that catches its shadows, under a point light."""
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.5, -0.4, 0.2]))
    objects = [ir.Object(mesh, ir.Diffuse(0.7), ir.Pose(rot, torch.tensor([0.1, 0.05, 1.0]))),
               ir.Object(backdrop(12.0, -1.5), ir.Diffuse(0.8))]
    return ir.Scene(objects, [ir.PointLight((2.5, 2.0, 5.0), 60.0)], _camera(64))


def _pose_checks(scene: ir.Scene, seeds: int = 4) -> None:
    _check(scene, "objects.0.pose.translation", seeds=seeds, step=0.02)
    _check(scene, "objects.0.pose.rotation", seeds=seeds, step=0.01, visibility=False)


def test_caps_flush_on_the_faces_of_a_box():
    """A dish (a cone) whose base disk lies on the top face of a box and a boom whose end cap lies on a side face
    (1e-7 off it: the boom is turned by 1.5708, not pi/2). As given: y +11.6 against FD -37.3; united by exact
    booleans alone, x -81 against FD -37 (the cap 1e-7 off the face stays a second wall); united after inflating
    the parts by CONTACT_TOL, the walls are gone."""
    cone = lathe_part([0.35, 0.0], [0.0, 0.3], 16, cap_start=True)
    boom = transform(cylinder_part(0.08, 0.6, 12), rotation("y", 1.5708), (0.8, 0.1, 0.0))
    _pose_checks(_assembly(to_mesh(merge([box_part((1.0, 1.0, 0.6)), transform(cone, None, (0.1, 0.0, 0.3)),
                                          boom]))))


def test_coplanar_overlapping_faces_of_one_material():
    """Two boxes of one object overlapping, their tops in one plane: the overlap's faces z-fight and their edges
    inside the other box's face are no image edges; united, the top is one face region."""
    parts = [box_part((1.0, 0.8, 0.4), (-0.2, 0, 0)), box_part((0.8, 0.5, 0.4), (0.3, 0.1, 0.0))]
    _pose_checks(_assembly(to_mesh(merge(parts))))


def test_rods_crossing_at_right_angles():
    """Two eight-sided rods through each other at 90 degrees (the shallow crossing is the prism test above)."""
    rod = cylinder_part(0.06, 1.6, 8)
    parts = [transform(rod, rotation("x", 1.5708)), transform(rod, rotation("y", 1.5708), (0, 0, 0.03))]
    _pose_checks(_assembly(to_mesh(merge(parts))), seeds=12)


def test_double_sided_sheet_modelled_twice():
    """A panel modelled as two coincident sheets of opposite winding (how CAD exporters make a sheet
    double-sided): one surface, not two."""
    q = torch.tensor([[-0.7, -0.5, 0], [0.7, -0.5, 0], [0.7, 0.5, 0], [-0.7, 0.5, 0]])
    sheet = ir.Mesh(torch.cat([q, q]), torch.tensor([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]]), shading="flat")
    _pose_checks(_assembly(sheet))


def test_thin_wire_beside_a_box():
    """A wire of 2 mm square section, 1.2 m long, a hundredth of a pixel wide: its two outlines' jumps cancel
    but for its width."""
    _pose_checks(_assembly(to_mesh(merge([box_part((0.8, 0.8, 0.8)), box_part((1.2, 0.002, 0.002),
                                                                                   (0.2, 0.55, 0.3))]))))


@pytest.mark.parametrize("flap", [0.003, 0.05])
def test_open_panels_crossing_at_a_hinge(flap):
    """Two open panels crossing along their whole width, each running `flap` past the crossing (tests/test_accel.py
    _hinge), before a backdrop that catches their shadow: x +24 against FD -20 when the crossing curve was found
    only in part (now -20.2)."""
    from test_accel import _hinge

    rot = ir.Rotation.from_axis_angle(torch.tensor([0.3, 0.2, 0.1]))
    scene = ir.Scene([ir.Object(_hinge(flap), ir.Diffuse(0.7), ir.Pose(rot, torch.tensor([0.0, 0.1, 0.5]))),
                      ir.Object(backdrop(8.0, -1.0), ir.Diffuse(0.5))],
                     [ir.DirectionalLight((-0.25, -0.2, -1.0), 3.0)], _camera(64))
    _check(scene, "objects.0.pose.translation", seeds=4, step=0.02)
    _check(scene, "lights.0.direction", seeds=4, step=0.01, visibility=False)


def test_open_tube_through_an_open_plate():
    """An open triangular tube (no end caps) through an open plate, seen from the side where the tube's bottom
    and one side face show: the side face meets the plate in a 66-degree groove, where the forward pass's shadow
    rays from the plate start behind the side face (a false dark strip eps cot(alpha) wide beside the crossing
    curve; the ISS's truss members through its plates do this). The strip and the curve move with the parts, so
    in the material form they carry no term; the spatial form's estimator, shading the curve inside the strip,
    gave y -480 against FD -66."""
    L, w, h, z0 = 1.6, 0.12, 0.14, -0.09
    tri = torch.tensor([[0.0, -w / 2, z0], [0.0, w / 2, z0], [0.0, 0.0, z0 + h]])
    plate = torch.tensor([[-1.0, -0.8, 0.0], [1.0, -0.8, 0.0], [1.0, 0.8, 0.0], [-1.0, 0.8, 0.0]])
    V = torch.cat([tri - torch.tensor([L / 2, 0, 0]), tri + torch.tensor([L / 2, 0, 0]), plate])
    F = [f for a, b in ((0, 1), (1, 2), (2, 0)) for f in ([a, b, b + 3], [a, b + 3, a + 3])] + [[6, 7, 8], [6, 8, 9]]
    rot = ir.Rotation.from_axis_angle(torch.tensor([2.6, 0.3, 0.2]))
    scene = ir.Scene([ir.Object(ir.Mesh(V, torch.tensor(F), shading="flat"), ir.Diffuse(0.7),
                                ir.Pose(rot, torch.tensor([0.05, 0.02, 1.0])))],
                     [ir.DirectionalLight((-0.3, -0.2, -1.0), 3.0)], _camera(64))
    _check(scene, "objects.0.pose.translation", seeds=4, step=0.02, visibility=False)


def test_open_fin_standing_on_an_open_plate():
    """An open fin (one quad) standing upright on an open plate, touching it along a line (no crossing, no
    intersection curve), under a directional light. Beside the fin's foot edge, on the side away from the fin,
    the camera sees the plate, which passes through the edge itself; the ray through the edge point, started just
    past it, went under the plate and saw the black sky: y +723 against FD +79 (now the plate, seen along a probe
    just off the edge: +76)."""
    fin = torch.tensor([[-0.7, 0.0, 0.0], [0.7, 0.0, 0.0], [0.7, 0.0, 0.5], [-0.7, 0.0, 0.5]])
    plate = torch.tensor([[-1.0, -0.8, 0.0], [1.0, -0.8, 0.0], [1.0, 0.8, 0.0], [-1.0, 0.8, 0.0]])
    mesh = ir.Mesh(torch.cat([fin, plate]), torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]),
                   shading="flat")
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.5, 0.3, 0.2]))
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), ir.Pose(rot, torch.tensor([0.05, 0.02, 1.0])))],
                     [ir.DirectionalLight((-0.3, -0.2, -1.0), 3.0)], _camera(64))
    _check(scene, "objects.0.pose.translation", seeds=4, step=0.02, visibility=False)


def _box_before_a_sphere(x: float = 0.35) -> ir.Scene:
    """A 12-face box (edge 0.6) at (x, 0, 2) in front of a 1,280-face sphere, lit from the camera's side."""
    return ir.Scene([ir.Object(box(0.6), ir.Diffuse(0.7), ir.Pose(translation=torch.tensor([x, 0.0, 2.0]))),
                     ir.Object(icosphere(3), ir.Diffuse(0.5))], [ir.DirectionalLight((-1.0, -0.5, -0.7), 3.0)],
                    _camera(48))


def test_small_object_in_front_of_a_larger_one_backward_runs():
    """The rays through the box's edges hit the sphere, whose face indices lie beyond the box's: the own-face
    test once indexed the box's faces with them and the backward pass raised an IndexError."""
    scene = _box_before_a_sphere()
    t = scene.objects[0].pose.translation.requires_grad_(True)
    ir.render(scene, spp=4, seed=0).sum().backward()
    assert bool(torch.isfinite(t.grad).all()) and float(t.grad.abs().max()) > 0


def test_small_object_in_front_of_a_larger_one():
    _check(_box_before_a_sphere(), "objects.0.pose.translation", seeds=4, step=0.02)


def test_a_face_seen_exactly_edge_on():
    """The same box at x = 0.3: its left face (x = 0) lies in a plane through the camera (x = 0), so its front and
    back edges project onto one line. The image has a kink there (moving +x shows the face, -x hides it), and the
    gradient is the mean of the two one-sided derivatives: each edge of the face counts 1/2 (edges.fold_weights),
    and the rays beside them pass on the side where they are contours (primary_edges._edge_on; in the face's
    plane they grazed the box's back face, black, and the contour's jump vanished). Counting both edges in full
    gave x -56 against FD +4.1. The loss curves within a tenth of a pixel here: FD over 0.02 / 0.01 / 0.005 /
    0.0025 m gives 7.9 / 4.8 / 4.1 / 2.0 (+- 2), so the check's step is 0.005."""
    _check(_box_before_a_sphere(0.3), "objects.0.pose.translation", spp=64, seeds=6, step=0.005)


def test_fold_weights_of_a_box_with_a_face_in_the_viewers_plane():
    """Seen from a point in the plane x = 0 of the box's left face: that face's four edges count 1/2 (each a
    silhouette for the viewer moved one way), its diagonal 0 (two faces in the plane, on opposite sides of it),
    and a silhouette of two faces off the plane 1."""
    edges_mod = importlib.import_module("invrender.render.boundary.edges")
    mesh = box(0.6, (0.3, 0.0, 0.0))
    E, adj = mesh.edges()
    V = mesh.vertices.double()
    w = edges_mod.fold_weights(V, mesh.faces, E, adj, torch.tensor([0.0, 0.1, 3.0], dtype=torch.float64), None)
    P0, P1 = V[E[:, 0]], V[E[:, 1]]
    in_plane = (P0[:, 0].abs() < 1e-9) & (P1[:, 0].abs() < 1e-9)
    diagonal = in_plane & ((P0 - P1).abs() > 1e-9).sum(-1).eq(2)
    assert set(w[in_plane & ~diagonal].tolist()) == {0.5} and set(w[diagonal].tolist()) == {0.0}
    assert 1.0 in set(w[~in_plane].tolist())  # the silhouette edges of the far side


def test_a_sun_along_the_side_faces_of_a_box():
    """A sun straight down on an axis-aligned box above a floor: the box's side faces are edge-on to the light, so
    their top and bottom edges cast the shadow's outline onto one line (each counts 1/2, edges.fold_weights), and
    the light rays through them lie in the side faces' planes. Traced there, they met the face's other edge and
    every sample was dropped: AD (56, -87) against FD (-34, -18) for x, y. Now they leave from off the plane, on
    the side where the edge casts the shadow (shadow_edges._shadow_samples)."""
    scene = ir.Scene([ir.Object(box(0.6), ir.Diffuse(0.5), ir.Pose(translation=torch.tensor([0.1, 0.2, 0.5]))),
                      ir.Object(backdrop((6.0, 6.0)), ir.Diffuse(0.8))], [ir.DirectionalLight((0.0, 0.0, -1.0), 3.0)],
                     ir.Camera.look_at((2.0, -3.0, 4.0), (0, 0, 0.3), (0, 0, 1), 35.0, 48, 48))
    _check(scene, "objects.0.pose.translation", seeds=6, step=0.02)


def test_a_point_light_in_the_plane_of_a_face():
    """A point light level with a box's top face: moving the box down lights the face at grazing incidence, up
    leaves it dark, so cos(theta_i) has a kink there. The derivative is half the lit side's (vecmath.positive_part)
    and the lit side's shadow rays, which run along the face and met its far edge, leave from half ray_eps above
    it (direct.visible): AD z -136 against FD -137 +- 4 over 1 cm; before, z -101, the dark side's alone (the
    lit side's, 1 mm lower, -171)."""
    scene = ir.Scene([ir.Object(box(0.6), ir.Diffuse(0.5), ir.Pose(translation=torch.tensor([0.1, 0.2, 0.5]))),
                      ir.Object(backdrop((6.0, 6.0)), ir.Diffuse(0.8))], [ir.PointLight((-1.5, 0.2, 0.8), 20.0)],
                     ir.Camera.look_at((2.0, -3.0, 4.0), (0, 0, 0.3), (0, 0, 1), 35.0, 48, 48))
    _check(scene, "objects.0.pose.translation", spp=64, seeds=8, step=0.01)


def test_shadow_side_where_the_light_grazes_the_receiver():
    """A sheet leaning towards a sun that grazes the floor (8.5 degrees): the shadow of its top edge falls behind
    the camera. Which side of the lower edge's shadow is lit is read from the sheet's face cast onto the floor
    near the edge, not from its far vertex cast (whose projection behind the camera flips: the jump's sign was
    wrong, AD (-123, -16, -8.7) against FD (5.6, 42, 0.1))."""
    floor = ir.Object(backdrop((6.0, 14.0)), ir.Diffuse(0.8),
                      ir.Pose(ir.Rotation.from_axis_angle([-math.pi / 2, 0.0, 0.0]), [0.0, -1.0, -1.0]))
    V = torch.tensor([[-0.6, -0.85, -2.0], [0.6, -0.85, -2.0], [0.6, 0.5, -2.5], [-0.6, 0.5, -2.5]])
    sheet = ir.Object(ir.Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3]])), ir.Diffuse(0.5),
                      ir.Pose(translation=torch.zeros(3)))
    camera = ir.Camera.look_at((0, 1.0, 6.0), (0, -1.0, -1.0), (0, 1, 0), 40.0, 48, 48)
    scene = ir.Scene([sheet, floor], [ir.DirectionalLight((0.0, -0.15, 1.0), 3.0)], camera)
    _check(scene, "objects.0.pose.translation", step=0.02)


def test_shading_horizon_of_a_backlit_smooth_sphere():
    """A coarse smooth-shaded sphere lit from behind, 25 degrees off the view: only its rims are lit, and there the
    view crosses the shading normals' horizon inside the faces, where the shading jumps from n_s to -n_s
    (shading_horizons.py). Without that curve's term the gradient is a third to nine tenths short (translation
    (-0.57, 0.49, 0.01), rotation (-0.39, -0.29, -0.26) against FD (-0.85, 0.75, -0.18), (-2.2, -2.6, -0.36))."""
    s = math.sin(math.radians(25))
    scene = ir.Scene([ir.Object(icosphere(1), ir.Diffuse(0.8),
                                ir.Pose(ir.Rotation.from_axis_angle([0.3, 0.2, 0.1]), [0.2, 0.1, 0.0]))],
                     [ir.DirectionalLight((-0.77 * s, 0.64 * s, math.cos(math.radians(25))), 3.0)],
                     ir.Camera.look_at((0, 0, 6), (0, 0, 0), (0, 1, 0), 40.0, 48, 48))
    _check(scene, "objects.0.pose.translation", spp=256, seeds=6, step=0.03)  # a third of a pixel: FD noise 0.04
    _check(scene, "objects.0.pose.rotation", spp=256, seeds=6, step=0.01)
