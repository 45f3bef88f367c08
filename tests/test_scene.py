"""The scene model: rotations, poses, cameras, meshes and loading, scene parameters, and ir.render's contract
(gradients reach the user's leaves, determinism, batching, AOVs)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

import invrender as ir
from invrender.scene.pose import (
    gibbs_to_matrix,
    hat,
    quaternion_to_matrix,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def need(rel: str) -> Path:
    p = DATA / rel
    if not p.is_file():
        pytest.skip(f"real test data {p} is absent (expected beside the project in ../shared/data)")
    return p


# ---- helpers: independent references ---------------------------------------------------------------------

def random_quaternions(n: int, seed: int, max_angle: float = math.pi) -> torch.Tensor:
    """Random unit quaternions (w, x, y, z) [n, 4], float64, w >= 0, rotation angle < max_angle."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(n, 3, generator=g, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, generator=g, dtype=torch.float64) * max_angle
    return torch.cat([torch.cos(angle / 2)[:, None], torch.sin(angle / 2)[:, None] * axis], -1)


def rodrigues_reference(axis: np.ndarray, angle: float) -> np.ndarray:
    """R such that R v = v cos a + (k x v) sin a + k (k.v)(1 - cos a), built column by column."""
    k = axis / np.linalg.norm(axis)
    cols = []
    for v in np.eye(3):
        cols.append(v * math.cos(angle) + np.cross(k, v) * math.sin(angle) + k * k.dot(v) * (1 - math.cos(angle)))
    return np.stack(cols, 1)


def twist_matrix(xi: torch.Tensor) -> torch.Tensor:
    """The se(3) matrix [[hat(w), v], [0, 0]] [..., 4, 4] of xi = (w, v)."""
    out = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype)
    out[..., :3, :3] = hat(xi[..., :3])
    out[..., :3, 3] = xi[..., 3:]
    return out


# ---- rotations ---------------------------------------------------------------------------------------------

def test_hat_is_cross_product():
    g = torch.Generator().manual_seed(0)
    w, v = torch.randn(10, 3, generator=g), torch.randn(10, 3, generator=g)
    assert torch.allclose((hat(w) @ v[..., None])[..., 0], torch.linalg.cross(w, v), atol=1e-6)


def test_parametrisations_agree_on_random_rotations():
    q = random_quaternions(64, seed=1, max_angle=math.radians(175))
    angle = 2 * torch.atan2(q[:, 1:].norm(dim=-1), q[:, 0])
    axis = q[:, 1:] / q[:, 1:].norm(dim=-1, keepdim=True)
    aa = axis * angle[:, None]
    gibbs = torch.tan(angle / 2)[:, None] * axis
    R_ref = torch.from_numpy(np.stack([rodrigues_reference(a.numpy(), float(t)) for a, t in zip(axis, angle)]))
    mats = {
        "quaternion": ir.Rotation.from_quaternion(q).matrix,
        "axis_angle": ir.Rotation.from_axis_angle(aa).matrix,
        "gibbs": ir.Rotation.from_gibbs(gibbs).matrix,
        "matrix": ir.Rotation.from_matrix(R_ref).matrix,
        "matrix_exp": torch.linalg.matrix_exp(hat(aa)),
    }
    for name, R in mats.items():
        assert R.shape == (64, 3, 3), name
        assert torch.allclose(R, R_ref, atol=1e-10), name
    # and they are rotations
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(R_ref.transpose(-1, -2) @ R_ref, eye.expand(64, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R_ref), torch.ones(64, dtype=torch.float64), atol=1e-12)


def test_quaternion_is_normalised_and_sign_invariant():
    q = random_quaternions(16, seed=2)
    R = quaternion_to_matrix(q)
    assert torch.allclose(quaternion_to_matrix(3.5 * q), R, atol=1e-12)
    assert torch.allclose(quaternion_to_matrix(-q), R, atol=1e-12)


def test_round_trips_from_matrix():
    q = random_quaternions(64, seed=3, max_angle=math.radians(170))
    angle = 2 * torch.atan2(q[:, 1:].norm(dim=-1), q[:, 0])
    axis = q[:, 1:] / q[:, 1:].norm(dim=-1, keepdim=True)
    rot = ir.Rotation.from_matrix(quaternion_to_matrix(q))
    assert torch.allclose(rot.as_quaternion(), q, atol=1e-9)
    assert torch.allclose(rot.as_axis_angle(), axis * angle[:, None], atol=1e-9)
    assert torch.allclose(rot.as_gibbs(), torch.tan(angle / 2)[:, None] * axis, atol=1e-8)
    # float32 round trip through each parametrisation
    for back in (ir.Rotation.from_quaternion(rot.as_quaternion().float()),
                 ir.Rotation.from_axis_angle(rot.as_axis_angle().float()),
                 ir.Rotation.from_gibbs(rot.as_gibbs().float())):
        assert back.matrix.dtype == torch.float32
        assert torch.allclose(back.matrix.double(), rot.matrix, atol=1e-5)


@settings(max_examples=60, deadline=None)
@given(w=st.lists(st.floats(-1.7, 1.7, allow_nan=False), min_size=3, max_size=3))
def test_so3_exp_log_inverse_hypothesis(w):
    w = torch.tensor(w, dtype=torch.float32)
    if float(w.norm()) > math.pi - 1e-2:
        w = w * ((math.pi - 1e-2) / float(w.norm()))
    R = so3_exp(w)
    assert torch.allclose(so3_log(R), w, atol=1e-5)
    assert torch.allclose(so3_exp(so3_log(R)), R, atol=1e-5)


def test_so3_exp_log_special_angles():
    # small angles keep their relative precision; near pi the axis survives
    for scale in (0.0, 1e-9, 1e-6, 1e-3, math.pi - 1e-3):
        w = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
        w = w / w.norm() * scale
        R = so3_exp(w)
        assert torch.allclose(R, torch.linalg.matrix_exp(hat(w)), atol=1e-12)
        assert torch.allclose(so3_log(R), w, atol=max(1e-12, 1e-6 * scale)), scale
    # exactly pi: the log is the axis times pi up to its sign
    w = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64) * math.pi
    back = so3_log(so3_exp(w))
    assert torch.allclose(back.norm(), torch.tensor(math.pi, dtype=torch.float64), atol=1e-6)
    assert torch.allclose(so3_exp(back), so3_exp(w), atol=1e-6)


