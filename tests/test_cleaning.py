"""The cleaned visible surface of CAD assemblies (scene/cleaning.py): what it unites, drops and keeps."""

from __future__ import annotations

import warnings

import pytest
import torch

import invrender as ir
from invrender.models.primitives import box_part, cylinder_part, merge, rotation, to_mesh, transform
from invrender.scene.cleaning import CONTACT_TOL, clean_mesh, mesh_parts, needs_cleaning
from invrender.scene.mesh import WELD_TOL


def _heights(mesh: ir.Mesh) -> torch.Tensor:
    """Each face's height over its longest edge, 2 area / longest edge [F]."""
    tri = mesh.vertices.double()[mesh.faces]
    e = torch.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)
    return torch.linalg.cross(e[:, 0], e[:, 1]).norm(dim=-1) / e.norm(dim=-1).amax(1)


def _size(mesh: ir.Mesh) -> float:
    return float((mesh.vertices.amax(0) - mesh.vertices.amin(0)).norm())


def test_boxes_flush_become_one_closed_solid():
    mesh = to_mesh(merge([box_part((1, 1, 1)), box_part((1, 1, 1), (1, 0.2, 0))]))
    out = clean_mesh(mesh)
    _, _, closed, consistent = mesh_parts(out.mesh)
    assert out.report.united == 2 and closed.tolist() == [True] and consistent.all()
    edges, adj = out.mesh.edges()
    assert bool((adj[:, 1] >= 0).all()) and adj.shape[1] == 2            # no open or non-manifold edge left
    assert bool((_heights(out.mesh) > WELD_TOL * _size(mesh)).all())     # no needle left
    # the surface moved by at most the contact tolerance
    lo, hi = out.mesh.vertices.amin(0), out.mesh.vertices.amax(0)
    assert torch.allclose(lo, torch.tensor([-0.5, -0.5, -0.5]), atol=3 * CONTACT_TOL * _size(mesh))
    assert torch.allclose(hi, torch.tensor([1.5, 0.7, 0.5]), atol=3 * CONTACT_TOL * _size(mesh))


def test_crossing_rods_unite_and_keep_smooth_normals():
    rod = cylinder_part(0.1, 2.0, 12)
    mesh = to_mesh(merge([transform(rod, rotation("x", 1.5708)), transform(rod, rotation("y", 1.5708))]), "smooth")
    out = clean_mesh(mesh)
    assert out.report.united == 2 and out.mesh.shading == "smooth"
    n = out.mesh.normals
    assert n is not None and n.shape == out.mesh.vertices.shape
    assert torch.allclose(n.norm(dim=-1), torch.ones(n.shape[0]), atol=1e-5)
    # away from the crossing each point keeps the normal it had (the original mesh's, not the union's)
    far = (out.mesh.vertices[:, 1].abs() > 0.5).nonzero()[:, 0]              # on the rod along y, past the other
    nearest = torch.cdist(out.mesh.vertices[far], mesh.vertices).argmin(1)
    assert far.numel() > 0 and torch.allclose(n[far], mesh.normals[nearest], atol=1e-4)


def test_open_sheets_and_repeats_of_open_parts_are_kept_as_given():
    q = torch.tensor([[-0.7, -0.5, 0], [0.7, -0.5, 0], [0.7, 0.5, 0], [-0.7, 0.5, 0]])
    sheet = ir.Mesh(torch.cat([q, q]), torch.tensor([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]]), shading="flat")
    assert not needs_cleaning(sheet)
    out = clean_mesh(sheet)
    assert out.mesh is sheet and out.report.repeated_faces == 2 and out.report.closed == 0
    # beside a closed part that is united, the sheet keeps both its copies
    box = box_part((0.2, 0.2, 0.2), (0, 0, 0.5))
    V = torch.cat([sheet.vertices, torch.from_numpy(box[0]).float()])
    F = torch.cat([sheet.faces, torch.from_numpy(box[1]) + 8])
    out = clean_mesh(ir.Mesh(V, F, shading="flat"))
    assert out.report.closed == 1 and out.report.united == 1 and out.mesh.num_faces == 4 + 12


def test_cleaning_is_cached_and_follows_the_vertices():
    mesh = to_mesh(merge([box_part((1, 1, 1)), box_part((0.5, 0.5, 0.5), (0.6, 0, 0))]))
    first = clean_mesh(mesh)
    assert clean_mesh(mesh) is first
    mesh.vertices = mesh.vertices * 2
    assert clean_mesh(mesh) is not first


def test_the_cleaned_image_is_the_image_of_the_mesh_as_given():
    """Cleaning changes what the boundary term samples, not the picture: a render of the united rods equals the
    render of the rods as given but for the pixels on their crossing curves, within the Monte Carlo noise."""
    rod = cylinder_part(0.1, 2.0, 12)
    mesh = to_mesh(merge([transform(rod, rotation("x", 1.2)), transform(rod, rotation("y", 1.5708))]))
    rot = ir.Rotation.from_axis_angle(torch.tensor([0.3, 0.2, 0.1]))
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), ir.Pose(rot, torch.tensor([0.0, 0.0, 1.0])))],
                     [ir.DirectionalLight((-0.3, -0.2, -1.0), 3.0)],
                     ir.Camera.look_at((0, 0, 6), (0, 0, 0), (0, 1, 0), 40.0, 64, 64))
    cleaned, given = (ir.render(scene, spp=64, seed=1, clean=c) for c in (True, False))
    assert float((cleaned - given).abs().mean()) < 2e-3 * float(given.mean())
    assert float((cleaned - given).abs().amax()) < 0.5 * float(given.amax())


def test_vertices_that_require_gradients_are_rendered_as_given_with_a_warning():
    mesh = to_mesh(merge([box_part((1, 1, 1)), box_part((0.5, 0.5, 0.5), (0.6, 0, 0))]))
    mesh.vertices.requires_grad_(True)
    scene = ir.Scene([ir.Object(mesh, ir.Diffuse(0.7), ir.Pose(translation=torch.tensor([0.0, 0.0, 4.0])))],
                     [ir.DirectionalLight((0.2, 0.1, 1.0), 3.0)], ir.Camera(40, 40, 16, 16, 32, 32))
    with pytest.warns(UserWarning, match="objects\\[0\\]: the mesh's vertices require gradients"):
        img = ir.render(scene, spp=2)
    img.sum().backward()
    assert mesh.vertices.grad is not None and bool(mesh.vertices.grad.abs().sum() > 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                                        # once per mesh
        ir.render(scene, spp=2)


def test_a_wall_modelled_twice_with_the_other_diagonal_is_one_wall():
    """A box whose +x wall is modelled a second time, split by the other diagonal: the outline of that wall has
    edges of four faces; cleaning drops the second copy and the box unites as a closed part."""
    V, F = box_part((1, 1, 1))
    quads = [[4, 6, 7, 5]]                                      # the +x quad of box_part, counter-clockwise
    again = torch.tensor([[q[0], q[1], q[3]] for q in quads] + [[q[1], q[2], q[3]] for q in quads])
    mesh = ir.Mesh(torch.from_numpy(V).float(), torch.cat([torch.from_numpy(F), again]), shading="flat")
    _, adj = mesh.edges()
    assert adj.shape[1] > 2 and bool((adj[:, 2] >= 0).any())                # the wall's outline: 3-4 faces
    out = clean_mesh(mesh)
    assert out.report.retriangulated_faces == 2 and out.report.closed == 1 and out.report.united == 1
    _, adj = out.mesh.edges()
    assert adj.shape[1] == 2 and bool((adj[:, 1] >= 0).all())
