"""SO(3)/SE(3) against scipy and closed forms; TUM conversion; back-projection."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from gassidy_core.camera import Intrinsics
from gassidy_core.geometry import (
    apply_pose_update,
    backproject_depth,
    gaussian_covariances,
    hat,
    pose_c2w_from_tum,
    project_points,
    quat_normalize,
    quat_to_rotmat,
    rotmat_to_quat,
    se3_exp,
    se3_inverse,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
    tum_from_pose_c2w,
)

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-5, torch.float64: 1e-12}


@pytest.fixture
def rots() -> Rotation:
    return Rotation.random(64, random_state=0)


def _t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.as_tensor(x, dtype=dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_to_rotmat_matches_scipy_wxyz_order(rots: Rotation, dtype: torch.dtype) -> None:
    q_xyzw = rots.as_quat()
    q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], 1)
    R = quat_to_rotmat(_t(q_wxyz, dtype) * 3.0)  # unnormalised input is normalised first
    assert R.dtype == dtype
    np.testing.assert_allclose(R.numpy(), rots.as_matrix(), atol=TOL[dtype] * 10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotmat_to_quat_matches_scipy(rots: Rotation, dtype: torch.dtype) -> None:
    q = rotmat_to_quat(_t(rots.as_matrix(), dtype)).numpy()
    ref = rots.as_quat()
    ref = np.concatenate([ref[:, 3:], ref[:, :3]], 1)
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(q, ref, atol=TOL[dtype] * 10)


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotmat_to_quat_at_pi_and_identity(dtype: torch.dtype) -> None:
    # 180 degrees about x, y, z and a diagonal axis: w == 0, where naive formulas fail.
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]]) / np.array([[1], [1], [1], [math.sqrt(3)]])
    R = Rotation.from_rotvec(axes * math.pi).as_matrix()
    R = np.concatenate([R, np.eye(3)[None]], 0)
    q = rotmat_to_quat(_t(R, dtype))
    np.testing.assert_allclose(quat_to_rotmat(q).numpy(), R, atol=TOL[dtype] * 10)
    np.testing.assert_allclose(q[-1].numpy(), [1, 0, 0, 0], atol=TOL[dtype])


def test_quat_normalize_zero_is_finite() -> None:
    q = quat_normalize(torch.tensor([[0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]]))
    assert torch.isfinite(q).all()
    np.testing.assert_allclose(q[1].numpy(), [1, 0, 0, 0])


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_exp_log_match_scipy(rots: Rotation, dtype: torch.dtype) -> None:
    rotvec = rots.as_rotvec()
    R = so3_exp(_t(rotvec, dtype))
    np.testing.assert_allclose(R.numpy(), rots.as_matrix(), atol=TOL[dtype] * 10)
    phi = so3_log(_t(rots.as_matrix(), dtype))
    np.testing.assert_allclose(phi.numpy(), rotvec, atol=TOL[dtype] * 30)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.0999, 0.1001, 1.0, 2.3, math.pi - 1e-3, math.pi - 1e-6, math.pi])
def test_so3_log_exp_round_trip_across_regimes(dtype: torch.dtype, angle: float) -> None:
    axis = np.array([0.3, -0.5, 0.8])
    axis /= np.linalg.norm(axis)
    rotvec = axis * angle
    R_ref = Rotation.from_rotvec(rotvec).as_matrix()
    R = so3_exp(_t(rotvec, dtype))
    np.testing.assert_allclose(R.numpy(), R_ref, atol=TOL[dtype] * 10)
    phi = so3_log(_t(R_ref, dtype))
    # At exactly pi both signs of the axis are the same rotation: compare matrices there.
    np.testing.assert_allclose(so3_exp(phi).numpy(), R_ref, atol=TOL[dtype] * 30)
    if angle < math.pi - 1e-3:
        np.testing.assert_allclose(phi.numpy(), rotvec, atol=TOL[dtype] * 30)
    assert float(phi.norm()) <= math.pi + 1e-6


def test_so3_batched_shapes() -> None:
    phi = torch.randn(2, 5, 3, dtype=torch.float64)
    R = so3_exp(phi)
    assert R.shape == (2, 5, 3, 3)
    assert so3_log(R).shape == (2, 5, 3)
    assert rotmat_to_quat(R).shape == (2, 5, 4)
    assert quat_to_rotmat(rotmat_to_quat(R)).shape == (2, 5, 3, 3)


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_exp_gradient_finite_at_zero(dtype: torch.dtype) -> None:
    phi = torch.zeros(3, dtype=dtype, requires_grad=True)
    R = so3_exp(phi)
    R.sum().backward()
    assert torch.isfinite(phi.grad).all()
    # d exp(phi)/d phi at 0 is the generator hat(e_i): check against it.
    jac = torch.autograd.functional.jacobian(so3_exp, torch.zeros(3, dtype=torch.float64))
    for i in range(3):
        np.testing.assert_allclose(jac[..., i].numpy(), hat(torch.eye(3, dtype=torch.float64)[i]).numpy(), atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_se3_exp_gradient_at_zero_is_the_generator(dtype: torch.dtype) -> None:
    # Tracking differentiates se3_exp(xi) @ T at exactly xi = 0, every iteration.
    xi = torch.zeros(6, dtype=dtype, requires_grad=True)
    se3_exp(xi).sum().backward()
    assert torch.isfinite(xi.grad).all()
    jac = torch.autograd.functional.jacobian(se3_exp, torch.zeros(6, dtype=torch.float64))
    for i in range(6):
        G = torch.zeros(4, 4, dtype=torch.float64)
        if i < 3:
            G[i, 3] = 1.0
        else:
            G[:3, :3] = hat(torch.eye(3, dtype=torch.float64)[i - 3])
        np.testing.assert_allclose(jac[..., i].numpy(), G.numpy(), atol=1e-12)


def test_so3_log_gradient_finite_at_identity() -> None:
    R = torch.eye(3, dtype=torch.float64, requires_grad=True)
    so3_log(R).sum().backward()
    assert torch.isfinite(R.grad).all()


def test_gradcheck_so3_and_se3_exp() -> None:
    gen = torch.Generator().manual_seed(0)
    for scale in (1e-3, 0.05, 1.0, 2.5):  # both sides of the Taylor threshold
        phi = (torch.randn(4, 3, generator=gen, dtype=torch.float64) * scale).requires_grad_()
        assert torch.autograd.gradcheck(so3_exp, (phi,))
        xi = (torch.randn(4, 6, generator=gen, dtype=torch.float64) * scale).requires_grad_()
        assert torch.autograd.gradcheck(se3_exp, (xi,))
        assert torch.autograd.gradcheck(so3_log, (so3_exp(phi.detach()).requires_grad_(),))


@pytest.mark.parametrize("dtype", DTYPES)
def test_se3_exp_closed_forms(dtype: torch.dtype) -> None:
    # Pure translation: V = I.
    T = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.0, 0.0, 0.0], dtype=dtype))
    expected = np.eye(4)
    expected[:3, 3] = [0.1, -0.2, 0.3]
    np.testing.assert_allclose(T.numpy(), expected, atol=TOL[dtype])

    # Rotation a about z with rho = (r, 0, 0): the screw motion integrates a velocity r
    # along x while turning, giving t = r * (sin a, 1 - cos a, 0) / a.
    a, r = 0.7, 1.3
    T = se3_exp(torch.tensor([r, 0.0, 0.0, 0.0, 0.0, a], dtype=dtype)).numpy()
    c, s = math.cos(a), math.sin(a)
    np.testing.assert_allclose(T[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=TOL[dtype] * 10)
    np.testing.assert_allclose(T[:3, 3], [r * s / a, r * (1 - c) / a, 0.0], atol=TOL[dtype] * 10)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])

    # Pure rotation about z: translation stays zero.
    T = se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, a], dtype=dtype)).numpy()
    np.testing.assert_allclose(T[:3, 3], 0.0, atol=TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.05, 1.0, math.pi - 1e-4])
def test_se3_log_exp_round_trip(dtype: torch.dtype, angle: float) -> None:
    gen = torch.Generator().manual_seed(1)
    axis = torch.nn.functional.normalize(torch.randn(3, generator=gen, dtype=torch.float64), dim=0)
    xi = torch.cat([torch.randn(3, generator=gen, dtype=torch.float64), axis * angle]).to(dtype)
    T = se3_exp(xi)
    xi_back = se3_log(T)
    np.testing.assert_allclose(xi_back.numpy(), xi.numpy(), atol=TOL[dtype] * 100)
    np.testing.assert_allclose(se3_exp(xi_back).numpy(), T.numpy(), atol=TOL[dtype] * 100)


def test_se3_exp_log_at_exactly_pi() -> None:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # pi about x
    T[:3, 3] = torch.tensor([0.5, 1.0, -2.0])
    np.testing.assert_allclose(se3_exp(se3_log(T)).numpy(), T.numpy(), atol=1e-12)


def test_se3_inverse_and_left_update() -> None:
    gen = torch.Generator().manual_seed(2)
    T = se3_exp(torch.randn(5, 6, generator=gen, dtype=torch.float64))
    eye = torch.eye(4, dtype=torch.float64).expand(5, 4, 4)
    np.testing.assert_allclose((se3_inverse(T) @ T).numpy(), eye.numpy(), atol=1e-12)
    np.testing.assert_allclose(se3_inverse(T).numpy(), torch.linalg.inv(T).numpy(), atol=1e-12)

    xi = torch.randn(6, generator=gen, dtype=torch.float64) * 0.1
    T_new = apply_pose_update(T[0], xi)
    np.testing.assert_allclose(T_new.numpy(), (se3_exp(xi) @ T[0]).numpy())
    # Left update = motion in the camera frame: camera-frame points move by exp(xi).
    p_world = torch.randn(7, 3, generator=gen, dtype=torch.float64)
    np.testing.assert_allclose(
        transform_points(T_new, p_world).numpy(),
        transform_points(se3_exp(xi), transform_points(T[0], p_world)).numpy(),
        atol=1e-12,
    )
    np.testing.assert_allclose(apply_pose_update(T[0], torch.zeros(6)).numpy(), T[0].numpy(), atol=1e-15)


def test_tum_round_trip_and_order() -> None:
    rot = Rotation.from_rotvec([0.2, -0.4, 1.1])
    qx, qy, qz, qw = rot.as_quat()  # scipy is scalar-last, like TUM
    T = pose_c2w_from_tum(1.0, 2.0, 3.0, qx, qy, qz, qw)
    assert T.dtype == np.float64 and T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, :3], rot.as_matrix(), atol=1e-14)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    t, q = tum_from_pose_c2w(T)
    np.testing.assert_allclose(t, [1, 2, 3])
    np.testing.assert_allclose(q, np.array([qx, qy, qz, qw]) * np.sign(qw), atol=1e-14)
    # Unnormalised TUM quaternions (files are written with few digits) are normalised.
    np.testing.assert_allclose(pose_c2w_from_tum(0, 0, 0, 2 * qx, 2 * qy, 2 * qz, 2 * qw)[:3, :3], rot.as_matrix(), atol=1e-14)
    with pytest.raises(ValueError, match="invalid quaternion"):
        pose_c2w_from_tum(0, 0, 0, 0, 0, 0, 0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_backproject_then_project(dtype: torch.dtype) -> None:
    K = Intrinsics(fx=50.0, fy=45.0, cx=15.3, cy=9.7, width=32, height=24)
    gen = torch.Generator().manual_seed(3)
    depth = (torch.rand(24, 32, generator=gen, dtype=torch.float64) * 3 + 0.5).to(dtype)
    depth[0, 0] = 0.0
    depth[5, 7] = float("nan")
    depth[6, 7] = -1.0
    depth[7, 7] = float("inf")
    points, valid = backproject_depth(depth, K)
    assert points.shape == (24 * 32, 3) and valid.shape == (24 * 32,) and points.dtype == dtype
    assert torch.isfinite(points).all()
    assert int((~valid).sum()) == 4
    assert not valid[0] and not valid[5 * 32 + 7]
    uv, z = project_points(points[valid], K)
    vv, uu = torch.meshgrid(torch.arange(24, dtype=dtype), torch.arange(32, dtype=dtype), indexing="ij")
    expected = torch.stack([uu, vv], -1).reshape(-1, 2)[valid]
    np.testing.assert_allclose(uv.numpy(), expected.numpy(), atol=TOL[dtype] * 100)
    np.testing.assert_allclose(z.numpy(), depth.reshape(-1)[valid].numpy())
    # The principal point's pixel centre lies on the optical axis (pixel convention).
    K0 = Intrinsics(fx=10.0, fy=10.0, cx=2.0, cy=1.0, width=5, height=3)
    p0, _ = backproject_depth(np.ones((3, 5), dtype=np.float32), K0)
    np.testing.assert_allclose(p0[1 * 5 + 2].numpy(), [0.0, 0.0, 1.0])


def test_backproject_shape_mismatch() -> None:
    K = Intrinsics(fx=50.0, fy=45.0, cx=15.3, cy=9.7, width=32, height=24)
    with pytest.raises(ValueError, match="does not match"):
        backproject_depth(torch.ones(32, 24), K)


def test_gaussian_covariances_match_scipy_rotation_and_scales() -> None:
    """R diag(s^2) R^T built independently from scipy's rotation (x, y, z, w order)."""
    rng = np.random.default_rng(3)
    q_xyzw = rng.normal(size=(5, 4))
    log_s = rng.normal(scale=0.5, size=(5, 3))
    quats = torch.as_tensor(q_xyzw[:, [3, 0, 1, 2]] * 2.5)      # wxyz, not unit length
    want = np.stack([R @ np.diag(np.exp(2 * s)) @ R.T
                     for R, s in zip(Rotation.from_quat(q_xyzw).as_matrix(), log_s)])
    got = gaussian_covariances(quats, torch.as_tensor(log_s)).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_nearest_rigid_is_the_polar_factor_and_stops_drift():
    """Against scipy's polar decomposition; and the fix for products of poses drifting off
    SO(3): the constant-velocity recursion T_{k+1} = T_k inv(T_{k-1}) T_k with a transpose
    inverse blows a 1e-9 error up, with nearest_rigid after each step it stays at rounding."""
    import scipy.linalg

    from gassidy_core.geometry import nearest_rigid

    gen = torch.Generator().manual_seed(0)
    T = se3_exp(0.3 * torch.randn(6, generator=gen, dtype=torch.float64))
    noisy = T.clone()
    noisy[:3, :3] += 1e-3 * torch.randn(3, 3, generator=gen, dtype=torch.float64)
    fixed = nearest_rigid(noisy)
    polar, _ = scipy.linalg.polar(noisy[:3, :3].numpy())
    np.testing.assert_allclose(fixed[:3, :3].numpy(), polar, atol=1e-12)
    np.testing.assert_array_equal(fixed[:3, 3].numpy(), noisy[:3, 3].numpy())
    assert float(torch.linalg.det(fixed[:3, :3])) == pytest.approx(1.0, abs=1e-12)

    def run(project: bool) -> float:
        step = se3_exp(torch.tensor([0.01, 0.0, 0.005, 0.02, -0.01, 0.03], dtype=torch.float64))
        prev, cur = torch.eye(4, dtype=torch.float64), step.clone()
        cur[:3, :3] *= 1 + 1e-9            # a rounding-level error
        for _ in range(40):
            prev, cur = cur, cur @ se3_inverse(prev) @ cur
            if project:
                cur = nearest_rigid(cur)
        R = cur[:3, :3]
        return float((R @ R.T - torch.eye(3, dtype=torch.float64)).abs().max())

    assert not run(project=False) < 1e-3     # grown by orders of magnitude (or overflowed to NaN)
    assert run(project=True) < 1e-12