def test_se3_exp_matches_matrix_exponential_and_log_inverts():
    g = torch.Generator().manual_seed(4)
    xi = torch.randn(32, 6, generator=g, dtype=torch.float64)
    xi[:, :3] *= 0.8
    xi[0, :3] = 0  # pure translation
    xi[1, :3] = 1e-6
    T = se3_exp(xi)
    assert torch.allclose(T, torch.linalg.matrix_exp(twist_matrix(xi)), atol=1e-9)
    assert torch.allclose(T[0, :3, 3], xi[0, 3:], atol=1e-12)
    assert torch.allclose(se3_log(T), xi, atol=1e-8)
    x32 = xi.float()
    assert torch.allclose(se3_log(se3_exp(x32)), x32, atol=2e-5)
    pose = ir.Pose.exp(x32[5])
    assert torch.allclose(pose.log(), x32[5], atol=1e-5)
    assert torch.allclose(pose.matrix, se3_exp(x32[5]), atol=1e-6)


def test_gradcheck_so3_exp_gibbs_quaternion():
    g = torch.Generator().manual_seed(5)
    for w in (torch.randn(4, 3, generator=g, dtype=torch.float64), torch.full((3,), 1e-5, dtype=torch.float64)):
        w.requires_grad_(True)
        assert torch.autograd.gradcheck(so3_exp, (w,), eps=1e-6, atol=1e-6)
        assert torch.autograd.gradcheck(gibbs_to_matrix, (w,), eps=1e-6, atol=1e-6)
    q = torch.randn(4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,), eps=1e-6, atol=1e-6)


def test_so3_exp_jacobian_at_zero_is_the_generators():
    J = torch.autograd.functional.jacobian(so3_exp, torch.zeros(3, dtype=torch.float64))  # [3, 3, 3]
    assert torch.isfinite(J).all()
    for i in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[i] = 1
        assert torch.allclose(J[..., i], hat(e), atol=1e-9)


@pytest.mark.parametrize("kind", ["axis_angle", "gibbs", "quaternion"])
def test_gradient_flows_through_rotation_matrix_to_param(kind):
    g = torch.Generator().manual_seed(6)
    p = torch.randn(4 if kind == "quaternion" else 3, generator=g, dtype=torch.float64) * 0.5
    p.requires_grad_(True)
    make = {"axis_angle": ir.Rotation.from_axis_angle, "gibbs": ir.Rotation.from_gibbs,
            "quaternion": ir.Rotation.from_quaternion}[kind]
    rot = make(p)
    assert rot.param is p
    weights = torch.randn(3, 3, generator=g, dtype=torch.float64)

    def f(x):
        return (make(x).matrix * weights).sum()

    f(p).backward()
    assert p.grad is not None
    fd = torch.zeros_like(p)
    for i in range(p.numel()):
        d = torch.zeros_like(p)
        d[i] = 1e-6
        fd[i] = (f(p.detach() + d) - f(p.detach() - d)) / 2e-6
    assert torch.allclose(p.grad, fd, atol=1e-6)


# ---- poses -------------------------------------------------------------------------------------------------

def random_pose(seed: int, dtype=torch.float64) -> ir.Pose:
    g = torch.Generator().manual_seed(seed)
    q = random_quaternions(1, seed)[0].to(dtype)
    return ir.Pose(ir.Rotation.from_quaternion(q), torch.randn(3, generator=g, dtype=dtype))


