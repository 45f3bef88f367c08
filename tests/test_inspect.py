"""`ir.inspect_mesh` / `invrender inspect`: each defect a CAD model can hold, counted on a small procedural mesh
built here, and the command's outputs and refusals."""

import json

import numpy as np
import pytest
import torch

import invrender as ir
from invrender import cli
from invrender.diagnostics.inspect import EDGE_KINDS, triangles_overlap_2d
from invrender.imageio_utils import read_image
from invrender.models.primitives import box_part, cylinder_part, merge, rotation, to_mesh, transform


def two_boxes_sharing_a_top():
    """A unit box and a smaller one sunk into it whose top face lies on the unit box's top plane (z = 0.5)
    and pokes out through its +x side."""
    return to_mesh(merge([box_part(1.0), box_part((0.6, 0.5, 0.6), center=(0.5, 0.1, 0.2))]))


def crossing_rods():
    rod = cylinder_part(0.1, 2.0, segments=12)
    return to_mesh(merge([rod, transform(rod, rotation("x", np.pi / 2))]))


def sheet(n: int = 3):
    """A flat n x n grid of quads in z = 0 (two triangles each): an open part with 4 n boundary edges."""
    g = np.arange(n + 1)
    V = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2) / n
    V = np.concatenate([V, np.zeros((len(V), 1))], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    b, c, d = a + n + 1, a + n + 2, a + 1
    return to_mesh((V, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])))


def test_coplanar_top_of_two_boxes_found_and_cleaned_away():
    r = ir.inspect_mesh(two_boxes_sharing_a_top())
    assert (r.parts, r.closed_parts, r.boundary_edges, r.repeated_faces) == (2, 2, 0, 0)
    assert r.coplanar.planes == 1 and r.coplanar.faces == 4 and r.coplanar.untested_pairs == 0
    assert r.coplanar.largest[0]["parts"] == 2
    n, offset = r.coplanar.largest[0]["normal"], r.coplanar.largest[0]["offset"]
    assert abs(abs(n[2]) - 1) < 1e-6 and abs(offset * n[2] - 0.5) < 1e-6          # the plane z = 0.5
    assert r.self_intersections > 0                                             # the small box's sides pierce
    assert r.cleaning.united == 2 and r.cleaned_coplanar.faces == 0 and r.cleaned_self_intersections == 0


def test_boxes_side_by_side_touch_but_do_not_overlap():
    # coplanar tops meeting along an edge: touching is no overlap
    r = ir.inspect_mesh(to_mesh(merge([box_part(1.0), box_part(1.0, center=(1.0, 0, 0))])))
    assert r.coplanar.faces == 0 and r.coplanar.pairs == 0


def test_repeated_face():
    V, F = box_part(1.0)
    r = ir.inspect_mesh(to_mesh((V, np.concatenate([F, F[:1, ::-1]]))))      # face 0 again, wound the other way
    assert (r.faces, r.repeated_faces, r.parts, r.closed_parts, r.boundary_edges) == (13, 1, 1, 1, 0)
    assert r.coplanar.faces == 0                                                # a repeat is not another part
    assert r.cleaning.faces_before == 13 and r.cleaning.faces_after == 12


def test_open_sheet_boundary_edges():
    r = ir.inspect_mesh(sheet(3))
    assert (r.parts, r.closed_parts, r.boundary_edges, r.non_manifold_edges) == (1, 0, 12, 0)
    assert r.cleaning.united == 0 and r.cleaned_boundary_edges == 12


def test_crossing_rods_intersect_and_cleaning_unites_them():
    r = ir.inspect_mesh(crossing_rods())
    assert (r.parts, r.closed_parts, r.coplanar.faces) == (2, 2, 0)
    assert r.self_intersections > 0
    assert r.cleaning.united == 2 and r.cleaned_self_intersections == 0
    assert "2 of 2 closed parts united" in str(r)


def test_triangles_overlap_2d():
    A = torch.tensor([[[0.0, 0], [1, 0], [0, 1]]] * 4, dtype=torch.float64)
    B = torch.tensor([[[0.2, 0.2], [1, 0.2], [0.2, 1]],       # overlaps
                      [[1.0, 0], [1, 1], [0, 1]],             # shares the hypotenuse only
                      [[2.0, 0], [3, 0], [2, 1]],             # apart
                      [[0.0, 0], [1, 0], [0, 1]]], dtype=torch.float64)   # the same triangle
    assert triangles_overlap_2d(A, B, 1e-9).tolist() == [True, False, False, True]


def test_open_boundary_and_sheet_picture_from_a_camera(tmp_path):
    camera = ir.Camera.look_at((0.5, 0.5, 2.0), (0.5, 0.5, 0), (0, 1, 0), 50.0, 48, 48)
    r = ir.inspect_mesh(sheet(2), camera=camera, out=tmp_path)
    kinds = r.view["kinds"]
    assert list(kinds) == list(EDGE_KINDS)
    assert kinds["open boundary"]["segments"] == 8 and kinds["open boundary"]["visible_segments"] == 8
    assert kinds["silhouette"]["segments"] == kinds["intersection curve"]["segments"] == 0
    assert read_image(tmp_path / "edges.png").shape[2] == 3
    saved = json.loads((tmp_path / "inspect.json").read_text())
    assert saved["boundary_edges"] == 8 and saved["view"]["camera"]["width"] == 48


def test_cli_writes_report_and_picture(tmp_path, capsys):
    import trimesh

    mesh = two_boxes_sharing_a_top()
    path = tmp_path / "boxes.ply"
    trimesh.Trimesh(mesh.vertices.numpy(), mesh.faces.numpy(), process=False).export(path)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps(ir.Camera.look_at((2.0, 1.5, 3.0), (0, 0, 0), (0, 1, 0), 40.0, 64, 64).to_json()))
    out = tmp_path / "out"
    assert cli.main(["inspect", str(path), "--out", str(out), "--camera", str(cam)]) == 0
    printed = capsys.readouterr().out
    assert "coplanar overlapping faces of different parts: 4 faces on 1 plane" in printed
    report = json.loads((out / "inspect.json").read_text())
    assert report["faces"] == 24 and report["coplanar"]["faces"] == 4 and report["cleaning"]["united"] == 2
    assert report["view"]["kinds"]["silhouette"]["visible_segments"] > 0
    assert read_image(out / "edges.png").shape[:2] == (768, 768)                   # drawn at 12x of 64 px
    assert not [p for p in out.iterdir() if p.name.startswith(".")]                  # no temporary files left


@pytest.mark.parametrize("content", [None, b"glTF\x02\x00\x00\x00garbage"])
def test_cli_refuses_a_missing_or_corrupt_mesh_in_one_line(tmp_path, capsys, content):
    path = tmp_path / "model.glb"
    if content is not None:
        path.write_bytes(content)
    assert cli.main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and err.startswith("invrender inspect: error:"), err


def test_cli_refuses_an_unwritable_out_before_loading(tmp_path, capsys):
    (tmp_path / "a_file").write_text("x")
    assert cli.main(["inspect", str(tmp_path / "missing.glb"), "--out", str(tmp_path / "a_file")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "missing.glb" not in err, err
