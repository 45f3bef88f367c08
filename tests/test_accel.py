"""Ray queries: Embree against the brute-force torch reference, the merged world-space BVH of a multi-object
scene against one query per object, and the BVH cache."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import invrender as ir
from invrender.accel import make_accel
from invrender.models import backdrop, box, icosphere
from invrender.render.world import build_world, occluded, trace

pytest.importorskip("embreex", reason="embreex (the Embree backend) is not installed")


def _rays(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from a shell of radius 3 towards random points near the origin: hits, grazing hits and misses."""
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g)
    o = 3 * o / o.norm(dim=1, keepdim=True)
    d = 3.0 * (torch.rand(n, 3, generator=g) - 0.5) - o
    return o, d / d.norm(dim=1, keepdim=True)


@pytest.mark.parametrize("n", [4000, 40_001])  # one thread, whole packets; split over threads, a partial packet
def test_embree_matches_brute_force(n):
    mesh = icosphere(2)
    o, d = _rays(n)
    s_e, p_e, b_e = make_accel(mesh.vertices, mesh.faces, "embree").intersect(o, d, barycentrics=True)
    s_t, p_t, b_t = make_accel(mesh.vertices, mesh.faces, "torch").intersect(o, d, barycentrics=True)
    hit = p_t >= 0
    assert 0.2 < float(hit.float().mean()) < 0.9                      # both hits and misses are tested
    same = p_e == p_t
    assert float(same.float().mean()) > 0.995                         # differing only on shared edges
    assert torch.allclose(s_e[hit & same], s_t[hit & same], rtol=1e-4, atol=1e-5)
    assert torch.isinf(s_e[~hit & same]).all()
    assert torch.allclose(b_e[hit & same], b_t[hit & same], atol=3e-4)  # robust mode: grazing rays to 1e-4
    s_max = torch.where(hit, s_t * 0.5, torch.full_like(s_t, 10.0))   # half way to the hit: nothing in between
    assert not make_accel(mesh.vertices, mesh.faces, "embree").occluded(o, d, s_max)[hit].any()
    occ_t = make_accel(mesh.vertices, mesh.faces, "torch").occluded(o, d)
    assert torch.equal(make_accel(mesh.vertices, mesh.faces, "embree").occluded(o, d)[same], occ_t[same])
    beyond = torch.where(hit, s_t * 1.01, torch.full_like(s_t, 10.0))  # just past the hit: occluded exactly there
    assert torch.equal(make_accel(mesh.vertices, mesh.faces, "embree").occluded(o, d, beyond)[same], hit[same])


def test_a_sliver_far_from_the_camera_is_met_on_its_plane():
    """The replay's differentiable ray-triangle test (render/interaction.py) on a CAD sliver (8 mm by 3 m, from
    the Atlas V model) 63 m away: in float32 arithmetic the hit lay up to 0.5 mm behind the plane, where the
    shadow ray's offset no longer cleared the surface and the boundary term shaded the sliver black."""
    from invrender.render.interaction import ray_triangle

    tri = torch.tensor([[-3.06615, 7.98411, 63.02650], [-2.07350, 5.25197, 62.28935], [-2.08186, 5.25026, 62.28456]])
    g = torch.Generator().manual_seed(0)
    w = torch.rand(64, 3, generator=g) + 1e-3
    target = (w / w.sum(1, keepdim=True)).double() @ tri.double()  # points inside the triangle
    d = (target / target.norm(dim=1, keepdim=True)).float()
    o = torch.zeros(64, 3)
    s, b1, b2 = ray_triangle(o, d, tri.expand(64, 3, 3))
    assert s.dtype == torch.float32
    t64 = tri.double()
    n = torch.linalg.cross(t64[1] - t64[0], t64[2] - t64[0])
    s_exact = (t64[0] @ n) / (d.double() @ n)
    assert (s.double() - s_exact).abs().max() < 2e-5  # float32 rounding at 63 m is 4e-6
    x = (1 - b1 - b2)[:, None].double() * t64[0] + b1[:, None].double() * t64[1] + b2[:, None].double() * t64[2]
    assert (x - s_exact[:, None] * d.double()).norm(dim=1).max() < 2e-5
    s_e, p_e = make_accel(tri, torch.tensor([[0, 1, 2]]), "embree").intersect(o, d)
    assert (p_e == 0).all() and (s_e.double() - s_exact).abs().max() < 2e-5


def test_embree_answers_an_empty_batch():
    mesh = box(1.0)
    s, p = make_accel(mesh.vertices, mesh.faces, "embree").intersect(torch.zeros(0, 3), torch.zeros(0, 3))
    assert s.shape == p.shape == (0,)
    assert make_accel(mesh.vertices, mesh.faces, "embree").occluded(torch.zeros(0, 3), torch.zeros(0, 3)).shape == (0,)