def test_pose_apply_compose_inverse():
    A, B = random_pose(10), random_pose(11)
    X = torch.randn(20, 3, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    assert torch.allclose(A.apply(X), X @ A.R.T + A.t, atol=1e-12)
    AB = A.compose(B)
    assert torch.allclose(AB.apply(X), A.apply(B.apply(X)), atol=1e-10)
    assert torch.allclose(AB.matrix, A.matrix @ B.matrix, atol=1e-10)
    inv = A.inverse()
    assert torch.allclose(inv.apply(A.apply(X)), X, atol=1e-10)
    assert torch.allclose(inv.matrix, torch.linalg.inv(A.matrix), atol=1e-10)
    ident = inv.compose(A)
    assert torch.allclose(ident.matrix, torch.eye(4, dtype=torch.float64), atol=1e-10)
    assert torch.allclose(A.matrix[3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))


def test_pose_defaults_and_batched_apply():
    p = ir.Pose()
    assert torch.equal(p.matrix, torch.eye(4)) and p.batch_size is None
    q = random_quaternions(4, 13).float()
    t = torch.randn(4, 3, generator=torch.Generator().manual_seed(13))
    P = ir.Pose(ir.Rotation.from_quaternion(q), t)
    assert P.batch_size == 4 and P.matrix.shape == (4, 4, 4)
    X = torch.randn(4, 7, 3, generator=torch.Generator().manual_seed(14))
    Y = P.apply(X)
    for b in range(4):
        single = ir.Pose(ir.Rotation.from_quaternion(q[b]), t[b])
        assert torch.allclose(Y[b], single.apply(X[b]), atol=1e-5)
    # a single rotation with batched translations broadcasts
    Pt = ir.Pose(translation=t)
    assert Pt.batch_size == 4 and Pt.matrix.shape == (4, 4, 4)
    assert torch.allclose(Pt.matrix[:, :3, 3], t)


def test_pose_retract_exponential_and_gibbs():
    P = random_pose(15)
    delta = torch.tensor([0.1, -0.2, 0.05, 0.3, -0.1, 0.2], dtype=torch.float64)
    dw, dt = delta[:3], delta[3:]
    Q = P.retract(delta)
    assert torch.allclose(Q.R, torch.linalg.matrix_exp(hat(dw)) @ P.R, atol=1e-10)
    assert torch.allclose(Q.t, P.t + dt, atol=1e-12)
    # Gibbs option: dw is tan(theta/2) axis, i.e. a rotation by 2 atan |dw| about dw
    G = P.retract(delta, gibbs=True)
    w_equiv = dw / dw.norm() * 2 * torch.atan(dw.norm())
    assert torch.allclose(G.R, torch.linalg.matrix_exp(hat(w_equiv)) @ P.R, atol=1e-10)
    assert torch.allclose(G.t, P.t + dt, atol=1e-12)
    assert not torch.allclose(G.R, Q.R, atol=1e-4)  # the two options really differ
    # zero step is the identity update; the original pose is untouched
    R0, t0 = P.R.clone(), P.t.clone()
    Z = P.retract(torch.zeros(6, dtype=torch.float64))
    assert torch.allclose(Z.matrix, P.matrix, atol=1e-12)
    assert torch.equal(P.R, R0) and torch.equal(P.t, t0)


def test_pose_retract_is_differentiable_in_delta():
    P = random_pose(16)
    delta = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    J = torch.autograd.functional.jacobian(lambda d: P.retract(d).matrix[:3, :].reshape(-1), delta)
    # dR/dw_i at zero = hat(e_i) R; dt/dv = I
    for i in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[i] = 1
        assert torch.allclose(J[:, i].reshape(3, 4)[:, :3], hat(e) @ P.R, atol=1e-8)
        assert torch.allclose(J[:, 3 + i].reshape(3, 4)[:, 3], e, atol=1e-12)


def test_pose_json_round_trip():
    P = random_pose(17, torch.float32)
    text = json.dumps(P.to_json())
    data = json.loads(text)
    assert set(data) == {"R", "t"} and np.asarray(data["R"]).shape == (3, 3) and len(data["t"]) == 3
    Q = ir.Pose.from_json(data)
    assert torch.allclose(Q.R.double(), P.R.double(), atol=1e-6)
    assert torch.allclose(Q.t.double(), P.t.double(), atol=1e-7)


# ---- cameras -----------------------------------------------------------------------------------------------

def test_look_at_opencv_conventions():
    cam = ir.Camera.look_at(eye=(0, 0, 4), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=40.0, width=64, height=48)
    assert float(cam.cx) == 32 and float(cam.cy) == 24
    uv, z = cam.project(torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]))
    assert torch.allclose(uv[0], torch.tensor([32.0, 24.0]), atol=1e-4) and abs(float(z[0]) - 4) < 1e-5
    u, v = uv[1]
    assert u > 32 and v < 24  # up-right in the world is up-right in the image
    assert uv[2, 0] > 32 and abs(float(uv[2, 1]) - 24) < 1e-4  # right only
    assert abs(float(uv[3, 0]) - 32) < 1e-4 and uv[3, 1] < 24  # up only
    # x right, y down, z forward in camera coordinates
    Xc = cam.world_to_camera(torch.tensor([[1.0, 1.0, 0.0]]))[0]
    assert Xc[0] > 0 and Xc[1] < 0 and Xc[2] > 0
    assert torch.allclose(cam.center, torch.tensor([0.0, 0.0, 4.0]), atol=1e-5)


def test_look_at_general_pose_and_fov():
    eye, target, up = torch.tensor([3.0, -2.0, 1.5]), torch.tensor([0.5, 0.2, -0.3]), torch.tensor([0.0, 0.0, 1.0])
    fov = 50.0
    cam = ir.Camera.look_at(eye=eye.tolist(), target=target.tolist(), up=up.tolist(), fov_y_deg=fov,
                            width=80, height=60)
    R = cam.R.double()
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-6)
    assert abs(float(torch.linalg.det(R)) - 1) < 1e-6
    assert torch.allclose(cam.center, eye, atol=1e-5)
    fwd = (target - eye) / (target - eye).norm()
    up_perp = up - (up @ fwd) * fwd
    up_perp = up_perp / up_perp.norm()
    right = torch.linalg.cross(fwd, up_perp)
    pts = torch.stack([target, target + 0.3 * right + 0.2 * up_perp, target + 0.3 * right, target + 0.2 * up_perp])
    uv, z = cam.project(pts)
    cx, cy = float(cam.cx), float(cam.cy)
    assert torch.allclose(uv[0], torch.tensor([cx, cy]), atol=1e-3)
    assert abs(float(z[0]) - float((target - eye).norm())) < 1e-4
    assert uv[1, 0] > cx and uv[1, 1] < cy
    assert uv[2, 0] > cx and abs(float(uv[2, 1]) - cy) < 1e-3
    assert abs(float(uv[3, 0]) - cx) < 1e-3 and uv[3, 1] < cy
    # a point fov/2 above the optical axis lands on the top edge of the image (v = 0)
    d = (target - eye).norm()
    top = target + up_perp * d * math.tan(math.radians(fov / 2))
    uv_top, _ = cam.project(top[None])
    assert abs(float(uv_top[0, 1])) < 1e-3 and abs(float(uv_top[0, 0]) - cx) < 1e-3


def test_project_unproject_round_trip():
    cam = ir.Camera.look_at(eye=(1.0, 2.0, 3.0), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=35.0,
                            width=40, height=30)
    g = torch.Generator().manual_seed(20)
    uv = torch.rand(50, 2, generator=g) * torch.tensor([40.0, 30.0])
    depth = 1 + 5 * torch.rand(50, generator=g)
    X = cam.unproject(uv, depth)
    uv2, z2 = cam.project(X)
    assert torch.allclose(uv2, uv, atol=1e-3) and torch.allclose(z2, depth, atol=1e-4)
    X2 = cam.unproject(*cam.project(X))
    assert torch.allclose(X2, X, atol=1e-4)
    # rays through the pixels pass through the unprojected points
    o, d = cam.rays(uv)
    assert torch.allclose(d.norm(dim=-1), torch.ones(50), atol=1e-5)
    s = ((X - o) * d).sum(-1, keepdim=True)
    assert torch.allclose(o + s * d, X, atol=1e-4)


