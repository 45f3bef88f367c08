"""Shadow boundary term: the shadows cast by the silhouette edges of each point or directional light, with the
jump (the light's contribution at the receiver) evaluated exactly (see boundary.py for the estimator)."""

from __future__ import annotations

import copy

import torch

from ...vecmath import dot, normalize, ray_plane, triangle_normal
from ..integrators.direct import shade
from ..interaction import attached_motion, ray_triangle
from ..sampling import uniform
from ..world import World, camera_rays, occluded, project, project_jacobian, trace
from .edges import (
    DEPTH_TOL,
    EdgeSamples,
    candidate_edges,
    edge_on_faces,
    facing,
    own_face,
    spread_over_segments,
    third_vertex,
    trace_past,
    turned_normal,
    view_vertices,
)
from .intersections import self_intersections

STREAM_SHADOW = 0x5EED0002
STREAM_AREA_SHADOW = 0x5EED0005
AREA_SHADOW_POINTS = 8  # points of an area light whose hard shadows estimate its soft shadows' boundary term


def area_shadow_boundary(world: World, job, M: int, l_idx: int) -> list[EdgeSamples]:
    """Edge samples of the soft shadows of area light l_idx. Its next-event integral at x is an expectation over
    points y uniform on the light (area A),

        int_A f L_e cos(theta_y) / |y - x|^2 V(x, y) dA(y) = E_y[ A f L_e cos(theta_y) / |y - x|^2 V(x, y) ],

    and the light's points do not move with the scene's parameters, so the derivative of the image is the mean over
    AREA_SHADOW_POINTS stratified points y_i of the hard shadows' boundary terms of point lights at y_i, of
    intensity A L_e / AREA_SHADOW_POINTS emitted as cos(theta_y) into the light's front (the light's own mesh
    casts none of them)."""
    _, params, _ = world.lights[l_idx]
    K = AREA_SHADOW_POINTS
    sampler = world.area_sampler(l_idx)
    seed = job.seed ^ STREAM_AREA_SHADOW
    k = torch.arange(K)
    u0 = (k.to(torch.float32) + uniform(seed, k + (l_idx << 32), 0)) / K  # stratified over the light's faces
    y, n_y, p_A = sampler.sample(u0, uniform(seed, k + (l_idx << 32), 1), uniform(seed, k + (l_idx << 32), 2))
    out = []
    for i in range(K):
        point = ("point", {"position": y[i], "normal": n_y[i],
                           "intensity": params["radiance"].detach() / (p_A * K)}, None)
        lit = copy.copy(world)
        lit.lights = [*world.lights, point]
        out += shadow_boundary(lit, job, max(1, M // K), len(world.lights), skip=world.emitters[l_idx],
                               stream=(i + 1) << 40 | l_idx << 32)
    return out


def shadow_boundary(world: World, job, M: int, l_idx: int, skip: int | None = None, stream: int | None = None
                    ) -> list[EdgeSamples]:
    """Edge samples of the shadows cast by light l_idx's silhouette edges, in every view; object `skip` casts
    none; `stream`: the samples' counter offset (default l_idx << 32)."""
    kind, params, _ = world.lights[l_idx]
    out = []
    for b in range(world.B):
        if kind == "point":
            eye, direction = params["position"].detach(), None
        else:
            eye, direction = None, params["direction"].detach()
        segs = []
        for j in range(len(world.objects)):
            if j == skip:
                continue
            P0, P1, F, implicit, w, outward = silhouette_segments(world, j, b, eye, direction)
            if P0.shape[0]:
                segs.append((j, P0, P1, F, implicit, w, outward))
        # at least EDGE_DENSITY per pixel of the occluders' outline as the camera sees it
        seed = job.seed ^ STREAM_SHADOW
        for k, e, u, inv_pdf, counter in spread_over_segments(world, job, b, M, [(s[1], s[2]) for s in segs], seed,
                                                              l_idx << 32 if stream is None else stream):
            j, P0, P1, F, implicit, w, outward = segs[k]
            out += _shadow_samples(world, job, b, l_idx, j, P0[e], P1[e], F[e], implicit[e], outward[e], u[:, None],
                                   inv_pdf * w[e], counter, seed)
    return out


def silhouette_segments(world: World, j: int, b: int, eye, direction):
    """Segments of object j in view b that can cast shadow edges: its silhouette and boundary edges seen from
    the light, and the self-intersection curves whose two faces face the light differently. -> end points
    P0, P1 [E, 3] (world, differentiable), two of their faces [E, 2] and whether the lit side must be found by
    tracing both light paths [E]: intersection curves, and edges where more than two faces meet (their third
    vertices do not tell which side the shadow falls on), the weight [E] of their term (candidate_edges: 1/2
    where a face is seen edge-on from the light) and the normal [E, 3] of that face, turned to the side where the
    edge casts the shadow (edges.edge_on_faces; 0 where no face is edge-on)."""
    ow = world.objects[j]
    E, F, w = candidate_edges(world, j, b, eye=eye, direction=direction)
    V = view_vertices(world, j, b)
    cuts = self_intersections(ow.mesh, ow.vertices, ow.accel)
    Q0, Q1 = cuts.endpoints(V, ow.faces)
    with torch.no_grad():
        _, lit = facing(V.detach(), ow.faces, eye, direction)
        turn = lit[cuts.faces[:, 0]] != lit[cuts.faces[:, 1]]
        _, outward = edge_on_faces(V.detach()[ow.faces[F[:, :2].clamp_min(0)]], F[:, :2], V.detach()[E[:, 0]],
                                   V.detach()[E[:, 1]], eye, direction)
    n_cut = int(turn.sum())
    many = F[:, 2] >= 0 if F.shape[1] > 2 else torch.zeros(E.shape[0], dtype=torch.bool)
    implicit = torch.cat([many, torch.ones(n_cut, dtype=torch.bool)])
    return (torch.cat([V[E[:, 0]], Q0[turn]]), torch.cat([V[E[:, 1]], Q1[turn]]),
            torch.cat([F[:, :2], cuts.faces[turn]]), implicit, torch.cat([w, torch.ones(n_cut)]),
            torch.cat([outward, torch.zeros(n_cut, 3)]))


def off_edge_on(world: World, q: torch.Tensor, outward: torch.Tensor) -> torch.Tensor:
    """Where the light rays through occluder points q [N, 3] are traced from: q itself, or where a face of its
    edge is seen edge-on from the light (the rays lie in its plane and would graze its far edge), q moved off that
    plane by the closest distance float precision resolves, along `outward` [N, 3] (silhouette_segments): to the
    side where the edge casts the shadow."""
    return q + (4 * DEPTH_TOL * (world.extent + q.norm(dim=-1)))[:, None] * outward


def _shadow_samples(world, job, b, l_idx, j, P0, P1, F, implicit, outward, a, inv_pdf, counter, seed
                    ) -> list[EdgeSamples]:
    """Samples at q = P0 + a (P1 - P0) [N, 3] of occluder segments of object j (faces F [N, 2]; `outward`
    [N, 3]: the normals of faces seen edge-on from the light, off whose plane the light rays start, off_edge_on)."""
    kind, params, _ = world.lights[l_idx]
    n = P0.shape[0]
    bv = torch.full((n,), b, dtype=torch.int64)
    q = P0 + a * (P1 - P0)  # differentiable point on the occluder's edge
    with torch.no_grad():
        qd = q.detach()
        w = normalize(light_rays(kind, params, qd)[1].detach())
        eps = world.ray_eps
        q_ray = off_edge_on(world, qd, outward)
        s, obj, prim = trace(world, bv, q_ray + w * eps, w)
        # a ray that grazes into one of the edge's own faces (a concave edge) casts no shadow edge
        hit = (obj >= 0) & ~own_face(world, j, obj, prim, F[:, :2])
    if not bool(hit.any()):
        return []
    idx = hit.nonzero()[:, 0]
    out = []
    for r in range(len(world.objects)):
        ridx = idx[obj[idx] == r]
        if ridx.numel() == 0:
            continue
        tri = world.objects[r].triangles(bv[ridx], prim[ridx])  # receiver triangles, differentiable
        origin, dirn, s_q = light_rays(kind, params, q[ridx])
        # receiver point, differentiable in light, occluder and receiver
        y, sr, beyond = cast_onto(origin, dirn, tri, s_q)
        x, z = project(world, bv[ridx], y)
        with torch.no_grad():
            nr = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).detach()
            e3 = (P1[ridx] - P0[ridx]).detach()
            dd = dirn.detach()
            dy = cast_tangent(e3, nr, dd, sr.detach() if kind == "point" else torch.ones_like(sr))
            dx = project_jacobian(world, bv[ridx], y.detach(), dy)
            ok = beyond & (z.detach() > 0) & torch.isfinite(dx).all(-1) & _seen_by_camera(world, bv[ridx], y.detach(),
                                                                                  qd[ridx], r, prim[ridx])
        if not bool(ok.any()):
            continue
        sub = ok.nonzero()[:, 0]
        weight = inv_pdf[ridx][sub] * dx[sub].norm(dim=-1)
        n = turned_normal(dx[sub])
        bs = bv[ridx][sub]
        k = ridx[sub]
        faces = world.objects[j].faces
        V = view_vertices(world, j, b).detach()
        # the faces' third vertices: where the edge's faces lie (meaningless for an intersection curve)
        thirds = [third_vertex(V[faces[F[k, c].clamp_min(0)]], P0[k].detach(), P1[k].detach()) for c in range(2)]
        dL = _shadow_jump(world, bs, l_idx, r, prim[k], qd[k], q_ray[k], e3[sub], j, F[k], thirds, implicit[k],
                          tri[sub].detach(), x[sub].detach(), n, counter[k], seed)
        # the material form: the shadow edge moves over the receiver, whose attached points move too
        with torch.no_grad():
            _, w1, w2 = ray_triangle(origin[sub].detach(), dirn[sub].detach(), tri[sub].detach())
        motion = attached_motion(world, bs, torch.full_like(bs, r), prim[k], torch.stack([w1, w2], -1))
        out.append(EdgeSamples(bs, x[sub] - motion, n, dL * weight[:, None]))
    return out


