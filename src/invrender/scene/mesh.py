"""Triangle meshes and loading through trimesh (OBJ, PLY, STL, GLB / glTF)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .checks import as_real, as_tensor, one_line

_NORMAL_MODES = ("file", "smooth", "flat")
MAX_EDGE_FACES = 4  # faces kept per edge (a non-manifold edge of more drops the rest)
WELD_TOL = 1e-6  # vertices closer than this times the bounding-box diagonal are one point of the edge topology


class Mesh:
    """A triangle mesh.

    vertices [V, 3] float (kept as given: a leaf with requires_grad=True receives gradients),
    faces [F, 3] int64, uv [V, 2] or None (texture coordinates, v up as in OBJ),
    normals [V, 3] or None (vertex shading normals; None or shading="flat" shades with face normals).
    shading: "smooth" interpolates vertex normals (computed from the faces when `normals` is None),
    "flat" uses face normals.

    Legal: non-manifold edges (parts of a CAD assembly meeting along an edge), open boundaries, inconsistent
    winding, unreferenced vertices and some zero-area faces (they render as nothing). Refused with a ValueError
    naming the argument: NaN / infinite coordinates, face indices out of range, no faces, and a mesh whose every
    face has zero area (repeated or collinear corners): it has no surface to render.
    """

    def __init__(self, vertices, faces, uv=None, normals=None, shading: str | None = None):
        self.vertices = as_tensor(vertices, "vertices", (3,))
        if self.vertices.dim() != 2 or self.vertices.shape[0] < 3:
            raise ValueError(f"vertices: expected [V, 3] with V >= 3, got {list(self.vertices.shape)}")
        try:
            f = torch.as_tensor(faces)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"faces: expected a [F, 3] integer array, got {type(faces).__name__}") from None
        if f.dim() != 2 or f.shape[-1] != 3 or f.shape[0] == 0:
            raise ValueError(f"faces: expected a non-empty [F, 3] integer array, got {list(f.shape)}")
        if f.is_floating_point():
            raise ValueError("faces: expected integer vertex indices, got floats")
        f = f.to(torch.int64)
        if int(f.min()) < 0 or int(f.max()) >= self.vertices.shape[0]:
            raise ValueError(f"faces: indices must lie in [0, {self.vertices.shape[0] - 1}], "
                             f"got [{int(f.min())}, {int(f.max())}]")
        self.faces = f
        if not bool(_doubled_areas(self.vertices, f).gt(0).any()):
            raise ValueError(f"faces: all {f.shape[0]} faces have zero area (repeated or collinear corners); "
                             "the mesh has no surface to render")
        self.uv = None if uv is None else as_tensor(uv, "uv", (self.vertices.shape[0], 2))
        self.normals = None if normals is None else as_tensor(normals, "normals", (self.vertices.shape[0], 3))
        if shading is None:
            shading = "smooth" if self.normals is not None else "flat"
        if shading not in ("smooth", "flat"):
            raise ValueError(f"shading: expected 'smooth' or 'flat', got {shading!r}")
        self.shading = shading
        self._topology = None

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def vertex_normals(self, vertices: torch.Tensor | None = None) -> torch.Tensor:
        """Area-weighted vertex normals [V, 3] of `vertices` (default: this mesh's), differentiable."""
        v = self.vertices if vertices is None else vertices
        tri = v[self.faces]
        fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n = torch.zeros_like(v).index_add(0, self.faces.reshape(-1), fn.repeat_interleave(3, 0))
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)

    def edges(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Unique undirected edges [E, 2] and their adjacent faces [E, K] (K = 2 on a manifold mesh, up to
        MAX_EDGE_FACES where parts of a CAD assembly meet along an edge; -1 pads, so a boundary edge has
        [f, -1, ...]). Vertices at the same position are welded first (files split them to carry per-corner
        normals or UVs; unwelded, every edge of such a mesh would be a boundary, and a silhouette would be
        found twice); split copies count as one point within WELD_TOL of the mesh's size (float32 transforms in
        the exporter leave a CAD model's copies a few ulps apart), and an edge's end points are the first vertex
        index of each point. A face coincident with
        an earlier one (CAD shells often repeat each face with the opposite winding to make it double-sided) is
        the same surface and is left out of the adjacency, as is a face collapsed by the welding (a sliver).
        Cached: topology does not change."""
        return self._edge_topology()[0]

    def seams(self) -> torch.Tensor:
        """bool [E] per edge of `edges()`: its two faces meet there with different vertex normals or UVs (split
        vertices), so that smooth shading or a texture jumps across it."""
        return self._edge_topology()[1]

    def welded_faces(self) -> torch.Tensor:
        """faces [F, 3] with each vertex index replaced by the first index at the same position."""
        return self._edge_topology()[2]

    def first_copies(self) -> torch.Tensor:
        """int64 [F]: the first face with the same three welded vertices (the face itself unless it repeats an
        earlier one; repeats are left out of `edges`)."""
        return self._edge_topology()[3]

    def repeated_faces(self) -> torch.Tensor:
        """bool [F]: the face has the same three welded vertices as an earlier one."""
        return self.first_copies() != torch.arange(self.num_faces)

    def collapsed_faces(self) -> torch.Tensor:
        """bool [F]: two of the face's corners weld into one point (no area at the weld tolerance; left out of
        `edges`)."""
        return self._edge_topology()[4]

    def _edge_topology(self):
        """((edges, adjacency), seams, welded faces, first copies, collapsed faces), built once (see `edges`)."""
        if self._topology is None:
            F, V = self.faces.shape[0], int(self.vertices.shape[0])
            same_position = _weld_groups(self.vertices.detach(), WELD_TOL)
            faces_w = _first_of_group(same_position)[self.faces]                  # welded vertex indices
            same_face = unique_rows(faces_w.sort(1).values)[1]
            first_copy = _first_of_group(same_face)
            collapsed = (faces_w[:, 0] == faces_w[:, 1]) | (faces_w[:, 1] == faces_w[:, 2]) | (
                faces_w[:, 2] == faces_w[:, 0])                                 # two corners at one point
            kept = (first_copy == torch.arange(F)) & ~collapsed                 # nor a repeat of an earlier face
            corners = [[0, 1], [1, 2], [2, 0]]
            e = torch.cat([faces_w[kept][:, c] for c in corners])
            e_orig = torch.cat([self.faces[kept][:, c] for c in corners])        # the same corners, unwelded
            face_of = torch.arange(F)[kept].repeat(3)
            flip = e[:, 0] > e[:, 1]
            key = torch.where(flip[:, None], e.flip(1), e)
            e_orig = torch.where(flip[:, None], e_orig.flip(1), e_orig)          # aligned with key's order
            code = key[:, 0] * V + key[:, 1]
            order = torch.argsort(code, stable=True)
            code_s = code[order]
            uniq, counts = torch.unique_consecutive(code_s, return_counts=True)
            first_k = torch.cumsum(counts, 0) - counts
            second_k = torch.where(counts > 1, first_k + 1, first_k)
            K = max(2, min(MAX_EDGE_FACES, int(counts.max())))
            slot = torch.arange(K)
            pos = (first_k[:, None] + slot).clamp_max(code_s.shape[0] - 1)
            adj = torch.where(slot < counts[:, None], face_of[order][pos], torch.full_like(pos, -1))   # [E, K]
            edges = torch.stack([uniq // V, uniq % V], 1)
            o0, o1 = e_orig[order][first_k], e_orig[order][second_k]             # [E, 2] each face's own indices
            split = (counts > 1) & (o0 != o1).any(-1)
            jumps = torch.zeros_like(split)
            for attr in (self.normals, self.uv):
                if attr is not None:
                    jumps |= ((attr[o0] - attr[o1]).abs().amax(-1) > 1e-6).any(-1)  # at either end point
            seams = split & jumps
            self._topology = ((edges, adj), seams, faces_w, first_copy, collapsed)
        return self._topology

    def __repr__(self) -> str:
        return f"Mesh(V={self.vertices.shape[0]}, F={self.faces.shape[0]}, shading={self.shading!r})"


def _doubled_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Twice the area |(b - a) x (c - a)| [F] of each face, in float64, set to 0 below float32's resolution of
    the mesh's size L (the bounding-box diagonal): below (eps_32 L)^2 a face is degenerate in the renderer's
    float32 arithmetic."""
    v = vertices.detach().double()
    a, b, c = v[faces].unbind(1)
    area2 = torch.linalg.cross(b - a, c - a).norm(dim=-1)
    L = float((v.amax(0) - v.amin(0)).norm())
    return torch.where(area2 > (torch.finfo(torch.float32).eps * L) ** 2, area2, torch.zeros_like(area2))