def test_camera_explicit_intrinsics_K():
    cam = ir.Camera(100.0, 110.0, 30.5, 20.5, 64, 40)
    K = torch.tensor([[100.0, 0, 30.5], [0, 110.0, 20.5], [0, 0, 1]])
    assert torch.equal(cam.K, K)
    uv, z = cam.project(torch.tensor([[0.1, -0.2, 2.0]]))
    assert torch.allclose(uv[0], torch.tensor([100 * 0.05 + 30.5, 110 * -0.1 + 20.5])) and float(z[0]) == 2.0


def assert_same_camera(a: ir.Camera, b: ir.Camera):
    assert (a.width, a.height) == (b.width, b.height)
    for k in ("fx", "fy", "cx", "cy"):
        assert abs(float(getattr(a, k)) - float(getattr(b, k))) < 1e-5, k
    assert torch.allclose(a.extrinsics, b.extrinsics, atol=1e-6)


def test_camera_json_round_trip_and_load_list(tmp_path):
    c1 = ir.Camera.look_at(eye=(2, 1, 3), target=(0, 0, 0), fov_y_deg=45, width=32, height=24)
    c2 = ir.Camera(50.0, 52.0, 15.5, 12.0, 32, 24)
    for c in (c1, c2):
        assert_same_camera(ir.Camera.from_json(json.loads(json.dumps(c.to_json()))), c)
    assert not torch.allclose(c1.extrinsics, torch.eye(4))  # the round trip really carried extrinsics
    single = tmp_path / "cam.json"
    single.write_text(json.dumps(c1.to_json()))
    loaded = ir.Camera.load(single)
    assert isinstance(loaded, ir.Camera)
    assert_same_camera(loaded, c1)
    several = tmp_path / "cams.json"
    several.write_text(json.dumps([c1.to_json(), c2.to_json()]))
    cams = ir.Camera.load(str(several))
    assert isinstance(cams, list) and len(cams) == 2
    assert_same_camera(cams[0], c1)
    assert_same_camera(cams[1], c2)
    # extrinsics are optional in JSON: identity
    minimal = {"fx": 10, "fy": 10, "cx": 8, "cy": 8, "width": 16, "height": 16}
    assert torch.equal(ir.Camera.from_json(minimal).extrinsics, torch.eye(4))


# ---- meshes ------------------------------------------------------------------------------------------------

def box_mesh(extents=(1.0, 2.0, 3.0)) -> tuple[trimesh.Trimesh, ir.Mesh]:
    b = trimesh.creation.box(extents)
    return b, ir.Mesh(torch.tensor(b.vertices, dtype=torch.float32), torch.tensor(b.faces, dtype=torch.int64))


def test_mesh_edges_on_a_box():
    _, m = box_mesh()
    edges, adj = m.edges()
    assert edges.shape == (18, 2) and adj.shape == (18, 2)
    assert (edges[:, 0] < edges[:, 1]).all()
    f = m.faces
    expected = {tuple(sorted((int(a), int(b)))) for tri in f.tolist() for a, b in ((tri[0], tri[1]), (tri[1], tri[2]),
                                                                                 (tri[2], tri[0]))}
    assert {tuple(e) for e in edges.tolist()} == expected
    assert (adj >= 0).all() and (adj[:, 0] != adj[:, 1]).all()
    for (a, b), (f0, f1) in zip(edges.tolist(), adj.tolist()):
        assert a in f[f0].tolist() and b in f[f0].tolist()
        assert a in f[f1].tolist() and b in f[f1].tolist()
    assert m.edges() is m.edges()  # cached


def test_mesh_edges_weld_split_vertices_and_skip_repeated_faces():
    """A quad as files split it (each triangle its own corners, normals differing across the diagonal), plus
    the first triangle repeated with the opposite winding: one diagonal edge with both triangles, a seam."""
    V = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]])
    n = torch.tensor([[0.0, 0, 1]] * 3 + [[0.0, 0.6, 0.8]] * 3)
    m = ir.Mesh(V, torch.tensor([[0, 1, 2], [3, 4, 5], [2, 1, 0]]), normals=n)
    edges, adj = m.edges()
    table = {tuple(e): tuple(a) for e, a in zip(edges.tolist(), adj.tolist())}
    assert set(table) == {(0, 1), (1, 2), (0, 2), (2, 5), (0, 5)}            # welded to the first index
    assert sorted(table[(0, 2)]) == [0, 1]                                   # face 2 repeats face 0
    assert torch.equal(m.welded_faces()[1], torch.tensor([0, 2, 5]))
    seams = {tuple(e): bool(s) for e, s in zip(edges.tolist(), m.seams().tolist())}
    assert seams[(0, 2)] and not any(v for k, v in seams.items() if k != (0, 2))
    same = ir.Mesh(V, torch.tensor([[0, 1, 2], [3, 4, 5]]), normals=torch.tensor([[0.0, 0, 1]] * 6))
    assert not same.seams().any()                                            # split, but nothing jumps


def test_mesh_edges_weld_copies_a_few_ulps_apart():
    """A double-sided quad as the ISS model stores its panels: the back copy's corners a few float32 ulps off
    the front's (the exporter's transforms). Within WELD_TOL of the mesh's size they are one point, so the back
    copy repeats the front and its edges are not found a second time (they were: a silhouette counted twice)."""
    q = torch.tensor([[33.9935, -3.2029252, 1.5526435], [36.71904, -3.198595, 1.5528939],
                      [36.716324, -1.5248616, 2.1680603], [33.990784, -1.5291908, 2.16781]])
    back = q + torch.tensor([[0.0, 0, 0], [0, 0, 0], [0, 7e-7, 0], [0, 0, 1.9e-6]])
    m = ir.Mesh(torch.cat([q, back]), torch.tensor([[0, 1, 2], [0, 2, 3], [6, 5, 4], [7, 6, 4]]))
    edges, adj = m.edges()
    assert edges.shape[0] == 5 and (adj[:, 1] >= 0).sum() == 1                # one quad: 4 boundaries, a diagonal
    assert int(adj.max()) <= 1                                               # the back copy is left out
    apart = ir.Mesh(torch.cat([q, back + torch.tensor([0, 0, 1e-3])]), m.faces)  # a sheet 1 mm behind
    assert apart.edges()[0].shape[0] == 10