def test_bvh_is_cached_until_the_vertices_change():
    mesh = box(1.0)
    a = make_accel(mesh.vertices, mesh.faces)
    assert make_accel(mesh.vertices.clone(), mesh.faces) is a
    assert make_accel(mesh.vertices + 1e-3, mesh.faces) is not a


def _two_objects() -> ir.Scene:
    pose = ir.Pose(ir.Rotation.from_axis_angle([0.3, -0.2, 0.5]), [0.2, -0.1, 1.0])
    cam = ir.Camera.look_at((0.5, 0.3, 5), (0, 0, 0), (0, 1, 0), 40.0, 24, 24)
    return ir.Scene([ir.Object(box(1.2), ir.Diffuse(0.7), pose), ir.Object(backdrop(6.0), ir.Diffuse(0.5))],
                    [ir.PointLight((2.0, 2.0, 4.0), 20.0)], cam)


def test_merged_world_bvh_answers_like_one_query_per_object():
    scene = _two_objects()
    world = build_world(scene, scene.parameters())
    assert world.merged is not None
    per_object = dataclasses.replace(world, merged=None)
    o, d = _rays(5000, seed=1)
    o = o * 2
    b = torch.zeros(o.shape[0], dtype=torch.int64)
    s_m, obj_m, prim_m = trace(world, b, o, d)
    s_o, obj_o, prim_o = trace(per_object, b, o, d)
    assert set(obj_o.unique().tolist()) == {-1, 0, 1}
    same = (obj_m == obj_o) & (prim_m == prim_o)
    assert float(same.float().mean()) > 0.995
    hit = same & (obj_o >= 0)
    assert torch.allclose(s_m[hit], s_o[hit], rtol=1e-4, atol=1e-5)
    assert torch.equal(occluded(world, b, o, d)[same], occluded(per_object, b, o, d)[same])


def test_batched_poses_keep_one_query_per_object():
    scene = _two_objects()
    scene.objects[0].pose = ir.Pose(translation=torch.tensor([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0]]))
    assert build_world(scene, scene.parameters()).merged is None


def test_render_is_the_same_with_either_backend():
    scene = _two_objects()
    a = ir.render(scene, spp=2, seed=0, backend="embree")
    b = ir.render(scene, spp=2, seed=0, backend="torch")
    differs = ((a - b).abs() > 1e-4 * float(a.max())).any(-1)
    assert float(differs.float().mean()) < 0.01                       # a sample on a shared edge, at most


def test_ray_plane_second_derivatives_stay_finite_for_a_line_in_the_plane():
    """The boundary Jacobians differentiate edge points twice. A mesh edge lying in the plane of a face it
    touches (coplanar parts, as on the ISS) has n . d = 0: the floored denominator must still give finite first
    and second derivatives, not 1 / den^2 overflowing float32."""
    from invrender.vecmath import ray_plane

    o = torch.tensor([[0.0, 0.0, 1e-7]], requires_grad=True)
    d = torch.tensor([[1.0, 0.0, 0.0]], requires_grad=True)
    p = torch.zeros(1, 3)
    n = torch.tensor([[0.0, 0.0, 2.0]], requires_grad=True)
    s = ray_plane(o, d, p, n)
    u = torch.zeros_like(s, requires_grad=True)
    grads = torch.autograd.grad((u * s).sum(), [o, d, n], create_graph=True)
    second, = torch.autograd.grad(sum(g.sum() for g in grads), u)
    assert torch.isfinite(s).all() and all(torch.isfinite(g).all() for g in grads)
    assert torch.isfinite(second).all()
    with torch.no_grad():
        assert float(ray_plane(o, d + torch.tensor([0.0, 0.0, 1.0]), p, n)) == pytest.approx(-1e-7)