def light_rays(kind: str, params: dict, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
    """The light rays origin + s dirn [N, 3] through occluder points q [N, 3], q at s = s_q: from a point light's
    position (s_q = 1) or from q along a directional light's direction (s_q = 0); differentiable."""
    if kind == "point":
        p = params["position"].expand(q.shape[0], 3)
        return p, q - p, 1.0
    return q, (params["direction"] / params["direction"].norm()).expand(q.shape[0], 3), 0.0


def cast_tangent(e: torch.Tensor, nr: torch.Tensor, dd: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """dy [N, 3]: where an occluder displacement e [N, 3] moves its cast along light rays dd [N, 3] (at parameter
    s [N] from the light's origin, 1 for a directional light) on receiver planes of normal nr [N, 3]."""
    denom = dot(nr, dd)[:, None]
    denom = torch.where(denom.abs() < 1e-30, torch.full_like(denom, 1e-30), denom)
    return s[:, None] * (e - dot(nr, e)[:, None] / denom * dd)


def cast_onto(origin: torch.Tensor, dirn: torch.Tensor, tri: torch.Tensor, s_q: float):
    """Where the light ray origin + s dirn [N, 3] through an occluder point (at s = s_q) meets the planes of
    receiver triangles tri [N, 3, 3]: the edge of the forward pass's shadows there (a receiver point's shadow ray
    starts at the point itself, direct.visible). -> (y [N, 3] differentiable, s [N], beyond [N] bool: the receiver
    lies past the occluder point along the light ray; where it does not, the occluder casts no shadow on it)."""
    s = ray_plane(origin, dirn, tri[:, 0], triangle_normal(tri))
    return origin + s[:, None] * dirn, s, s.detach() > s_q


@torch.no_grad()
def _shadow_jump(world: World, b, l_idx, r, prim_r, q, q_ray, edge, j, F, thirds, implicit, tri_r, x, n, counter,
                 seed) -> torch.Tensor:
    """L- - L+ [N, 3] across the shadow that the point q [N, 3] of an occluder edge (direction edge [N, 3], faces
    F [N, 2] of object j) casts on receiver triangles tri_r (object r), seen at image points x with normals n:
    +-(light l_idx's contribution at the receiver), or 0 where the lit side is shadowed by something else too.

    The lit side is the one away from the occluder. For a mesh edge, the third vertices of its faces, cast from
    the light onto the receiver plane, land on the shadowed side (the one cast farther from the edge decides: a
    face seen edge-on from the light casts onto the edge itself), and the lit side's light path is the one through
    q itself, the edge's own faces apart (a path beside q would pass outside another sheet a hair away, whose
    shadow hides this edge's). An intersection curve has no third vertex: there both light paths beside it are
    traced, DEPTH_TOL (extent + |q|) along `across` (perpendicular to the edge and to the light ray: as close as
    float precision allows, since parts cross near their own edges, a few millimetres from them on the ISS), and the
    side whose path alone is free is the lit one.
    """
    kind, params, _ = world.lights[l_idx]
    eps = world.ray_eps
    if kind == "point":
        w = q - params["position"].detach()
        dist_l = w.norm(dim=-1)
        w = w / dist_l[:, None]
    else:
        w = (params["direction"] / params["direction"].norm()).detach().expand_as(q)
        dist_l = None
    near = DEPTH_TOL * (world.extent + q.norm(dim=-1))  # [N] the closest to q that float precision resolves
    across = torch.linalg.cross(edge, w)
    across = normalize(across)
    nr = triangle_normal(tri_r)

    origin = params["position"].detach().expand_as(q) if kind == "point" else q
    ray = q - origin if kind == "point" else w
    s_y = ray_plane(origin, ray, tri_r[:, 0], nr)[:, None]
    y = origin + s_y * ray  # the shadow edge point on the receiver plane
    sigma = s_y if kind == "point" else torch.ones_like(s_y)

    def screen_side(p):
        """n . J_pi(y) dy, dy the displacement on the receiver plane of the shadow of q moved towards p [N, 3]:
        the side of the shadow edge on which p's shadow falls, taken where the edge is (casting p itself onto
        a plane the light grazes can throw it behind the camera, where the projection flips)."""
        e = p - q
        dy = sigma * (e - dot(nr, e)[:, None] / dot(nr, ray)[:, None] * ray)
        return (project_jacobian(world, b, y.to(n.dtype), dy.to(n.dtype)) * n).sum(-1)

    o, d = camera_rays(world, b, x)
    bits = torch.zeros(x.shape[0], len(world.lights), dtype=torch.bool)
    bits[:, l_idx] = True
    L_l, _, _ = shade(world, r, b, o, d, prim_r, counter, seed, vis=bits)

    def lit_path(q_out, to_light, s_r):
        """The light path through q_out is free from the light to the receiver: nothing before the light
        (to_light) and nothing before the receiver's plane at s_r along it (measured along that path: on a
        receiver the light grazes, an offset path meets the plane well before or after the shadow edge point)."""
        return to_light & (s_r >= ray_plane(q_out, w, tri_r[:, 0], nr) * (1 - 1e-3) - 4 * eps)

    def free_beside(sign):
        q_out = q_ray + sign * across * near[:, None]
        to_light = ~occluded(world, b, q_out, -w, None if dist_l is None else dist_l - 2 * eps)
        return lit_path(q_out, to_light, trace(world, b, q_out, w)[0])

    def free_through_q():
        s_l = trace_past(world, b, q_ray - near[:, None] * w, -w, j, F, near)[0]
        to_light = s_l >= (float("inf") if dist_l is None else dist_l - 2 * eps)
        return lit_path(q_ray, to_light, trace_past(world, b, q_ray + near[:, None] * w, w, j, F, near)[0] + near)

    # mesh edges: the shadowed side from the faces' cast third vertices; the lit path passes on the other side
    offsets = [screen_side(t) for t in thirds]
    second = (F[:, 1] >= 0) & (offsets[1].abs() > offsets[0].abs())
    shadow_side = torch.sign(torch.where(second, offsets[1], offsets[0]))  # +1: the shadow lies along +n
    lit_mesh = -shadow_side * free_through_q()
    # intersection curves: the side whose path alone is free
    side_plus = torch.sign(screen_side(q + across * (1e-3 * world.extent)))
    f_plus, f_minus = free_beside(1.0), free_beside(-1.0)
    lit_cut = torch.where(f_plus, side_plus, -side_plus) * (f_plus ^ f_minus)
    lit_side = torch.where(implicit, lit_cut, lit_mesh)  # +1: lit along +n
    return -L_l * lit_side[:, None]


def _seen_by_camera(world: World, b: torch.Tensor, y: torch.Tensor, q: torch.Tensor, r: int,
                    prim_r: torch.Tensor) -> torch.Tensor:
    """bool [N]: the camera's first hit along its ray towards y [N, 3] is y itself, on receiver r's triangle
    prim_r or within float precision of it (the shadow edge on the receiver is what the image shows there, not a
    surface in front of it, however close: the panels of CAD spacecraft are two sheets millimetres apart), and
    that ray does not pass through the occluding edge point q itself (to float precision): then the light sits
    on the camera ray through q (a flash), the shadow edge hides exactly behind the occluder's own silhouette,
    and the primary estimator counts the jump there."""
    C = world.centers[b].detach()
    d = y - C
    dist = d.norm(dim=-1)
    u = d / dist[:, None]
    s, obj, prim = trace(world, b, C, u)
    seen = ((obj == r) & (prim == prim_r)) | ((s - dist).abs() <= 1e-5 * dist)
    along = dot(q - C, u)
    miss = (q - C - along[:, None] * u).norm(dim=-1)  # distance of q from the camera ray
    return seen & ~((along > 0) & (along < dist) & (miss < 1e-6 * along))