def test_mesh_edges_on_an_open_quad():
    m = ir.Mesh(torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]), torch.tensor([[0, 1, 2], [0, 2, 3]]))
    edges, adj = m.edges()
    table = {tuple(e): tuple(a) for e, a in zip(edges.tolist(), adj.tolist())}
    assert set(table) == {(0, 1), (1, 2), (0, 2), (2, 3), (0, 3)}
    assert sorted(table[(0, 2)]) == [0, 1]
    assert table[(0, 1)] == (0, -1) and table[(1, 2)] == (0, -1)
    assert table[(2, 3)] == (1, -1) and table[(0, 3)] == (1, -1)


def test_vertex_normals_of_an_icosphere_are_radial():
    s = trimesh.creation.icosphere(subdivisions=2, radius=2.5)
    m = ir.Mesh(torch.tensor(s.vertices, dtype=torch.float32), torch.tensor(s.faces))
    n = m.vertex_normals()
    radial = m.vertices / m.vertices.norm(dim=-1, keepdim=True)
    assert n.shape == m.vertices.shape
    assert torch.allclose(n.norm(dim=-1), torch.ones(len(n)), atol=1e-5)
    assert float((n * radial).sum(-1).min()) > 0.999
    # differentiable in the vertices it is given
    V = m.vertices.clone().requires_grad_(True)
    (m.vertex_normals(V) * torch.randn_like(V)).sum().backward()
    assert V.grad is not None and torch.isfinite(V.grad).all()


def test_mesh_keeps_the_vertex_tensor_and_shading_defaults():
    V = torch.rand(4, 3, requires_grad=True)
    m = ir.Mesh(V, [[0, 1, 2], [0, 2, 3]])
    assert m.vertices is V and m.faces.dtype == torch.int64 and m.shading == "flat" and m.normals is None
    m2 = ir.Mesh(V, torch.tensor([[0, 1, 2]], dtype=torch.int32), normals=torch.tensor([[0, 0, 1.0]] * 4))
    assert m2.shading == "smooth" and m2.faces.dtype == torch.int64


@pytest.mark.parametrize("ext", ["obj", "ply", "stl"])
def test_load_mesh_box_formats(tmp_path, ext):
    b = trimesh.creation.box((1.0, 2.0, 3.0))
    path = tmp_path / f"box.{ext}"
    b.export(path)
    m = ir.load_mesh(path)
    assert m.faces.dtype == torch.int64 and m.vertices.dtype == torch.float32
    assert m.faces.shape == (12, 3)
    if ext == "stl":  # STL is a triangle soup: compare the triangles
        got = m.vertices[m.faces].numpy()
        assert np.allclose(got, b.vertices[b.faces], atol=1e-6)
    else:
        assert np.allclose(m.vertices.numpy(), b.vertices, atol=1e-6)
        assert np.array_equal(m.faces.numpy(), b.faces)
    m2 = ir.load_mesh(str(path), scale=2.0)
    assert torch.allclose(m2.vertices, 2 * m.vertices)


OBJ_WITH_NORMALS = """\
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vn 0 0 2
vn 0 0 2
vn 0.6 0 0.8
vn 0 0 1
f 1//1 2//2 3//3
f 1//1 3//3 4//4
"""


def test_load_mesh_normal_modes(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text(OBJ_WITH_NORMALS)
    m = ir.load_mesh(path, normals="file")
    assert m.shading == "smooth" and m.normals is not None and m.normals.shape == (4, 3)
    assert torch.allclose(m.normals.norm(dim=-1), torch.ones(4), atol=1e-6)
    i = int(torch.argmin((m.vertices - torch.tensor([1.0, 1.0, 0.0])).norm(dim=-1)))
    assert torch.allclose(m.normals[i], torch.tensor([0.6, 0.0, 0.8]), atol=1e-5)
    s = ir.load_mesh(path, normals="smooth")
    assert s.shading == "smooth" and s.normals is None
    f = ir.load_mesh(path, normals="flat")
    assert f.shading == "flat" and f.normals is None
    # a file without normals: "file" falls back to face normals
    box = tmp_path / "box.ply"
    trimesh.creation.box().export(box)
    b = ir.load_mesh(box, normals="file")
    assert b.shading == "flat" and b.normals is None


def test_load_mesh_obj_with_latin1_comment(tmp_path):
    path = tmp_path / "tri.obj"
    path.write_bytes(b"# mod\xe8le caf\xe9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    m = ir.load_mesh(path)
    assert m.faces.tolist() == [[0, 1, 2]]
    assert torch.allclose(m.vertices, torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]))


def test_load_mesh_glb_flattens_node_transforms(tmp_path):
    box = trimesh.creation.box((1.0, 2.0, 3.0))
    T1 = trimesh.transformations.translation_matrix([5.0, 0.0, 0.0])
    T2 = trimesh.transformations.rotation_matrix(math.pi / 2, [0, 0, 1]) @ trimesh.transformations.translation_matrix(
        [0.0, 0.0, -3.0])
    scene = trimesh.Scene()
    scene.add_geometry(box, node_name="a", geom_name="box", transform=T1)
    scene.add_geometry(box, node_name="b", geom_name="box", transform=T2)
    path = tmp_path / "two.glb"
    scene.export(path)
    m = ir.load_mesh(path)
    assert m.vertices.shape[0] == 16 and m.faces.shape == (24, 3)
    expected = np.concatenate([trimesh.transform_points(box.vertices, T) for T in (T1, T2)])
    got = m.vertices.numpy()
    dist = np.linalg.norm(got[:, None] - expected[None], axis=-1)
    assert dist.min(1).max() < 1e-5 and dist.min(0).max() < 1e-5
    # the triangles of each node are the transformed box triangles (faces index the right vertices)
    ref = np.concatenate([trimesh.transform_points(box.vertices, T)[box.faces] for T in (T1, T2)])
    centroids = got[m.faces.numpy()].mean(1)
    ref_centroids = ref.mean(1)
    dist = np.linalg.norm(centroids[:, None] - ref_centroids[None], axis=-1)
    assert dist.min(1).max() < 1e-5 and dist.min(0).max() < 1e-5


