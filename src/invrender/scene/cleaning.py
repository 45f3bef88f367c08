"""The visible surface of a CAD assembly, resolved once per mesh in its own frame.

Edge sampling is exact on a surface whose every edge is a real silhouette, crease or open boundary. An
assembly exported from CAD is not one: parts repeat their faces with the opposite winding, caps lie flush on
the faces they are mounted on, booms sink into the bus, neighbouring parts share planes. There the image shows
one surface while the mesh holds several, and an edge of one part that another part covers (inside the other's
coplanar face, or sunk in its volume) carries a jump no image has.

`clean_mesh` rebuilds such a mesh as the surface the camera can see:

1. weld the vertices (within WELD_TOL of the model size, as `Mesh.edges` does) and drop repeated faces (the
   same three welded vertices): a double-sided shell is one surface;
2. split the faces into parts (connected through shared edges) and find the closed ones: every edge shared by
   exactly two faces, wound consistently (re-wound otherwise) and turned outward (positive signed volume);
3. replace the closed parts by their union, computed by manifold3d's exact booleans on the parts inflated by
   CONTACT_TOL of the model size (so that parts flush within that distance overlap): a cap flush on a face,
   a rod through a plate, two boxes sharing a plane become one solid whose edges are ordinary creases, and the
   faces and edges inside it are gone;
4. keep the open parts (sheets, panels, wires modelled as strips) as they are: their crossings with the rest
   are found at render time as self-intersection curves (render/boundary/intersections.py).

The forward pass and the boundary terms both render the cleaned mesh, so the image and its gradient describe
the same surface. Shading attributes ride along as vertex properties: smooth normals (the input's, or the
area-weighted normals of the original mesh, so that shading is unchanged away from the new curves) and UVs,
interpolated where the union cuts a face. Cleaning moves the surface by at most CONTACT_TOL of the model size
(1e-5: a tenth of a millimetre on a 10 m spacecraft), far below a pixel, but it is a new surface, not a function
of the input vertices, so it is for rigid objects (pose, camera, light gradients). A mesh whose vertices require
gradients is rendered as given (see `needs_cleaning`).
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import mesh_cache
from .mesh import WELD_TOL, Mesh, unique_rows

CONTACT_TOL = 1e-5  # closed parts this close (times the model size) touch: each is inflated by it before the union


@dataclass
class CleaningReport:
    """What `clean_mesh` found and changed: parts (connected through shared edges, after welding), closed parts,
    the closed parts united into one surface (`united`; the others failed manifold3d's checks and are kept as
    given, `rejected`), repeated faces (dropped from the united parts, kept in the others), faces collapsed by
    the welding (dropped), re-wound closed parts, and the face counts before and after."""

    parts: int = 0
    closed: int = 0
    united: int = 0
    rejected: int = 0
    repeated_faces: int = 0
    collapsed_faces: int = 0
    retriangulated_faces: int = 0
    needles: int = 0
    rewound: int = 0
    faces_before: int = 0
    faces_after: int = 0

    def __str__(self) -> str:
        return (f"{self.parts} parts, {self.closed} closed ({self.united} united, {self.rejected} kept as given), "
                f"{self.repeated_faces} repeated, {self.retriangulated_faces} re-triangulated and "
                f"{self.collapsed_faces} collapsed faces, {self.rewound} closed "
                f"parts re-wound, {self.needles} needles flipped; "
                f"faces {self.faces_before} -> {self.faces_after}")


@dataclass
class CleanedMesh:
    mesh: Mesh
    report: CleaningReport


def face_parts(welded_faces: torch.Tensor) -> torch.Tensor:
    """Part label [F] of each face: faces joined through shared (welded) edges, transitively."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = welded_faces.shape[0]
    e = torch.cat([welded_faces[:, [0, 1]], welded_faces[:, [1, 2]], welded_faces[:, [2, 0]]]).sort(1).values
    face_of = torch.arange(F).repeat(3)
    _, edge_id, _ = unique_rows(e)
    # faces and edges as the two node sets of one graph: a face's part is its connected component
    n = F + int(edge_id.max()) + 1
    g = coo_matrix((np.ones(3 * F), (face_of.numpy(), (F + edge_id).numpy())), shape=(n, n))
    return torch.from_numpy(connected_components(g, directed=False)[1][:F]).long()