@pytest.mark.parametrize("backend", ["embree", "torch"])
def test_self_intersection_curve_of_a_sunk_boom_is_whole(backend):
    """A square boom (side 0.08) sunk into a box face: the curve where it pierces the face is the closed square,
    perimeter 0.32, although the face's diagonal passes through two of the boom's faces (every face an edge
    passes through counts, not only the nearest; before, a side was missing: 0.247)."""
    from invrender.models.primitives import box_part, merge, to_mesh
    from invrender.render.boundary.intersections import self_intersections

    mesh = to_mesh(merge([box_part((1.0, 1.0, 1.0)), box_part((0.6, 0.08, 0.08), (0.75, 0.15, 0.17))]), "flat")
    cuts = self_intersections(mesh, mesh.vertices, make_accel(mesh.vertices, mesh.faces, backend))
    Q0, Q1 = cuts.endpoints(mesh.vertices, mesh.faces)
    assert float((Q1 - Q0).norm(dim=-1).sum()) == pytest.approx(0.32, abs=1e-5)
    assert torch.allclose(Q0[:, 0], torch.full_like(Q0[:, 0], 0.5)) and torch.allclose(Q1[:, 0], Q0[:, 0])
    ends = torch.cat([Q0, Q1]).round(decimals=5)
    _, counts = torch.unique(ends, dim=0, return_counts=True)
    assert bool((counts == 2).all()), counts                        # a closed curve: each end point shared


@pytest.mark.parametrize("backend", ["embree", "torch"])
def test_side_faces_of_boxes_sharing_their_top_cross_up_to_the_top(backend):
    """Two unit-high boxes with the same top and bottom planes, one turned 30 degrees: their side faces cross
    along 8 vertical lines. Where a line meets the shared top, the corner lies on both boxes' top creases and is
    found from both faces' edges, three end points for one face pair: such a pair is kept, spanning its extreme
    ones (before, it was dropped, and each line lost its piece next to the top or bottom)."""
    from invrender.models.primitives import box_part, merge, rotation, to_mesh, transform
    from invrender.render.boundary.intersections import self_intersections

    mesh = to_mesh(merge([box_part(1.0), transform(box_part(1.0), rotation("z", math.radians(30)))]), "flat")
    cuts = self_intersections(mesh, mesh.vertices, make_accel(mesh.vertices, mesh.faces, backend))
    Q0, Q1 = cuts.endpoints(mesh.vertices.double(), mesh.faces)
    # the 8 points where the two squares' outlines cross (the turned square's edge lines against x, y = +-0.5)
    points = []
    for k in range(4):  # edge k of the turned square: the points R (0.5 n_k + t tangent_k), n_k at 90 k deg
        a = math.radians(90 * k + 30)
        n, tangent = (math.cos(a), math.sin(a)), (-math.sin(a), math.cos(a))
        for axis in (0, 1):
            for side in (-0.5, 0.5):
                t = (side - 0.5 * n[axis]) / tangent[axis]
                p = (0.5 * n[0] + t * tangent[0], 0.5 * n[1] + t * tangent[1])
                if abs(t) <= 0.5 and max(abs(p[0]), abs(p[1])) <= 0.5 + 1e-9:
                    points.append(p)
    assert len(points) == 8
    for z in (0.45, 0.0, -0.45):  # next to the top, in the middle, next to the bottom of each line
        for p in points:
            X = torch.tensor([p[0], p[1], z], dtype=torch.float64)
            u = Q1 - Q0
            lam = (((X - Q0) * u).sum(-1) / (u * u).sum(-1).clamp_min(1e-30)).clamp(0, 1)
            dist = (Q0 + lam[:, None] * u - X).norm(dim=-1)
            assert float(dist.min()) < 1e-5, (p, z, float(dist.min()))


def _hinge(flap: float) -> ir.Mesh:
    """Two open 0.85 x 1.2 panels crossing along the y axis 100 degrees apart, each running `flap` past the
    crossing (the radiator hinges of the ISS): their crossing spans their whole width, its ends on both panels'
    borders, where a ray query along an edge hits or misses the other panel as float rounding falls."""
    def panel(angle: float) -> torch.Tensor:
        u = torch.tensor([math.cos(angle), 0.0, math.sin(angle)])
        a, b = -flap * u, 0.8 * u
        y = torch.tensor([0.0, 0.6, 0.0])
        return torch.stack([a - y, b - y, b + y, a + y])
    return ir.Mesh(torch.cat([panel(0.45), panel(2.2)]), torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]),
                   shading="flat")


@pytest.mark.parametrize("backend", ["embree", "torch"])
@pytest.mark.parametrize("flap", [0.003, 0.05])
@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_panels_crossing_along_their_whole_width(backend, flap, scale):
    """The crossing is the whole segment y in [-0.6, 0.6] on the y axis (each face pair's segment from the two
    triangles themselves; before, one pair's two end points were both found at y = 0.6 and the curve was 0.07
    long), in any unit: scaled by 1e3 (millimetres) it is 1e3 times as long (a tolerance in absolute units once
    lost 6 % of it there)."""
    from invrender.render.boundary.intersections import self_intersections

    hinge = _hinge(flap)
    mesh = ir.Mesh(hinge.vertices * scale, hinge.faces, shading="flat")
    cuts = self_intersections(mesh, mesh.vertices, make_accel(mesh.vertices, mesh.faces, backend))
    Q0, Q1 = (Q / scale for Q in cuts.endpoints(mesh.vertices, mesh.faces))
    assert float((Q1 - Q0).norm(dim=-1).sum()) == pytest.approx(1.2, abs=1e-5)
    assert float(torch.cat([Q0, Q1])[:, [0, 2]].abs().max()) < 1e-6
    ys = torch.cat([Q0[:, 1], Q1[:, 1]])
    assert float(ys.min()) == pytest.approx(-0.6, abs=1e-6) and float(ys.max()) == pytest.approx(0.6, abs=1e-6)