def test_load_real_cubesat_glb():
    path = need("spacecraft/cubesat.glb")
    m = ir.load_mesh(path)
    assert m.faces.shape == (1312, 3)
    assert torch.isfinite(m.vertices).all()
    assert int(m.faces.min()) >= 0 and int(m.faces.max()) < m.vertices.shape[0]
    ref = trimesh.load(str(path))  # a scene: its bounds include the node transforms
    assert np.allclose(m.vertices.min(0).values.numpy(), ref.bounds[0], atol=1e-4)
    assert np.allclose(m.vertices.max(0).values.numpy(), ref.bounds[1], atol=1e-4)
    if m.normals is not None:
        assert m.shading == "smooth"
        assert torch.allclose(m.normals.norm(dim=-1), torch.ones(len(m.normals)), atol=1e-4)


def test_load_real_itokawa_scale():
    path = need("asteroids/itokawa_16.obj")
    km = ir.load_mesh(path)
    m = ir.load_mesh(path, scale=1000)
    assert km.faces.shape == (3072, 3) and torch.equal(km.faces, m.faces)
    assert torch.allclose(m.vertices, 1000 * km.vertices, rtol=1e-6, atol=1e-4)
    size = (km.vertices.max(0).values - km.vertices.min(0).values).max()
    assert 0.5 < float(size) < 0.6  # ~0.55 km long
    _, adj = km.edges()
    assert (adj >= 0).all()  # watertight: no boundary edges


def test_load_real_spot_uvs():
    path = need("objects/spot.obj")
    m = ir.load_mesh(path)
    assert m.faces.shape == (5856, 3)
    assert m.uv is not None and m.uv.shape == (m.vertices.shape[0], 2)
    assert torch.isfinite(m.uv).all() and float(m.uv.min()) > -0.5 and float(m.uv.max()) < 1.5
    assert float(m.uv.std()) > 0.05  # real coordinates, not a constant


# ---- scene parameters and rendering ------------------------------------------------------------------------

def quad_mesh(s: float = 1.0, flip: bool = False) -> ir.Mesh:
    v = torch.tensor([[-s, -s, 0.0], [s, -s, 0.0], [s, s, 0.0], [-s, s, 0.0]])
    f = torch.tensor([[0, 2, 1], [0, 3, 2]] if flip else [[0, 1, 2], [0, 2, 3]])
    return ir.Mesh(v, f)


def tiny_camera(eye=(0.0, 0.0, 3.0), size: int = 16) -> ir.Camera:
    return ir.Camera.look_at(eye=eye, target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=60.0, width=size, height=size)


def tiny_scene(translation=None, camera=None, albedo=(0.7, 0.5, 0.3), mesh=None) -> ir.Scene:
    t = torch.tensor([0.1, 0.0, 0.0]) if translation is None else translation
    obj = ir.Object(mesh or quad_mesh(), ir.Diffuse(albedo), ir.Pose(translation=t))
    return ir.Scene([obj], [ir.PointLight((0.5, 0.5, 3.0), 10.0)], camera or tiny_camera())


def test_scene_parameter_names_and_identity():
    V = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], requires_grad=True)
    t = torch.tensor([0.0, 0.0, 0.5], requires_grad=True)
    w = torch.tensor([0.0, 0.1, 0.0], requires_grad=True)
    albedo = torch.tensor([0.7, 0.5, 0.3], requires_grad=True)
    pos = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    inten = torch.tensor([5.0, 5.0, 5.0], requires_grad=True)
    fx = torch.tensor(20.0, requires_grad=True)
    mesh = ir.Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3]]))
    obj = ir.Object(mesh, ir.Diffuse(albedo), ir.Pose(ir.Rotation.from_axis_angle(w), t))
    cam = ir.Camera(fx, 20.0, 8.0, 8.0, 16, 16)
    sun = ir.DirectionalLight((0.0, 0.0, -1.0), 2.0)
    scene = ir.Scene([obj, ir.Object(quad_mesh())], [ir.PointLight(pos, inten), sun], cam)
    P = scene.parameters()
    for name in ("objects.0.pose.translation", "objects.0.pose.rotation", "objects.0.mesh.vertices",
                 "objects.0.material.albedo", "objects.1.pose.translation", "lights.0.position",
                 "lights.0.intensity", "lights.1.direction", "lights.1.irradiance", "camera.fx", "camera.fy",
                 "camera.cx", "camera.cy", "camera.extrinsics"):
        assert name in P, name
        assert isinstance(P[name], torch.Tensor), name
    assert P["objects.0.pose.translation"] is t
    assert P["objects.0.pose.rotation"] is w
    assert P["objects.0.mesh.vertices"] is V
    assert P["objects.0.material.albedo"] is albedo
    assert P["lights.0.position"] is pos
    assert P["lights.0.intensity"] is inten
    assert P["camera.fx"] is fx
    multi = ir.Scene([obj], [], [cam, tiny_camera()])
    Pm = multi.parameters()
    assert "cameras.0.fx" in Pm and "cameras.1.extrinsics" in Pm and "camera.fx" not in Pm
    assert Pm["cameras.0.fx"] is fx