def closed_parts(welded_faces: torch.Tensor, part: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For faces [F, 3] (welded vertex indices) with part labels [F]: (closed [P] bool: every edge of the part
    is shared by exactly two of its faces; consistent [P] bool: each such edge is traversed once in each
    direction, i.e. the part's winding is consistent)."""
    P = int(part.max()) + 1
    directed = torch.cat([welded_faces[:, [0, 1]], welded_faces[:, [1, 2]], welded_faces[:, [2, 0]]])
    face_part = part.repeat(3)
    undirected = directed.sort(1).values
    _, uid, ucount = unique_rows(undirected)
    _, did, dcount = unique_rows(directed)
    open_edge = ucount[uid] != 2
    twisted = dcount[did] != 1
    closed = torch.ones(P, dtype=torch.bool).index_put((face_part[open_edge],), torch.tensor(False))
    consistent = closed & torch.ones(P, dtype=torch.bool).index_put((face_part[twisted],), torch.tensor(False))
    return closed, consistent


def signed_volumes(V: torch.Tensor, faces: torch.Tensor, part: torch.Tensor, num_parts: int) -> torch.Tensor:
    """Signed volume [P] of each part: sum over its faces of det(v0, v1, v2) / 6 (> 0 when wound outward)."""
    tri = V.double()[faces]
    det = (tri[:, 0] * torch.linalg.cross(tri[:, 1], tri[:, 2])).sum(-1) / 6
    return torch.zeros(num_parts, dtype=torch.float64).index_add(0, part, det)


def retriangulated_faces(mesh: Mesh, cos_tol: float = 1e-4) -> torch.Tensor:
    """bool [F]: the face belongs to a quad, two coplanar faces on one edge, whose four (welded) corners an earlier
    quad of the mesh also spans with the other diagonal: the same surface modelled twice (the ISS's handrails
    repeat their side walls this way), which leaves every edge of the quad's outline with four faces. The
    later quad's two faces are marked. Coplanar: |n_0 . n_1| > 1 - cos_tol."""
    edges, adj = mesh.edges()
    two = (adj[:, 1] >= 0) & ((adj[:, 2] < 0) if adj.shape[1] > 2 else True)
    f0, f1 = adj[two, 0], adj[two, 1]
    n = torch.nn.functional.normalize(_normals(mesh.vertices.detach(), mesh.faces), dim=-1)
    flat = (n[f0] * n[f1]).sum(-1).abs() > 1 - cos_tol
    f0, f1 = f0[flat], f1[flat]
    fw = mesh.welded_faces()
    corners = torch.cat([fw[f0], fw[f1]], 1).sort(1).values                       # [Q, 6], each shared corner twice
    keep = torch.ones_like(corners, dtype=torch.bool)
    keep[:, 1:] = corners[:, 1:] != corners[:, :-1]
    quads = corners[keep].reshape(-1, 4)                                           # the 4 corners of each quad
    out = torch.zeros(mesh.num_faces, dtype=torch.bool)
    if quads.shape[0] < 2:
        return out
    _, key, count = unique_rows(quads)
    first = torch.full((count.shape[0],), quads.shape[0], dtype=torch.int64).scatter_reduce(
        0, key, torch.arange(quads.shape[0]), reduce="amin")
    faces_of = torch.stack([f0, f1], 1)
    later = (count[key] > 1) & (torch.arange(quads.shape[0]) != first[key])
    # the later quad repeats the first only when they share no face (a flat fan spans a quad from either edge)
    shared = (faces_of[later][:, :, None] == faces_of[first[key[later]]][:, None, :]).any((1, 2))
    out[faces_of[later][~shared].reshape(-1)] = True
    return out


def mesh_parts(mesh: Mesh, retriangulated: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The mesh's faces as parts: (kept [F'] the indices of the faces that are neither repeats of an earlier face
    (`Mesh.repeated_faces`, `retriangulated_faces`, passed in when already computed) nor collapsed by the
    welding, part [F'] the part label of each, closed [P], consistently wound [P])."""
    if retriangulated is None:
        retriangulated = retriangulated_faces(mesh)
    kept = (~mesh.repeated_faces() & ~mesh.collapsed_faces() & ~retriangulated).nonzero()[:, 0]
    faces_w = mesh.welded_faces()[kept]
    part = face_parts(faces_w)
    return (kept, part, *closed_parts(faces_w, part))


def needs_cleaning(mesh: Mesh) -> bool:
    """Whether `clean_mesh` would change the surface: more than one closed part, a closed part whose faces are
    repeated, or a quad modelled twice (cheap: topology only, no boolean)."""
    retriangulated = retriangulated_faces(mesh)
    return _changes(mesh, mesh_parts(mesh, retriangulated)[2], retriangulated)


def _changes(mesh: Mesh, closed: torch.Tensor, retriangulated: torch.Tensor) -> bool:
    """`needs_cleaning` from the closed parts [P] and re-triangulated faces [F] already found."""
    n = int(closed.sum())
    return n > 1 or (n == 1 and bool(mesh.repeated_faces().any())) or bool(retriangulated.any())


def warn_uncleaned(mesh: Mesh, name: str) -> None:
    """Warn (once per mesh) that a mesh whose vertices require gradients is rendered uncleaned although
    cleaning would change it: its boundary gradients may then be wrong where its parts meet."""
    if getattr(mesh, "_warned_uncleaned", False):
        return
    mesh._warned_uncleaned = True
    retriangulated = retriangulated_faces(mesh)
    closed = mesh_parts(mesh, retriangulated)[2]
    if _changes(mesh, closed, retriangulated):
        warnings.warn(f"{name}: the mesh's vertices require gradients, so it is rendered as given, not cleaned; "
                      f"it has {int(closed.sum())} closed parts and {int(mesh.repeated_faces().sum())} repeated "
                      "faces: edge gradients may be wrong where parts touch or cross (ir.inspect_mesh reports them)",
                      stacklevel=3)


def _vertex_properties(mesh: Mesh) -> torch.Tensor:
    """[V, 3 + k] float64: positions, then smooth normals (3) and UVs (2) where the mesh shades with them."""
    cols = [mesh.vertices.detach()]
    if mesh.shading == "smooth":
        cols.append(mesh.normals if mesh.normals is not None else mesh.vertex_normals().detach())
    if mesh.uv is not None:
        cols.append(mesh.uv)
    return torch.cat([c.detach().double() for c in cols], 1)


def _manifold(props: torch.Tensor, faces: torch.Tensor, welded: torch.Tensor, inflate: float):
    """A manifold3d solid from the faces [f, 3] (original vertex indices, wound outward) of one part, with
    properties [V, 3 + k] and welded vertex ids [V]: split copies of a point are merged through merge vectors,
    keeping their own properties. Each face plane moves `inflate` (scene units) outward, every point the
    same for all its copies (see `_offset_directions`), so that parts flush against each other within that
    distance overlap and unite
    (an exact boolean keeps a cap 1e-7 off the face it sits on as a second wall). None when manifold3d does not
    accept the part."""
    import manifold3d

    used, local = torch.unique(faces, return_inverse=True)
    local = local.reshape(-1, 3)
    w = welded[used]
    first = torch.full((int(w.max()) + 1,), used.shape[0], dtype=torch.int64)
    first = first.scatter_reduce(0, w, torch.arange(used.shape[0]), reduce="amin")[w]
    split = first != torch.arange(used.shape[0])
    X = props[used].clone()
    X[:, :3] += inflate * _offset_directions(X[:, :3], first[local], first)
    mesh = manifold3d.Mesh64(vert_properties=np.ascontiguousarray(X.numpy()),
                             tri_verts=np.ascontiguousarray(local.numpy().astype(np.uint64)),
                             merge_from_vert=np.nonzero(split.numpy())[0].astype(np.uint64),
                             merge_to_vert=first[split].numpy().astype(np.uint64))
    solid = manifold3d.Manifold(mesh)
    return solid if solid.status() == manifold3d.Error.NoError and not solid.is_empty() else None


def _offset_directions(X: torch.Tensor, faces: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """Displacements d [V, 3] per unit offset that move every face plane of faces [F, 3] (outward wound, corners
    at their points' first copies `first` [V]) by 1 along its unit normal n: d solves n_i . d = 1 for the faces
    i at the point in the least-squares, minimum-norm sense, (sum n_i n_i^T)^+ sum n_i; at a box corner d =
    (1, 1, 1), on a flat fan d = n. Planes that coincide before the offset (two parts' tops) coincide after it,
    which an offset along averaged vertex normals would not keep."""
    n = torch.nn.functional.normalize(_normals(X, faces), dim=-1)
    corner = faces.reshape(-1)
    n3 = n.repeat_interleave(3, 0)
    A = torch.zeros(X.shape[0], 3, 3, dtype=X.dtype).index_add(0, corner, n3[:, :, None] * n3[:, None, :])
    b = torch.zeros(X.shape[0], 3, dtype=X.dtype).index_add(0, corner, n3)
    d = (torch.linalg.pinv(A, rtol=1e-3, hermitian=True) @ b[:, :, None])[..., 0]
    return d[first]


def clean_mesh(mesh: Mesh) -> CleanedMesh:
    """The visible surface of `mesh` (see the module docstring), with a report of what changed. Cached on the
    mesh for its current vertex positions."""
    from ..accel.base import fingerprint

    key = fingerprint(mesh.vertices.detach())
    cached = getattr(mesh, "_cleaned", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    out = _clean_on_disk(mesh) if mesh.num_faces >= mesh_cache.MIN_FACES else _clean(mesh)
    mesh._cleaned = (key, out)
    return out


def _clean_on_disk(mesh: Mesh) -> CleanedMesh:
    """`_clean`, through the on-disk cache (scene/mesh_cache.py): keyed by the mesh's arrays and this code."""
    code = [Path(__file__), Path(__file__).with_name("mesh.py")]
    key = mesh_cache.content_key("clean", [mesh.vertices, mesh.faces, mesh.uv, mesh.normals,
                                           torch.tensor([mesh.shading == "smooth"])], code)
    fields = [f.name for f in dataclasses.fields(CleaningReport)]
    stored = mesh_cache.load("clean", key)
    if stored is not None and {"report", "unchanged"} <= set(stored):
        report = CleaningReport(**dict(zip(fields, (int(v) for v in stored["report"]))))
        if bool(stored["unchanged"]):
            return CleanedMesh(mesh, report)
        if {"vertices", "faces"} <= set(stored):
            optional = {k: torch.from_numpy(stored[k]) if k in stored else None for k in ("uv", "normals")}
            return CleanedMesh(Mesh(torch.from_numpy(stored["vertices"]), torch.from_numpy(stored["faces"]),
                                    optional["uv"], optional["normals"], shading=mesh.shading), report)
    out = _clean(mesh)
    arrays = {"report": np.array([getattr(out.report, f) for f in fields], np.int64),
              "unchanged": np.array(out.mesh is mesh)}
    if out.mesh is not mesh:
        arrays.update(vertices=out.mesh.vertices.numpy(), faces=out.mesh.faces.numpy())
        arrays.update({k: getattr(out.mesh, k).numpy() for k in ("uv", "normals") if getattr(out.mesh, k) is not None})
    mesh_cache.store("clean", key, arrays)
    return out


@torch.no_grad()
def _clean(mesh: Mesh) -> CleanedMesh:
    import manifold3d

    report = CleaningReport(faces_before=mesh.num_faces)
    repeated, collapsed = mesh.repeated_faces(), mesh.collapsed_faces()
    report.repeated_faces, report.collapsed_faces = int(repeated.sum()), int(collapsed.sum())
    retriangulated = retriangulated_faces(mesh)
    report.retriangulated_faces = int(retriangulated.sum())
    kept, part, closed, consistent = mesh_parts(mesh, retriangulated)
    faces, faces_w = mesh.faces[kept], mesh.welded_faces()[kept]
    P = int(closed.shape[0])
    report.parts, report.closed = P, int(closed.sum())
    if not _changes(mesh, closed, retriangulated):
        report.faces_after = mesh.num_faces
        return CleanedMesh(mesh, report)
    welded_id = torch.zeros(mesh.vertices.shape[0], dtype=torch.int64)
    welded_id[mesh.faces.reshape(-1)] = mesh.welded_faces().reshape(-1)
    faces, faces_w = _wind_outward(mesh.vertices.detach(), faces, faces_w, part, closed, consistent, report)
    props = _vertex_properties(mesh)
    lo, hi = mesh.vertices.detach().amin(0), mesh.vertices.detach().amax(0)
    size = float((hi - lo).norm())
    solids, united = [], torch.zeros(P, dtype=torch.bool)
    for p in closed.nonzero()[:, 0].tolist():  # one solid per closed part (parts, not triangles)
        solid = _manifold(props, faces[part == p], welded_id, CONTACT_TOL * size)
        if solid is None:
            report.rejected += 1
            continue
        solids.append(solid)
        united[p] = True
    report.united = len(solids)
    U, UF = props[:0], torch.zeros(0, 3, dtype=torch.int64)
    if solids:
        # slivers of the exact booleans (where faces of two parts share a plane) removed, coplanar edges collapsed
        tolerance = WELD_TOL * size
        union = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add).simplify(tolerance).to_mesh64()
        X = np.array(union.vert_properties, dtype=np.float64)
        position = np.arange(X.shape[0])                  # the union's vertex ids by position (split properties)
        position[np.asarray(union.merge_from_vert, dtype=np.int64)] = np.asarray(union.merge_to_vert, dtype=np.int64)
        faces_u, report.needles = flip_needles(X[:, :3], np.array(union.tri_verts, dtype=np.int64), position,
                                               tolerance)
        U, UF = torch.from_numpy(X), torch.from_numpy(faces_u)
    as_given = ~united[part]                                                        # [len(kept)]
    # the faces kept as given: the open parts, with their repeats (a two-sided sheet modelled twice stays so)
    part_of = torch.full((mesh.num_faces,), -1, dtype=torch.int64)
    part_of[kept] = part
    first = mesh.first_copies()
    repeat_kept = repeated & ~collapsed & (part_of[first] >= 0) & ~united[part_of[first].clamp_min(0)]
    given = torch.cat([mesh.faces[repeat_kept], faces[as_given]])
    used, local = torch.unique(given, return_inverse=True)
    props_out = torch.cat([props[used], U]).float()
    faces_out = torch.cat([local.reshape(-1, 3), UF + used.shape[0]])
    vertices = props_out[:, :3].contiguous()
    k = 3
    normals = uv = None
    if mesh.shading == "smooth":
        normals = props_out[:, k:k + 3]
        normals = (normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)).contiguous()
        k += 3
    if mesh.uv is not None:
        uv = props_out[:, k:k + 2].contiguous()
    cleaned = Mesh(vertices, faces_out, uv, normals, shading=mesh.shading)
    report.faces_after = cleaned.num_faces
    return CleanedMesh(cleaned, report)


def flip_needles(X: np.ndarray, faces: np.ndarray, position: np.ndarray, tolerance: float,
                 passes: int = 8) -> tuple[np.ndarray, int]:
    """Faces [F, 3] without needles, and how many were removed. A needle (a, b, c) is a triangle whose corner b
    lies within `tolerance` of its longest edge a c (points X [V, 3], vertex ids by position [V]): exact booleans
    leave them along creases where faces of two parts nearly share a plane. Its normal is noise, so its edges would
    count as creases with a jump no image has. Flipping the long edge to b d (d: the third corner of the face
    across a c) replaces the needle and that face by (b, c, d) and (a, b, d), which cover the same surface, since
    b lies on a c; the shading attributes are those of the face across."""
    faces = faces.copy()
    removed = 0
    for _ in range(passes):
        tri = X[faces]
        e = np.stack([tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2], tri[:, 1] - tri[:, 0]], 1)  # opposite corner k
        length = np.linalg.norm(e, axis=-1)
        k = length.argmax(1)
        area2 = np.linalg.norm(np.cross(e[:, 0], e[:, 1]), axis=-1)
        needles = np.nonzero(area2 < tolerance * length.max(1))[0]                  # height 2A / L < tolerance
        if needles.size == 0:
            break
        # the face across each needle's long edge a c: the one holding the directed edge a -> c (by position)
        pos = position[faces]
        V = int(position.max()) + 1
        code = (pos * V + np.roll(pos, -1, 1)).reshape(-1)                # directed edge (corner i -> i + 1)
        order = np.argsort(code, kind="stable")
        rb = k[needles]                                                   # b = corner rb, long edge a c after it
        b, c, a = (faces[needles, (rb + i) % 3] for i in range(3))
        want = position[a] * V + position[c]
        at = np.maximum(np.searchsorted(code[order], want, side="right") - 1, 0)  # the last such face
        found = code[order][at] == want
        busy = set()
        for f, bf, slot, ok in zip(needles.tolist(), b, order[at].tolist(), found):
            g, i = divmod(slot, 3)                                        # face g holds the edge a -> c at corner i
            if not ok or f in busy or g in busy:
                continue
            a_g, c_g, d = faces[g, i], faces[g, (i + 1) % 3], faces[g, (i + 2) % 3]
            faces[f] = (bf, c_g, d)
            faces[g] = (a_g, bf, d)
            busy.update((f, g))
            removed += 1
    return faces, removed


def _normals(V: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """e1 x e2 [F, 3] (float64, not unit: |n| = 2 area) of faces [F, 3] of points V [V, 3]."""
    tri = V.double()[faces]
    return torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def _wind_outward(V: torch.Tensor, faces: torch.Tensor, faces_w: torch.Tensor, part: torch.Tensor,
                  closed: torch.Tensor, consistent: torch.Tensor, report: CleaningReport):
    """Closed parts re-wound consistently where needed (trimesh's winding repair, one part at a time) and
    turned outward (a negative signed volume flips every face of the part)."""
    import trimesh

    faces, faces_w = faces.clone(), faces_w.clone()
    for p in (closed & ~consistent).nonzero()[:, 0].tolist():
        idx = (part == p).nonzero()[:, 0]
        tm = trimesh.Trimesh(V.double().numpy(), faces_w[idx].numpy(), process=False)
        trimesh.repair.fix_winding(tm)
        new = torch.from_numpy(np.asarray(tm.faces, dtype=np.int64))
        flipped = (_normals(V, new) * _normals(V, faces_w[idx])).sum(-1) < 0
        report.rewound += 1
        faces_w[idx[flipped]] = faces_w[idx[flipped]][:, [0, 2, 1]]
        faces[idx[flipped]] = faces[idx[flipped]][:, [0, 2, 1]]
    vol = signed_volumes(V, faces_w, part, int(closed.shape[0]))
    inward = (closed & (vol < 0))[part]
    faces_w[inward] = faces_w[inward][:, [0, 2, 1]]
    faces[inward] = faces[inward][:, [0, 2, 1]]
    return faces, faces_w