@pytest.mark.parametrize("backend", ["embree", "torch"])
def test_a_part_resting_on_a_face_crosses_nothing(backend):
    """A fin standing on a plate touches it along its bottom edge without passing through it: no crossing
    curve (the fin's edge is already an open boundary; a curve there too would count its jump twice)."""
    from invrender.render.boundary.intersections import self_intersections

    fin = torch.tensor([[-0.7, 0.0, 0.0], [0.7, 0.0, 0.0], [0.7, 0.0, 0.5], [-0.7, 0.0, 0.5]])
    plate = torch.tensor([[-1.0, -0.8, 0.0], [1.0, -0.8, 0.0], [1.0, 0.8, 0.0], [-1.0, 0.8, 0.0]])
    mesh = ir.Mesh(torch.cat([fin, plate]), torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]))
    cuts = self_intersections(mesh, mesh.vertices, make_accel(mesh.vertices, mesh.faces, backend))
    assert cuts.faces.shape[0] == 0


def test_embree_packets_do_not_pass_between_faces_that_share_an_edge():
    """Edge sampling aims rays exactly at mesh edges: such a ray must hit one of the faces that share the edge,
    not pass between them to something behind. Embree's packet queries do so only in its robust mode (without
    it, 14 % of a satellite's silhouette samples came back with the backdrop's hit, and its y gradient moved by
    8 %): here they must do no worse than Embree's one-ray query (embreex), ray by ray."""
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    mesh = icosphere(3)
    V, E = mesh.vertices, mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    one_ray = rtcore_scene.EmbreeScene()
    TriangleMesh(one_ray, V.numpy(), mesh.faces.numpy().astype("int32"))
    g = torch.Generator().manual_seed(0)
    far, far_one_ray = 0, 0
    for _ in range(4):
        o = torch.randn(3, generator=g)
        o = 4.0 * o / o.norm()
        m = 0.5 * (V[E[:, 0]] + V[E[:, 1]])
        d = m[((m - o) * m).sum(-1) < -0.05] - o      # edges on the side that faces o, away from the silhouette
        dist = d.norm(dim=1)
        d = d / dist[:, None]
        s, _ = make_accel(V, mesh.faces, "embree").intersect(o.expand_as(d), d)
        far += int((s > dist * (1 + 1e-4)).sum())
        s1 = torch.from_numpy(one_ray.run(o.expand_as(d).contiguous().numpy(), d.numpy(), output=1)["tfar"])
        far_one_ray += int((s1 > dist * (1 + 1e-4)).sum())
    assert far <= far_one_ray + 2, (far, far_one_ray)
    assert far_one_ray < 100                          # of about 5700 rays: the rare float32 cracks of Embree itself


def test_auto_backend_falls_back_to_torch_where_the_embree_library_does_not_load(monkeypatch):
    from invrender.accel import embree
    from invrender.accel.torch_brute import BruteForceAccel

    def missing():
        raise RuntimeError("embreex is installed but its libembree4 library was not found")

    monkeypatch.setattr(embree, "_embree", missing)
    mesh = box(1.0)
    assert isinstance(make_accel(mesh.vertices, mesh.faces), BruteForceAccel)


def test_the_bvh_is_rebuilt_only_when_the_geometry_changes():
    """make_accel's cache: the same vertices (even a copy) reuse the BVH; a moved vertex, an in-place edit, or two
    vertices swapped (the same plain sum) build a new one."""
    mesh = icosphere(1, 1.0)
    V, F = mesh.vertices.clone(), mesh.faces
    first = make_accel(V, F)
    assert make_accel(V.clone(), F) is first
    moved = V.clone()
    moved[3, 0] += 1e-3
    assert make_accel(moved, F) is not first
    swapped = V.clone()
    swapped[[0, 5]] = swapped[[5, 0]]
    assert make_accel(swapped, F) is not first
    V[2, 1] -= 1e-3  # in place: the same tensor object, new data
    assert make_accel(V, F) is not first
