"""`ir.inspect_mesh` and `invrender inspect MESH`: what a model holds, and which of its edges carry boundary terms.

A user whose gradient looks wrong starts here. Edge sampling is exact on a surface whose every edge is a real
silhouette, crease or open boundary; a CAD assembly departs from that in countable ways, and this module counts
them on the mesh as given:

- parts (faces joined through shared edges after welding) and which are closed (every edge shared by exactly
  two of the part's faces);
- open boundary edges (one face) and non-manifold edges (more than two: parts meeting along an edge);
- repeated faces (the same three welded vertices as an earlier face: a double-sided shell) and faces collapsed
  by the welding;
- coplanar overlapping faces: faces of different parts on one plane whose triangles overlap in it
  (`coplanar_overlaps`);
- self-intersection segments, where the mesh passes through itself (render/boundary/intersections.py);
- what cleaning (scene/cleaning.py, the surface rigid objects are rendered with) changed, and what is left on
  the cleaned surface.

With `out`, it also writes `inspect.json` and `edges.png`: the cleaned mesh rendered from a camera, with the
segments the camera's boundary term samples drawn over it, coloured by kind (`EDGE_KINDS`); full where the
camera sees them, faint where something hides them (a hidden segment carries no jump, so no gradient).
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ..accel import make_accel
from ..imageio_utils import check_out_dir, save_figure, write_json
from ..render.boundary.edges import candidate_edges, third_vertex, view_vertices
from ..render.boundary.intersections import self_intersections
from ..render.world import World, build_world, project, trace
from ..scene.camera import Camera
from ..scene.checks import check_render_memory, read_json
from ..scene.cleaning import CleaningReport, clean_mesh, mesh_parts
from ..scene.light import DirectionalLight
from ..scene.material import Diffuse
from ..scene.mesh import WELD_TOL, Mesh, load_mesh
from ..scene.pose import Pose
from ..scene.scene import Object, Scene
from ..vecmath import dot, normalize

NORMAL_TOL = 1e-4  # unit normals equal (up to sign) within this, per component, lie on one plane's direction
MAX_PAIRS = 20_000_000  # coplanar face pairs tested in all; the rest are counted as untested
PAIR_CHUNK = 1 << 20  # face pairs tested at once
EDGE_KINDS = ("silhouette", "crease", "open boundary", "non-manifold", "intersection curve")
EDGE_COLOURS = ("#ffb000", "#35c8ff", "#ff40c0", "#ff3030", "#70ff40")
DEFAULT_VIEW = (0.45, 0.35, 0.82)  # direction from the mesh's centre to the default camera (y up, as in glTF)
DEFAULT_SIZE = 384  # pixels of the default camera's square image
HIDDEN_TOL = 1e-4  # relative depth by which a surface must lie in front of an edge point to hide it


# ---- coplanar overlapping faces ---------------------------------------------------------------------------------

@dataclass
class CoplanarOverlaps:
    """Faces of different parts lying on one plane whose triangles overlap in it (by more than the weld
    tolerance across every separating direction): `faces` such faces, on `planes` planes, in `pairs` overlapping
    face pairs. `untested_pairs`: candidate pairs beyond MAX_PAIRS, left untested (0: the counts are complete).
    `largest`: up to 10 planes with the most such faces, each {"normal" [3], "offset" (n . x on the plane, model
    units), "faces", "parts"}."""

    faces: int = 0
    planes: int = 0
    pairs: int = 0
    untested_pairs: int = 0
    largest: list[dict] = field(default_factory=list)


def _components(cells: torch.Tensor) -> torch.Tensor:
    """Labels [N] joining integer grid cells [N, D] that are equal or adjacent (Chebyshev distance 1),
    transitively: points within one cell width of each other, per coordinate, always share a label."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    D = cells.shape[1]
    lo = cells.amin(0)
    radix = cells.amax(0) - lo + 3                                             # room for the +-1 neighbours
    weights = torch.cumprod(torch.cat([torch.ones(1, dtype=torch.int64), radix[:-1]]), 0)
    code = ((cells - lo + 1) * weights).sum(-1)
    uniq, cell_of = torch.unique(code, return_inverse=True)                    # sorted occupied cells
    offsets = torch.cartesian_prod(*[torch.tensor([-1, 0, 1])] * D).reshape(-1, D)
    query = uniq[:, None] + (offsets * weights).sum(-1)[None]                  # [C, 3^D] neighbour codes
    at = torch.searchsorted(uniq, query).clamp_max(uniq.shape[0] - 1)
    hit = uniq[at] == query
    a = torch.arange(uniq.shape[0])[:, None].expand_as(at)[hit]
    C = uniq.shape[0]
    graph = coo_matrix((torch.ones(a.shape[0]).numpy(), (a.numpy(), at[hit].numpy())), shape=(C, C))
    return torch.from_numpy(connected_components(graph, directed=False)[1]).long()[cell_of]


