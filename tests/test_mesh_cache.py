"""The on-disk cache of cleaned meshes (scene/mesh_cache.py): a second process's cleaning of the same content
is read back, equal to the computed one; an unreadable entry is recomputed; "off" stores nothing; the key
follows the content, not the object."""

from __future__ import annotations

import importlib

import torch

from invrender.models.primitives import box_part, merge, to_mesh

cleaning = importlib.import_module("invrender.scene.cleaning")
mesh_cache = importlib.import_module("invrender.scene.mesh_cache")


def _assembly():
    """Two boxes that overlap, which cleaning unites: a mesh that cleaning changes."""
    return to_mesh(merge([box_part((1.0, 1.0, 1.0)), box_part((0.4, 0.4, 1.6), (0.2, 0.0, 0.3))]), "flat")


def _entries(folder):
    return sorted((folder / "clean").glob("*.npz")) if (folder / "clean").is_dir() else []


def test_a_cleaned_mesh_is_stored_and_read_back(tmp_path, monkeypatch):
    monkeypatch.setenv("INVRENDER_CACHE", str(tmp_path))
    monkeypatch.setattr(mesh_cache, "MIN_FACES", 1)
    first = cleaning.clean_mesh(_assembly())
    assert len(_entries(tmp_path)) == 1 and first.report.united == 2  # the boxes united: a changed mesh
    again = cleaning.clean_mesh(_assembly())  # a new object with the same content: read from disk
    assert torch.equal(again.mesh.vertices, first.mesh.vertices) and torch.equal(again.mesh.faces, first.mesh.faces)
    assert str(again.report) == str(first.report)
    moved = _assembly()
    moved.vertices[:, 0] += 0.5  # other content: another entry
    cleaning.clean_mesh(moved)
    assert len(_entries(tmp_path)) == 2


def test_an_unreadable_entry_is_recomputed_and_off_stores_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("INVRENDER_CACHE", str(tmp_path))
    monkeypatch.setattr(mesh_cache, "MIN_FACES", 1)
    first = cleaning.clean_mesh(_assembly())
    (entry,) = _entries(tmp_path)
    entry.write_bytes(b"not an npz")
    again = cleaning.clean_mesh(_assembly())
    assert torch.equal(again.mesh.faces, first.mesh.faces)
    assert entry.read_bytes()[:2] == b"PK"  # written again
    entry.unlink()
    monkeypatch.setenv("INVRENDER_CACHE", "off")
    assert mesh_cache.cache_dir() is None
    off = cleaning.clean_mesh(_assembly())  # computed, not stored anywhere
    assert torch.equal(off.mesh.faces, first.mesh.faces) and _entries(tmp_path) == []
    assert mesh_cache.load("clean", entry.stem) is None
