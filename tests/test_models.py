"""Procedural models: shapes, sizes, watertightness, outward winding, determinism, benchmark scenes."""

import math

import numpy as np
import pytest
import torch

import invrender as ir
from invrender.models import asteroid, backdrop, box, icosphere, satellite, scenes, space_station


def signed_volume(mesh: ir.Mesh) -> float:
    tri = mesh.vertices.double()[mesh.faces]
    return float((tri[:, 0] * torch.linalg.cross(tri[:, 1], tri[:, 2])).sum() / 6)


def closed(mesh: ir.Mesh) -> bool:
    """Every edge shared by exactly two faces."""
    _, faces = mesh.edges()
    e = torch.cat([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]).sort(1).values
    _, counts = torch.unique(e, dim=0, return_counts=True)
    return bool((faces[:, 1] >= 0).all()) and bool((counts == 2).all())


@pytest.mark.parametrize("s", [0, 2, 5])
def test_icosphere_counts_radius_normals(s):
    m = icosphere(s, 2.0)
    assert m.num_faces == 20 * 4**s and m.shading == "smooth"
    r = m.vertices.norm(dim=1)
    assert torch.allclose(r, torch.full_like(r, 2.0), atol=1e-5)
    assert torch.allclose(m.normals, m.vertices / 2.0, atol=1e-5)
    assert closed(m)
    exact = 4 / 3 * math.pi * 8
    assert 0.6 * exact < signed_volume(m) <= exact  # outward winding, inscribed polyhedron


def test_box_and_backdrop():
    b = box((1.0, 2.0, 3.0), (1.0, 0.0, -1.0))
    assert b.num_faces == 12 and closed(b) and b.shading == "flat"
    assert signed_volume(b) == pytest.approx(6.0)
    assert torch.allclose(b.vertices.mean(0), torch.tensor([1.0, 0.0, -1.0]))
    q = backdrop((4.0, 2.0), z=-3.0)
    assert q.num_faces == 2 and torch.all(q.vertices[:, 2] == -3.0)
    tri = q.vertices[q.faces]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert torch.all(n[:, 2] > 0)  # faces +z
    with pytest.raises(ValueError, match="size"):
        box((1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="subdivisions"):
        icosphere(-1)


def test_satellite_size_determinism_winding():
    trimesh = pytest.importorskip("trimesh")
    m = satellite(0)
    assert m.shading == "flat" and m.normals is None and 100 < m.num_faces < 3000
    lo, hi = m.vertices.min(0).values, m.vertices.max(0).values
    assert 2.0 < float((hi - lo).max()) < 4.5
    assert float(((hi + lo) / 2).abs().max()) < 0.3  # centred at the origin
    assert torch.equal(satellite(0).vertices, m.vertices)
    assert not torch.equal(satellite(1).vertices, m.vertices)
    assert satellite(0, shading="smooth").normals is not None
    parts = trimesh.Trimesh(m.vertices.numpy(), m.faces.numpy(), process=False).split(only_watertight=False)
    closed_parts = [p for p in parts if p.is_watertight]
    assert len(closed_parts) >= 6 and len(parts) > len(closed_parts)  # boxes + nozzle closed, the dish open
    assert all(p.volume > 0 for p in closed_parts)  # wound outward


def test_space_station():
    m = space_station(0)
    assert 500 < m.num_faces < 5000
    extent = m.vertices.max(0).values - m.vertices.min(0).values
    assert 20 < float(extent.max()) < 40
    assert signed_volume(m) > 0
    with pytest.raises(ValueError, match="modules"):
        space_station(modules=0)


def test_asteroid_watertight_deterministic():
    m = asteroid(0, subdivisions=3, radius=250.0)
    assert m.shading == "smooth" and m.normals.shape == m.vertices.shape
    assert closed(m) and signed_volume(m) > 0
    r = m.vertices.norm(dim=1)
    assert 150 < float(r.mean()) < 300 and float(r.min()) > 100
    assert float(r.std() / r.mean()) > 0.03  # not a sphere
    assert torch.equal(asteroid(0, subdivisions=3).vertices, m.vertices)
    assert not torch.equal(asteroid(1, subdivisions=3).vertices, m.vertices)
    assert asteroid(0).num_faces == 5120
    with pytest.raises(ValueError, match="radius"):
        asteroid(radius=-1.0)
    with pytest.raises(ValueError, match="roughness"):
        asteroid(roughness=0.9)


@pytest.mark.parametrize("build", [scenes.sphere_on_backdrop, scenes.satellite_on_backdrop])
def test_benchmark_scenes_geometry(build):
    """The object projects inside the image; the shadow of its centre lands on the visible backdrop,
    beside the object's image."""
    scene = build(128, 96)
    cam = scene.camera
    assert (cam.width, cam.height) == (128, 96)
    obj, wall = scene.objects
    V = obj.pose.apply(obj.mesh.vertices)
    uv, z = cam.project(V)
    assert bool((z > 0).all()) and bool((uv[:, 0] > 0).all()) and bool((uv[:, 0] < 128).all())
    assert bool((uv[:, 1] > 0).all()) and bool((uv[:, 1] < 96).all())
    L = scene.lights[0].position
    zw = float(wall.mesh.vertices[0, 2])
    c = V.mean(0)
    hit = L + (c - L) * (zw - L[2]) / (c[2] - L[2])  # shadow of the centre on the backdrop
    uv_s, _ = cam.project(hit)
    assert 0 < float(uv_s[0]) < 128 and 0 < float(uv_s[1]) < 96
    assert float((uv_s - cam.project(c)[0]).norm()) > 10  # offset from the object's image


def test_sphere_benchmark_face_count():
    scene = scenes.sphere_on_backdrop()
    assert scene.objects[0].mesh.num_faces == 20480 and scene.objects[0].mesh.shading == "smooth"
    assert scenes.satellite_on_backdrop().objects[0].mesh.shading == "flat"
    assert np.isfinite(float(scene.lights[0].intensity[0]))