def _weld_groups(vertices: torch.Tensor, rel_tol: float) -> torch.Tensor:
    """Group labels [V] joining vertices [V, 3] within rel_tol times the bounding-box diagonal of each other
    (transitively, as connected components of the 'close' relation)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    P = vertices.double().numpy()
    radius = rel_tol * float(np.linalg.norm(P.max(0) - P.min(0)))
    pairs = cKDTree(P).query_pairs(radius, output_type="ndarray")
    n = P.shape[0]
    close = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return torch.from_numpy(connected_components(close, directed=False)[1]).long()


def _first_of_group(group: torch.Tensor) -> torch.Tensor:
    """For group labels [N] (the inverse of torch.unique), the smallest index in each element's group -> [N]."""
    n = group.shape[0]
    first = torch.full((int(group.max()) + 1,), n, dtype=torch.int64)
    return first.scatter_reduce(0, group, torch.arange(n), reduce="amin")[group]


def load_mesh(path: str | Path, normals: str = "file", scale: float = 1.0) -> Mesh:
    """Load OBJ, PLY, STL or GLB / glTF with trimesh; a scene graph is flattened with its node transforms.

    normals: "file" uses the file's vertex normals when it has them (smooth shading) and face normals
    otherwise; "smooth" computes area-weighted vertex normals; "flat" shades with face normals.
    scale: multiplies the vertex positions (e.g. 1000 for a model in km rendered in metres).
    Any problem with the file (missing, unreadable, corrupt, truncated, no triangles, or a mesh that `Mesh`
    refuses) raises a one-line ValueError starting "path: " and naming the file.
    """
    import trimesh

    if normals not in _NORMAL_MODES:
        raise ValueError(f"normals: expected one of {_NORMAL_MODES}, got {normals!r}")
    scale = as_real(scale, "scale")
    if scale == 0:
        raise ValueError("scale: expected a non-zero factor, got 0")
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: no such mesh file: {str(p)!r}")
    try:
        loaded = trimesh.load(str(p), process=False, maintain_order=True)
        parts = _flatten(loaded)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise ValueError(f"path: cannot read mesh {str(p)!r}: {one_line(exc)}") from None
    if not parts:
        raise ValueError(f"path: {str(p)!r} contains no triangles")
    try:
        return _mesh_from_parts(parts, normals, scale)
    except ValueError as exc:
        raise ValueError(f"path: {str(p)!r}: {one_line(exc)}") from None