def _gap_groups(key: torch.Tensor, value: torch.Tensor, gap: float) -> torch.Tensor:
    """Labels [N] splitting each group of equal `key` [N] where consecutive sorted `value`s [N] differ by more
    than `gap` (1D clustering: values within `gap` of a neighbour share a label)."""
    order = torch.argsort(value, stable=True)
    order = order[torch.argsort(key[order], stable=True)]                      # by key, then value
    k, v = key[order], value[order]
    start = torch.ones_like(k, dtype=torch.bool)
    start[1:] = (k[1:] != k[:-1]) | (v[1:] - v[:-1] > gap)
    label = torch.empty_like(k)
    label[order] = torch.cumsum(start.long(), 0) - 1
    return label


def _plane_groups(n: torch.Tensor, c: torch.Tensor, offset_gap: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Group faces by plane: unit normals n [F, 3] equal up to sign within NORMAL_TOL (per component, through
    grid cells and their neighbours, so no tolerance boundary splits a plane), then plane offsets s n . c
    (centroids c [F, 3]) within `offset_gap` of each other. Each face enters the normal grid twice, as n and -n;
    the two mirror-image components of one direction are named by the smaller label, and s = -1 for the faces
    whose -n lies in it, so every face of a plane shares the oriented normal s n. -> (group [F], s [F])."""
    cells = torch.floor(torch.cat([n, -n]) / NORMAL_TOL).long()
    comp = _components(cells)
    F = n.shape[0]
    plus, minus = comp[:F], comp[F:]
    s = torch.where(plus <= minus, 1.0, -1.0).to(n.dtype)
    direction = torch.minimum(plus, minus)
    return _gap_groups(direction, s * dot(n, c), offset_gap), s


def triangles_overlap_2d(A: torch.Tensor, B: torch.Tensor, eps: float) -> torch.Tensor:
    """bool [P]: triangles A [P, 3, 2] and B [P, 3, 2] overlap with positive area. Separating axis theorem: two
    convex polygons are disjoint iff their projections on some edge normal of either are; here they must overlap
    by more than `eps` on all six, so triangles touching along an edge or at a corner do not count."""
    tri = torch.cat([A, B], 1)                                                 # [P, 6, 2]
    e = torch.cat([A.roll(-1, 1) - A, B.roll(-1, 1) - B], 1)                   # the six edges
    axis = torch.stack([-e[..., 1], e[..., 0]], -1)
    norm = axis.norm(dim=-1, keepdim=True)
    axis = axis / norm.clamp_min(1e-300)
    proj = (axis[:, :, None, :] * tri[:, None, :, :]).sum(-1)                  # [P, 6 axes, 6 points]
    pa, pb = proj[..., :3], proj[..., 3:]
    depth = torch.minimum(pa.amax(-1), pb.amax(-1)) - torch.maximum(pa.amin(-1), pb.amin(-1))
    depth = torch.where(norm[..., 0] > 0, depth, torch.full_like(depth, math.inf))  # a zero-length edge: no axis
    return depth.amin(-1) > eps


def _plane_frames(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal in-plane axes u, v [G, 3] for unit normals n [G, 3]."""
    helper = torch.eye(3, dtype=n.dtype)[n.abs().argmin(-1)]                 # the axis least along n
    u = normalize(torch.linalg.cross(n, helper))
    return u, torch.linalg.cross(n, u)


def _pair_candidates(group: torch.Tensor, xmin: torch.Tensor, xmax: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Sweep and prune along the in-plane x axis, every plane at once: faces sorted by (group, xmin); face i of
    the sorted order pairs with the later faces of its group whose xmin <= its xmax. -> (order [N] of the faces,
    first partner [N] and partner count [N] in that order)."""
    span = float((xmax.amax() - xmin.amin()).abs()) * 2 + 1
    key = group.double() * span + (xmin - xmin.amin())                         # sorts by group, then xmin
    order = torch.argsort(key)
    key = key[order]
    end = torch.searchsorted(key, group[order].double() * span + (xmax[order] - xmin.amin()), right=True)
    first = torch.arange(key.shape[0]) + 1
    return order, first, (end - first).clamp_min(0)


@torch.no_grad()
def coplanar_overlaps(V: torch.Tensor, faces: torch.Tensor, part: torch.Tensor, tol: float) -> CoplanarOverlaps:
    """The coplanar overlapping faces of different parts among faces [F, 3] (vertices V [V, 3], part labels
    [F]), with plane tolerance `tol` (model units; the weld tolerance).

    Faces are grouped by plane (`_plane_groups`; offsets n . c are measured from the mesh's centre and compared
    within tol + NORMAL_TOL R, R the mesh's radius, since a normal's own error moves them by up to that), then
    each pair of faces of different parts in a group whose in-plane x extents meet (sweep and prune) is tested:
    each triangle's corners within tol + NORMAL_TOL |x - c| of the other's plane, and the two triangles, projected
    on the plane, overlapping (`triangles_overlap_2d`)."""
    X = V.detach().double()
    centre = (X.amin(0) + X.amax(0)) / 2
    tri = X[faces] - centre                                                    # [F, 3, 3]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = n.norm(dim=-1)
    proper = (area2 > (tol * tol)).nonzero()[:, 0]                             # faces with a plane
    if proper.shape[0] < 2:
        return CoplanarOverlaps()
    tri, part = tri[proper], part[proper]
    n = n[proper] / area2[proper, None]
    c = tri.mean(1)
    R = float(tri.norm(dim=-1).amax())
    group, s = _plane_groups(n, c, tol + NORMAL_TOL * R)
    # only planes holding faces of two or more parts can hold an overlap between parts
    G = int(group.max()) + 1
    pmin = torch.full((G,), torch.iinfo(torch.int64).max).scatter_reduce(0, group, part, "amin")
    pmax = torch.full((G,), -1, dtype=torch.int64).scatter_reduce(0, group, part, "amax")
    shared = (pmin[group] != pmax[group]).nonzero()[:, 0]
    out = CoplanarOverlaps()
    if shared.numel() < 2:
        return out
    tri, part, n, c, s, group = (t[shared] for t in (tri, part, n, c, s, group))
    # one in-plane frame per plane, from its first face's oriented normal
    rep = torch.full((G,), shared.shape[0], dtype=torch.int64).scatter_reduce(
        0, group, torch.arange(shared.shape[0]), "amin")
    plane_n = (s[:, None] * n)[rep.clamp_max(shared.shape[0] - 1)]             # [G, 3] (unused rows: garbage)
    u, v = _plane_frames(plane_n)
    flat = torch.stack([(tri * u[group, None]).sum(-1), (tri * v[group, None]).sum(-1)], -1)   # [F', 3, 2]
    xmin, xmax = flat[..., 0].amin(1), flat[..., 0].amax(1)
    ymin, ymax = flat[..., 1].amin(1), flat[..., 1].amax(1)
    order, first, count = _pair_candidates(group, xmin, xmax)
    found_i, found_j = [], []
    ends = torch.cumsum(count, 0)
    i0 = tested = 0
    while i0 < order.shape[0] and tested < MAX_PAIRS:                          # chunks of sorted faces
        i1 = int(torch.searchsorted(ends, tested + min(PAIR_CHUNK, MAX_PAIRS - tested), right=True))
        i1 = max(i1, i0 + 1)
        k = count[i0:i1]
        tested += int(k.sum())
        a = torch.repeat_interleave(torch.arange(i0, i1), k)                   # sorted positions of pairs
        b = first[a] + torch.arange(a.shape[0]) - torch.repeat_interleave(torch.cumsum(k, 0) - k, k)
        a, b = order[a], order[b]
        keep = (part[a] != part[b]) & (ymin[a] <= ymax[b]) & (ymin[b] <= ymax[a])
        a, b = a[keep], b[keep]
        keep = _on_plane(tri[a], n[b], c[b], tol) & _on_plane(tri[b], n[a], c[a], tol)
        a, b = a[keep], b[keep]
        keep = triangles_overlap_2d(flat[a], flat[b], tol)
        found_i.append(a[keep])
        found_j.append(b[keep])
        i0 = i1
    out.untested_pairs = int(count.sum()) - tested
    a, b = torch.cat(found_i), torch.cat(found_j)
    out.pairs = int(a.shape[0])
    if out.pairs == 0:
        return out
    involved = torch.unique(torch.cat([a, b]))
    out.faces = int(involved.shape[0])
    per_plane = torch.bincount(group[involved], minlength=G)
    out.planes = int((per_plane > 0).sum())
    parts_per_plane = torch.bincount(torch.unique(torch.stack([group[involved], part[involved]], -1), dim=0)[:, 0],
                                     minlength=G)
    for g in torch.argsort(per_plane, descending=True)[:min(10, out.planes)].tolist():   # 10 planes at most
        normal = plane_n[g]
        out.largest.append({"normal": [round(x, 6) for x in normal.tolist()],
                            "offset": float(dot(normal, c[rep[g]] + centre)), "faces": int(per_plane[g]),
                            "parts": int(parts_per_plane[g])})
    return out


def _on_plane(tri: torch.Tensor, n: torch.Tensor, c: torch.Tensor, tol: float) -> torch.Tensor:
    """bool [P]: every corner x of triangles tri [P, 3, 3] lies within tol + NORMAL_TOL |x - c| of the plane
    through c [P, 3] with unit normal n [P, 3]."""
    r = tri - c[:, None]
    return ((r * n[:, None]).sum(-1).abs() <= tol + NORMAL_TOL * r.norm(dim=-1)).all(-1)


# ---- the report -------------------------------------------------------------------------------------------------

@dataclass
class MeshReport:
    """What `inspect_mesh` found. Counts on the mesh as given: vertices, faces, parts (after welding and without
    repeated or collapsed faces), closed parts (and their faces; `miswound_parts`: closed parts whose winding is
    inconsistent), open boundary edges (one face), non-manifold edges (more than two faces), repeated and
    collapsed faces, coplanar overlapping faces of different parts, self-intersection segments. `cleaning`:
    what scene/cleaning.py changed; `cleaned_*`: what is left on the cleaned surface the renderer uses for rigid
    objects. `view` (with an output folder): the segments the camera's boundary term samples, per kind
    {"segments", "visible_segments", "visible_pixels"}, with the camera and pose used."""

    source: str
    vertices: int
    faces: int
    parts: int
    closed_parts: int
    closed_faces: int
    miswound_parts: int
    boundary_edges: int
    non_manifold_edges: int
    repeated_faces: int
    collapsed_faces: int
    coplanar: CoplanarOverlaps
    self_intersections: int
    cleaning: CleaningReport
    cleaned_boundary_edges: int
    cleaned_non_manifold_edges: int
    cleaned_coplanar: CoplanarOverlaps
    cleaned_self_intersections: int
    view: dict | None = None
    seconds: float = 0.0

    def to_json(self) -> dict:
        """The report as a JSON-ready dict (nested dataclasses as dicts)."""
        return asdict(self)

    def __str__(self) -> str:
        c, cc, r = self.coplanar, self.cleaned_coplanar, self.cleaning
        lines = [
            f"mesh {self.source}: {self.vertices:,} vertices, {self.faces:,} faces",
            f"  parts: {self.parts:,}, {self.closed_parts:,} closed ({self.closed_faces:,} faces"
            + (f", {self.miswound_parts:,} wound inconsistently" if self.miswound_parts else "")
            + f"), {self.parts - self.closed_parts:,} open",
            f"  edges: {self.boundary_edges:,} open boundary, {self.non_manifold_edges:,} non-manifold (> 2 faces)",
            f"  faces: {self.repeated_faces:,} repeated, {self.collapsed_faces:,} collapsed by welding",
            f"  coplanar overlapping faces of different parts: {_coplanar(c)}",
            f"  self-intersection segments: {self.self_intersections:,}",
            _cleaning(r),
            f"  left: {self.cleaned_boundary_edges:,} open boundary and {self.cleaned_non_manifold_edges:,} "
            f"non-manifold edges, coplanar overlaps {_coplanar(cc)}, {self.cleaned_self_intersections:,} "
            "self-intersection segments (sampled as intersection curves)",
        ]
        if self.view is not None:
            kinds = ", ".join(f"{k} {v['visible_segments']:,}/{v['segments']:,}" for k, v in self.view["kinds"].items())
            lines.append(f"view: edges carrying the camera's boundary term (visible/all): {kinds}")
        lines.append(f"({self.seconds:.1f} s)")
        return "\n".join(lines)


def _cleaning(r: CleaningReport) -> str:
    if r.closed < 2 and not (r.closed == 1 and r.repeated_faces):
        return (f"cleaning: nothing to change ({_count(r.closed, 'closed part')}; it unites two or more, or drops "
                "the repeated faces of one)")
    return (f"cleaning: {r.united:,} of {r.closed:,} closed parts united ({r.rejected:,} refused by manifold3d, "
            f"{r.rewound:,} re-wound), {r.needles:,} needles flipped; faces {r.faces_before:,} -> {r.faces_after:,}")


def _coplanar(c: CoplanarOverlaps) -> str:
    text = f"{c.faces:,} faces on {_count(c.planes, 'plane')} ({_count(c.pairs, 'pair')})"
    return text + (f", {c.untested_pairs:,} candidate pairs untested" if c.untested_pairs else "")


def _count(n: int, noun: str) -> str:
    return f"{n:,} {noun}" + ("" if n == 1 else "s")


def _edge_counts(mesh: Mesh) -> tuple[int, int]:
    """(open boundary edges, edges of more than two faces) of `mesh`'s welded edges."""
    _, adj = mesh.edges()
    return int((adj[:, 1] < 0).sum()), int((adj[:, 2] >= 0).sum()) if adj.shape[1] > 2 else 0


def _weld_tolerance(mesh: Mesh) -> float:
    V = mesh.vertices.detach()
    return WELD_TOL * float((V.amax(0) - V.amin(0)).norm())


def _self_intersection_count(mesh: Mesh) -> int:
    V = mesh.vertices.detach()
    return int(self_intersections(mesh, V, make_accel(V, mesh.faces, "auto")).faces.shape[0])


def _coplanar_of(mesh: Mesh) -> CoplanarOverlaps:
    kept, part, _, _ = mesh_parts(mesh)
    return coplanar_overlaps(mesh.vertices, mesh.faces[kept], part, _weld_tolerance(mesh))


@torch.no_grad()
def inspect_mesh(mesh: Mesh | str | Path, camera: Camera | None = None, pose: Pose | None = None,
                 out: str | Path | None = None, spp: int = 4) -> MeshReport:
    """Report what `mesh` (an ir.Mesh, or a mesh file to load) contains and what cleaning changes (see
    MeshReport). With `out` (a folder), also write `out/inspect.json` (the report) and `out/edges.png`: the
    cleaned mesh rendered with `spp` samples per pixel from `camera` (default: a 384x384 camera framing the
    mesh's bounding sphere from DEFAULT_VIEW) with the object at `pose` (object to world; default identity),
    lit by two sun lights from behind the camera, and the segments the camera's boundary term samples drawn over
    it by kind (`EDGE_KINDS`; faint where hidden). Both files are written atomically."""
    t0 = time.perf_counter()
    source = "Mesh"
    if isinstance(mesh, (str, Path)):
        source = str(mesh)
        mesh = load_mesh(mesh)
    elif not isinstance(mesh, Mesh):
        raise ValueError(f"mesh: expected an ir.Mesh or a mesh file path, got {type(mesh).__name__}")
    if mesh.vertices.requires_grad:  # cleaning (and so the picture) is for rigid meshes: inspect a detached copy
        mesh = Mesh(mesh.vertices.detach(), mesh.faces, mesh.uv, mesh.normals, shading=mesh.shading)
    if camera is not None and not isinstance(camera, Camera):
        raise ValueError(f"camera: expected an ir.Camera, got {type(camera).__name__}")
    if pose is not None and (not isinstance(pose, Pose) or pose.batch_size is not None):
        raise ValueError("pose: expected one ir.Pose (not a batch)")
    if out is not None:
        out = check_out_dir(out, "out")
    kept, part, closed, consistent = mesh_parts(mesh)
    boundary, non_manifold = _edge_counts(mesh)
    coplanar = coplanar_overlaps(mesh.vertices, mesh.faces[kept], part, _weld_tolerance(mesh))
    cleaned = clean_mesh(mesh)
    cleaned_boundary, cleaned_non_manifold = _edge_counts(cleaned.mesh)
    report = MeshReport(
        source=source, vertices=int(mesh.vertices.shape[0]), faces=mesh.num_faces, parts=int(closed.shape[0]),
        closed_parts=int(closed.sum()), closed_faces=int(closed[part].sum()),
        miswound_parts=int((closed & ~consistent).sum()), boundary_edges=boundary,
        non_manifold_edges=non_manifold, repeated_faces=int(mesh.repeated_faces().sum()),
        collapsed_faces=int(mesh.collapsed_faces().sum()), coplanar=coplanar,
        self_intersections=_self_intersection_count(mesh), cleaning=cleaned.report,
        cleaned_boundary_edges=cleaned_boundary, cleaned_non_manifold_edges=cleaned_non_manifold,
        cleaned_coplanar=coplanar if cleaned.mesh is mesh else _coplanar_of(cleaned.mesh),
        cleaned_self_intersections=_self_intersection_count(cleaned.mesh))
    if out is not None:
        report.view = edges_figure(mesh, out / "edges.png", camera, pose, spp)
    report.seconds = time.perf_counter() - t0
    if out is not None:
        write_json(out / "inspect.json", report.to_json())
    return report


# ---- the edges that carry boundary terms from a view ------------------------------------------------------------

def default_camera(mesh: Mesh, pose: Pose | None = None, size: int = DEFAULT_SIZE, fov_y_deg: float = 40.0
                   ) -> Camera:
    """A size x size camera looking at the centre of the (posed) mesh's bounding box from DEFAULT_VIEW, far
    enough for the bounding sphere about that centre to fill 90 % of the field of view."""
    X = mesh.vertices.detach()
    if pose is not None:
        X = pose.apply(X).detach()
    centre = (X.amin(0) + X.amax(0)) / 2
    radius = float((X - centre).norm(dim=-1).amax()) or 1.0
    distance = radius / math.sin(math.radians(0.9 * fov_y_deg / 2))
    eye = centre + distance * normalize(torch.tensor(DEFAULT_VIEW, dtype=X.dtype))
    return Camera.look_at(eye.tolist(), centre.tolist(), (0, 1, 0), fov_y_deg, size, size)


def _lights(camera: Camera) -> list[DirectionalLight]:
    """A key sun from behind the camera, above and left of it, and a weak fill from below right (directions in
    which the light travels; camera axes in world coordinates: rows of R, x right, y down, z forward)."""
    x, y, z = camera.R.detach().double()
    key = normalize(z + 0.5 * y + 0.3 * x)
    fill = normalize(z - 0.4 * y - 0.6 * x)
    return [DirectionalLight(key.float(), 3.0), DirectionalLight(fill.float(), 0.8)]


@dataclass
class ViewEdges:
    """The segments that the camera's boundary term samples in one view (render/boundary/primary_edges.py), in pieces:
    image points p0, p1 [N, 2] (pixels) of each piece, its segment's kind [N] (an index of EDGE_KINDS), its
    segment [N], and whether the camera sees the piece [N]; the number of segments of each kind [5]."""

    p0: torch.Tensor
    p1: torch.Tensor
    kind: torch.Tensor
    segment: torch.Tensor
    visible: torch.Tensor
    segments: torch.Tensor


def _segments(world: World, j: int, b: int, eye: torch.Tensor):
    """Object j's mesh edges that bound a discontinuity seen from `eye` in view b (creases included) and its
    self-intersection curves -> end points P0, P1 [E, 3], adjacent faces [E, K] (-1 pads), intersection curve [E]."""
    ow = world.objects[j]
    E, F, _ = candidate_edges(world, j, b, eye=eye, creases=True)
    V = view_vertices(world, j, b)
    cuts = self_intersections(ow.mesh, ow.vertices, ow.accel)
    Q0, Q1 = cuts.endpoints(V, ow.faces)
    implicit = torch.cat([torch.zeros(E.shape[0], dtype=torch.bool), torch.ones(Q0.shape[0], dtype=torch.bool)])
    pad = torch.full((cuts.faces.shape[0], F.shape[1] - 2), -1, dtype=torch.int64)
    return (torch.cat([V[E[:, 0]], Q0]), torch.cat([V[E[:, 1]], Q1]),
            torch.cat([F, torch.cat([cuts.faces, pad], 1)]), implicit)


def view_edges(world: World, j: int = 0, b: int = 0, piece_px: float = 4.0, max_pieces: int = 2_000_000
               ) -> ViewEdges:
    """The segments of object j in view b where its image can change abruptly (mesh edges and self-intersection
    curves; the camera's boundary term samples the silhouettes, open boundaries and non-manifold edges among
    them, the others move with the surfaces on both sides), each classified: an intersection curve; an
    open boundary (one face); non-manifold (more than two faces); a silhouette (its two faces lie on the same
    side of the plane through it and the eye, the fold test of render/boundary/edges.py); else a crease (flat shading's
    normal jump, smooth shading's seams and light terminators). Each segment is cut into pieces of about
    `piece_px` pixels (at most 64, fewer when there would be more than `max_pieces`), and a piece is visible when
    the camera ray to its midpoint meets nothing more than HIDDEN_TOL (relative) before it but the segment's
    own faces."""
    ow = world.objects[j]
    eye = world.centers[b].detach()
    P0, P1, F, implicit = (t.detach() for t in _segments(world, j, b, eye))
    V = view_vertices(world, j, b).detach()
    count = (F >= 0).sum(-1)
    tri = V[ow.faces[F[:, :2].clamp_min(0)]]                                   # [E, 2, 3, 3]
    m = torch.linalg.cross(P1 - P0, P0 - eye)
    side = [dot(m, third_vertex(tri[:, k], P0, P1) - P0) for k in range(2)]
    fold = side[0] * side[1] >= 0
    kind = torch.where(implicit, 4, torch.where(count == 1, 2, torch.where(count > 2, 3, torch.where(fold, 0, 1))))
    segments = torch.bincount(kind, minlength=len(EDGE_KINDS))
    bv = torch.full((P0.shape[0],), b, dtype=torch.int64)
    (q0, z0), (q1, z1) = project(world, bv, P0), project(world, bv, P1)
    near = 1e-3 * world.extent
    front = (z0 > near) & (z1 > near)                                          # drawn only wholly in front
    length = torch.where(front & torch.isfinite(q1 - q0).all(-1), (q1 - q0).norm(dim=-1), torch.zeros_like(z0))
    k = (length / piece_px).ceil().clamp(1, 64)
    if float(k.sum()) > max_pieces:
        k = (k * max_pieces / float(k.sum())).floor().clamp_min(1)
    k = torch.where(front, k, torch.zeros_like(k)).long()
    seg = torch.repeat_interleave(torch.arange(P0.shape[0]), k)
    i = torch.arange(seg.shape[0]) - torch.repeat_interleave(torch.cumsum(k, 0) - k, k)
    t0, t1 = i / k[seg], (i + 1) / k[seg]
    mid = P0[seg] + ((t0 + t1) / 2)[:, None] * (P1[seg] - P0[seg])
    d = mid - eye
    s_mid = d.norm(dim=-1)
    s_hit, obj, prim = trace(world, torch.full_like(seg, b), eye.expand_as(mid), d / s_mid[:, None])
    own = (obj == j) & (prim[:, None] == F[seg]).any(-1)
    visible = own | (s_hit >= s_mid * (1 - HIDDEN_TOL))
    # pieces drawn in the image plane: the projected segment is straight, so its image points interpolate
    p0 = q0[seg] + t0[:, None] * (q1[seg] - q0[seg])
    p1 = q0[seg] + t1[:, None] * (q1[seg] - q0[seg])
    return ViewEdges(p0, p1, kind[seg], seg, visible, segments)


def edges_figure(mesh: Mesh, path: str | Path, camera: Camera | None = None, pose: Pose | None = None,
                 spp: int = 4) -> dict:
    """Write `path` (PNG, atomically): the cleaned `mesh` at `pose` rendered from `camera` (defaults as in
    `inspect_mesh`), darkened, with the segments of `view_edges` drawn over it in EDGE_COLOURS (full where
    visible, faint where hidden) and a legend of their counts. -> the view's summary for MeshReport.view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from ..imageio_utils import linear_to_srgb
    from ..render.render import render

    camera = camera if camera is not None else default_camera(mesh, pose)
    scene = Scene([Object(mesh, Diffuse(0.6), pose)], _lights(camera), camera)
    check_render_memory(scene, spp)
    image = render(scene, spp=spp, seed=0)
    world = build_world(scene, scene.parameters())
    edges = view_edges(world)
    W, H = camera.width, camera.height
    scale = max(1.0, 768 / max(W, H))                                           # small images drawn larger
    fig = plt.figure(figsize=(W * scale / 100, H * scale / 100))
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(0.6 * linear_to_srgb(image).numpy(), extent=(0, W, H, 0), interpolation="nearest")
    kinds = {}
    for k, (name, colour) in enumerate(zip(EDGE_KINDS, EDGE_COLOURS)):
        here = edges.kind == k
        seen = torch.unique(edges.segment[here & edges.visible]).shape[0]
        pixels = float((edges.p1 - edges.p0)[here & edges.visible].norm(dim=-1).sum())
        kinds[name] = {"segments": int(edges.segments[k]), "visible_segments": int(seen),
                       "visible_pixels": round(pixels, 1)}
        for visible, width, alpha in ((False, 0.6, 0.3), (True, 1.2, 0.95)):
            sel = here & (edges.visible == visible)
            if bool(sel.any()):
                lines = torch.stack([edges.p0[sel], edges.p1[sel]], 1).numpy()
                ax.add_collection(LineCollection(lines, colors=colour, linewidths=width, alpha=alpha))
        ax.plot([], [], color=colour, label=f"{name}: {seen:,} seen of {int(edges.segments[k]):,}")
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.axis("off")
    ax.legend(loc="upper left", fontsize=7, facecolor="black", edgecolor="none", labelcolor="white",
              framealpha=0.6)
    save_figure(path, fig, dpi=100)
    return {"camera": camera.to_json(), "pose": (pose or Pose()).to_json(), "spp": spp, "image": Path(path).name,
            "kinds": kinds}


# ---- the command ------------------------------------------------------------------------------------------------

def add_inspect_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of `invrender inspect MESH [--out DIR] [--camera cam.json] [--pose pose.json] [--spp S]`."""
    parser.add_argument("mesh", help="mesh file (OBJ, PLY, STL, GLB/glTF)")
    parser.add_argument("--out", help="output folder for inspect.json and edges.png (default: print only)")
    parser.add_argument("--camera", help="camera JSON for edges.png (default: one framing the mesh)")
    parser.add_argument("--pose", help="object pose JSON {R, t} for edges.png (object to world; default identity)")
    parser.add_argument("--spp", type=int, default=4, help="samples per pixel of edges.png's render")
    return parser


def run_inspect(args: argparse.Namespace) -> int:
    """`invrender inspect`: print the report of args.mesh; with --out, write inspect.json and edges.png."""
    if args.spp < 1:
        raise ValueError(f"spp: expected a positive integer, got {args.spp}")
    camera = Camera.load(args.camera) if args.camera else None
    if isinstance(camera, list):
        raise ValueError(f"camera: expected one camera, the file {args.camera!r} holds {len(camera)}")
    pose = Pose.from_json(read_json(args.pose, "pose")) if args.pose else None
    report = inspect_mesh(args.mesh, camera, pose, args.out, args.spp)
    print(report)
    if args.out is not None:
        print(f"report: {Path(args.out) / 'inspect.json'}, {Path(args.out) / 'edges.png'}")
    return 0