def test_render_gradients_reach_the_leaves():
    t = torch.tensor([0.1, 0.0, 0.0], requires_grad=True)
    albedo = torch.tensor([0.7, 0.5, 0.3], requires_grad=True)
    scene = tiny_scene(translation=t, albedo=albedo)
    img = ir.render(scene, spp=2, seed=0)
    assert img.shape == (16, 16, 3) and img.dtype == torch.float32
    assert float(img.detach().max()) > 0 and torch.isfinite(img.detach()).all()
    img.sum().backward()
    assert t.grad is not None and t.grad.shape == (3,) and torch.isfinite(t.grad).all()
    assert float(t.grad[2]) > 0  # moving the lit quad towards the light and the camera brightens it
    # the image is linear in the albedo: d(sum of channel c)/d albedo_c = sum of channel c / albedo_c
    expected = img.detach().sum((0, 1)) / albedo.detach()
    assert albedo.grad is not None
    assert torch.allclose(albedo.grad, expected, rtol=1e-4)


def test_render_gradient_reaches_vertices_and_light():
    V = quad_mesh().vertices.clone().requires_grad_(True)
    pos = torch.tensor([0.5, 0.5, 3.0], requires_grad=True)
    obj = ir.Object(ir.Mesh(V, torch.tensor([[0, 1, 2], [0, 2, 3]])), ir.Diffuse(0.6))
    scene = ir.Scene([obj], [ir.PointLight(pos, 10.0)], tiny_camera())
    ir.render(scene, spp=2, seed=1).sum().backward()
    assert V.grad is not None and V.grad.shape == V.shape and float(V.grad.abs().sum()) > 0
    assert pos.grad is not None and float(pos.grad[2]) < 0  # lifting the light further away darkens the quad


def test_render_determinism():
    scene = tiny_scene()
    a = ir.render(scene, spp=2, seed=7)
    b = ir.render(scene, spp=2, seed=7)
    c = ir.render(scene, spp=2, seed=8)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert float((a - c).abs().max()) > 1e-3


def test_compiled_random_numbers_are_the_tensor_ones_to_the_bit():
    from invrender.render import sampling

    if sampling.uniform_scalar is None or not hasattr(sampling.uniform_scalar, "py_func"):
        pytest.skip("numba is not installed: only the tensor random numbers exist")
    spread = torch.randint(0, (1 << 31) - 1, (2000,), generator=torch.Generator().manual_seed(0))
    counters = torch.cat([torch.arange(2000), spread])
    for seed in (0, 1, 12345, 2**40 + 7):
        for dim in (0, 1, 5):
            expected = sampling.uniform(seed, counters, dim)
            got = torch.tensor([sampling.uniform_scalar(sampling.seed_key(seed), int(c), sampling.dim_key(dim))
                                for c in counters])
            assert torch.equal(got, expected), (seed, dim)


def test_pixel_samples_are_stratified_and_uniform():
    from invrender.render.sampling import pixel_samples

    spp, n_pix = 16, 4096
    u, v = pixel_samples(3, torch.arange(n_pix), spp)
    assert u.shape == v.shape == (n_pix, spp)
    u, v = u.reshape(-1), v.reshape(-1)
    assert float(u.min()) >= 0 and float(u.max()) < 1 and float(v.min()) >= 0 and float(v.max()) < 1
    for c in (u, v):   # uniform marginals over the pixels: each sixteenth of [0, 1) holds 1/16 of the samples
        counts = torch.bincount((c * spp).long(), minlength=spp).double() / c.numel()
        assert float((counts - 1 / spp).abs().max()) < 0.01
    # within each pixel, one sample in each of the spp column strips and in each of the spp row strips
    for c in (u, v):
        strips = (c.reshape(n_pix, spp) * spp).long().sort(-1).values
        assert torch.equal(strips, torch.arange(spp).expand(n_pix, spp))
    # an edge through a pixel: 16 stratified samples estimate its coverage within 1/8 in every pixel
    x = torch.linspace(0.03, 0.97, n_pix).repeat_interleave(spp)            # a vertical edge at u = x
    coverage = (u < x).reshape(n_pix, spp).double().mean(1)
    assert float((coverage - x.reshape(n_pix, spp)[:, 0]).abs().max()) <= 2 / spp + 1e-9


def test_scene_with_pose_replaces_one_object_and_leaves_the_scene():
    scene = tiny_scene()
    moved = scene.with_pose(0, ir.Pose(translation=torch.tensor([0.3, 0.0, 0.0])))
    assert moved is not scene and moved.objects[0].mesh is scene.objects[0].mesh
    assert moved.lights == scene.lights and moved.camera is scene.camera
    assert torch.equal(moved.objects[0].pose.translation, torch.tensor([0.3, 0.0, 0.0]))
    assert not torch.equal(scene.objects[0].pose.translation, moved.objects[0].pose.translation)


def test_batched_pose_matches_separate_renders():
    tb = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, -0.3, 0.5]])
    batched = ir.render(tiny_scene(translation=tb), spp=2, seed=3)
    assert batched.shape == (3, 16, 16, 3)
    for b in range(3):
        single = ir.render(tiny_scene(translation=tb[b].clone()), spp=2, seed=3)
        assert torch.allclose(batched[b], single, atol=1e-5), b
    assert not torch.allclose(batched[0], batched[1], atol=1e-3)


def test_multi_camera_render():
    cams = [tiny_camera(), tiny_camera(eye=(1.0, 0.0, 3.0))]
    out = ir.render(tiny_scene(camera=cams), spp=2, seed=3, aovs=("mask",))
    assert out.image.shape == (2, 16, 16, 3) and out["mask"].shape == (2, 16, 16, 1)
    for k, c in enumerate(cams):
        single = ir.render(tiny_scene(camera=c), spp=2, seed=3)
        assert torch.allclose(out.image[k], single, atol=1e-5), k