def _mesh_from_parts(parts: list[dict], normals: str, scale: float) -> Mesh:
    """The Mesh of the flattened parts of a file (see load_mesh)."""
    verts, faces, uvs, vns = [], [], [], []
    offset = 0
    has_uv = all(m.get("uv") is not None for m in parts)
    has_n = all(m.get("normals") is not None for m in parts)
    for m in parts:
        verts.append(m["vertices"])
        faces.append(m["faces"] + offset)
        offset += len(m["vertices"])
        if has_uv:
            uvs.append(m["uv"])
        if has_n:
            vns.append(m["normals"])
    with np.errstate(over="ignore", invalid="ignore"):  # values beyond float32 become inf, refused below
        V = torch.from_numpy((np.concatenate(verts) * scale).astype(np.float32))
        UV = torch.from_numpy(np.concatenate(uvs).astype(np.float32)) if has_uv else None
        N = torch.from_numpy(np.concatenate(vns).astype(np.float32)) if has_n else None
    F = torch.from_numpy(np.concatenate(faces).astype(np.int64))
    if not bool(torch.isfinite(V).all()):
        raise ValueError("vertices: non-finite coordinates (NaN, infinite, or beyond float32's range)")
    if normals == "flat":
        return Mesh(V, F, UV, None, shading="flat")
    if normals == "smooth":
        return Mesh(V, F, UV, None, shading="smooth")  # normals follow the vertices at render time
    if N is not None:
        N = N / N.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return Mesh(V, F, UV, N, shading="smooth")
    return Mesh(V, F, UV, None, shading="flat")


def _flatten(loaded) -> list[dict]:
    """trimesh Trimesh or Scene -> list of {vertices, faces, uv, normals} in world coordinates."""
    import trimesh

    if isinstance(loaded, trimesh.Trimesh):
        return [_part(loaded, np.eye(4))]
    if isinstance(loaded, trimesh.Scene):
        out = []
        for node in loaded.graph.nodes_geometry:
            T, name = loaded.graph[node]
            geom = loaded.geometry.get(name)
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                out.append(_part(geom, T))
        return out
    return []


def _part(m, T: np.ndarray) -> dict:
    v = np.asarray(m.vertices, dtype=np.float64)
    v = v @ T[:3, :3].T + T[:3, 3]
    f = np.asarray(m.faces, dtype=np.int64)
    if np.linalg.det(T[:3, :3]) < 0:
        f = f[:, ::-1]
    uv = getattr(m.visual, "uv", None) if hasattr(m, "visual") else None
    if uv is not None and len(uv) != len(v):
        uv = None
    normals = None
    vn = m._cache.cache.get("vertex_normals")  # present only when the file carried normals
    if vn is not None and len(vn) == len(v):
        normals = np.asarray(vn, dtype=np.float64) @ np.linalg.inv(T[:3, :3])
    return {"vertices": v, "faces": f, "uv": None if uv is None else np.asarray(uv, dtype=np.float64),
            "normals": normals}


def unique_rows(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """torch.unique(rows, dim=0, return_inverse=True, return_counts=True) for non-negative integer rows [N, K],
    in the same (lexicographic) order, by a 1-D unique of one code per row, sum_k rows[:, k] base^(K-1-k) with
    base = max + 1 (unique over rows compares them in a slow path: 15 s of a 1.3M-face mesh's cleaning). Where
    that code would not fit in 62 bits, the first two columns are replaced by their pairs' ids (in the same
    order) first. -> (unique rows [U, K], inverse [N], counts [U])."""
    base = int(rows.max()) + 1 if rows.shape[0] else 1
    if rows.shape[0] == 0 or (rows.shape[1] <= 2 and base ** rows.shape[1] >= 2 ** 62):
        return torch.unique(rows, dim=0, return_inverse=True, return_counts=True)
    if base ** rows.shape[1] >= 2 ** 62:  # pair up the first two columns (ids below 2^31 always pair)
        _, pair, _ = unique_rows(rows[:, :2])
        _, inverse, counts = unique_rows(torch.cat([pair[:, None], rows[:, 2:]], 1))
    else:
        code = rows[:, 0].clone()
        for k in range(1, rows.shape[1]):
            code = code * base + rows[:, k]
        _, inverse, counts = torch.unique(code, return_inverse=True, return_counts=True)
    first = torch.full((counts.shape[0],), rows.shape[0], dtype=torch.int64).scatter_reduce(
        0, inverse, torch.arange(rows.shape[0]), reduce="amin")
    return rows[first], inverse, counts