def test_aovs_shapes_and_sanity():
    scene = tiny_scene(translation=torch.tensor([0.0, 0.0, 0.0]))
    out = ir.render(scene, spp=2, seed=0, aovs=("depth", "mask", "normal", "albedo", "triangle_id"))
    assert set(out) == {"image", "depth", "mask", "normal", "albedo", "triangle_id"}
    shapes = {"image": 3, "depth": 1, "mask": 1, "normal": 3, "albedo": 3, "triangle_id": 1}
    for k, c in shapes.items():
        assert out[k].shape == (16, 16, c), k
    assert out["triangle_id"].dtype == torch.int64
    mask, depth, tid = out["mask"][..., 0], out["depth"][..., 0], out["triangle_id"][..., 0]
    assert float(mask.min()) >= 0 and float(mask.max()) <= 1
    # the quad [-1, 1]^2 at distance 3 spans |u - 8| < 8 / tan(30 deg) / 3 = 4.6 pixels
    inner = slice(5, 11)
    assert torch.equal(mask[inner, inner], torch.ones(6, 6))
    assert torch.allclose(depth[inner, inner], torch.full((6, 6), 3.0), atol=1e-4)
    n = out["normal"][inner, inner].reshape(-1, 3)
    assert torch.allclose(n, torch.tensor([0.0, 0.0, 1.0]).expand_as(n), atol=1e-4)  # faces the camera at +z
    a = out["albedo"][inner, inner].reshape(-1, 3)
    assert torch.allclose(a, torch.tensor([0.7, 0.5, 0.3]).expand_as(a), atol=1e-6)
    assert ((tid[inner, inner] == 0) | (tid[inner, inner] == 1)).all()
    # background: corners and a border ring
    for region in (mask[:2], mask[-2:], mask[:, :2], mask[:, -2:]):
        assert float(region.abs().max()) == 0
    for region in (tid[:2], tid[-2:], tid[:, :2], tid[:, -2:]):
        assert (region == -1).all()
    assert float(depth[:2].abs().max()) == 0
    assert float(out.image[:2].abs().max()) == 0  # no environment: black background
    assert torch.equal(out.image, ir.render(scene, spp=2, seed=0))  # AOVs do not change the image


def test_normal_aov_two_sided_faces_the_viewer():
    out = ir.render(tiny_scene(translation=torch.zeros(3), mesh=quad_mesh(flip=True)), spp=1, seed=0,
                    aovs=("normal",))
    n = out["normal"][6:10, 6:10].reshape(-1, 3)
    assert torch.allclose(n, torch.tensor([0.0, 0.0, 1.0]).expand_as(n), atol=1e-4)
    assert float(out.image[6:10, 6:10].min()) > 0  # the back side is lit too (two-sided by default)


def test_depth_aov_tilted_camera_distance_along_z():
    # camera looking along -z at a quad at z = -1 from (0, 0, 2): depth is the distance along the optical axis
    cam = ir.Camera.look_at(eye=(0.0, 0.0, 2.0), target=(0.0, 0.0, -1.0), fov_y_deg=60.0, width=16, height=16)
    out = ir.render(tiny_scene(translation=torch.tensor([0.0, 0.0, -1.0]), camera=cam, mesh=quad_mesh(3.0)),
                    spp=2, seed=0, aovs=("depth", "mask"))
    d = out["depth"][..., 0]
    assert torch.allclose(d[out["mask"][..., 0] == 1], torch.tensor(3.0), atol=1e-4)
    assert bool((out["mask"] == 1).all())  # the 6x6 quad fills the 60-degree view at distance 3


def test_depth_aov_alone_averages_only_the_samples_that_hit():
    """Asked for without "mask", depth still is the mean over hitting samples: partly covered pixels at the quad's
    edge read the quad's depth (3 m), not a blend with the background's 0."""
    quad = ir.Mesh(torch.tensor([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]]),
                   torch.tensor([[0, 1, 2], [0, 2, 3]]))
    cam = ir.Camera.look_at((0, 0, 3), (0, 0, 0), (0, 1, 0), 60.0, 16, 16)
    scene = ir.Scene([ir.Object(quad)], [ir.PointLight((0, 0, 3), 1.0)], cam)
    depth = ir.render(scene, spp=8, aovs=("depth",))["depth"][..., 0]
    coverage = ir.render(scene, spp=8, aovs=("mask",))["mask"][..., 0]
    partial = (coverage > 0) & (coverage < 1)
    assert bool(partial.any())
    assert torch.allclose(depth[partial], torch.full_like(depth[partial], 3.0), atol=1e-4)


@pytest.mark.parametrize("chunk_size", [1027, 1200], ids=["mid_pixel", "whole_pixels"])
def test_chunked_render_matches_one_chunk(chunk_size):
    """Chunks that cut a pixel's samples apart (1027 = 342 pixels of 3 samples and one more) or not: the same
    image and the same gradient as one chunk."""
    t = torch.tensor([0.1, 0.05, 0.0], requires_grad=True)
    scene = tiny_scene(translation=t, camera=tiny_camera(size=40))   # 4800 samples: 4-5 chunks
    one = ir.render(scene, spp=3, seed=2)
    (one * one).sum().backward()
    g_one, t.grad = t.grad.clone(), None
    chunked = ir.render(scene, spp=3, seed=2, chunk_size=chunk_size)
    (chunked * chunked).sum().backward()
    torch.testing.assert_close(chunked, one, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(t.grad, g_one, atol=1e-4, rtol=1e-4)
    with torch.no_grad():  # a pass that keeps no samples (the compiled loops draw only the rays)
        lean = ir.render(scene, spp=3, seed=2, chunk_size=chunk_size)
    torch.testing.assert_close(lean, one.detach(), atol=1e-6, rtol=1e-5)


def test_a_camera_assigned_after_construction_is_the_one_rendered():
    """scene.camera = ... replaces the view the renderer uses (scene.cameras follows), and is checked like the
    constructor's argument."""
    scene = ir.models.scenes.sphere_in_a_corner(16, 16)
    before = ir.render(scene, spp=2)
    scene.camera = ir.Camera.look_at(eye=(0.0, 5.0, 0.1), target=(0, 0, 0), up=(0, 0, -1), fov_y_deg=40.0,
                                     width=16, height=16)
    assert scene.cameras == [scene.camera]
    assert not torch.allclose(ir.render(scene, spp=2), before)
    with pytest.raises(ValueError, match="camera"):
        scene.camera = "a camera"
    with pytest.raises(ValueError, match="width and height"):
        scene.camera = [scene.camera, ir.Camera.look_at(eye=(0, 0, 3), target=(0, 0, 0), width=8, height=8)]
