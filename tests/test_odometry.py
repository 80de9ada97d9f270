"""Dense RGB-D alignment (slam/odometry.py) on an analytic scene, and the tracker's exposure.

The scene is a textured plane, ray-cast in closed form at any pose, so the observed frame
is exact and the true motion is known; nothing here depends on the renderer.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.geometry import se3_exp, se3_inverse, se3_log
from gassidy_core.slam.losses import apply_exposure
from gassidy_core.slam.odometry import _pose_jacobian, align_rgbd

K = Intrinsics(160.0, 160.0, 79.5, 59.5, 160, 120)
NORMAL = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64)
NORMAL = NORMAL / NORMAL.norm()
OFFSET_M = 2.0


def _texture(P: torch.Tensor) -> torch.Tensor:
    x, y = P[..., 0], P[..., 1]
    c = 0.5 + 0.2 * torch.sin(9 * x) * torch.cos(7 * y) + 0.15 * torch.sin(23 * x + 5 * y)
    return torch.stack([c, 0.9 * c, 0.8 * c], dim=-1)


def plane_view(T_w2c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact colour [H, W, 3] and depth [H, W] of the plane n.X = d seen from T_w2c."""
    c2w = se3_inverse(T_w2c.to(torch.float64))
    vv, uu = torch.meshgrid(torch.arange(K.height, dtype=torch.float64), torch.arange(K.width, dtype=torch.float64),
                            indexing="ij")
    rays_c = torch.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, torch.ones_like(uu)], dim=-1)
    rays_w = rays_c @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    t = (OFFSET_M - origin @ NORMAL) / (rays_w @ NORMAL)   # ray z in the camera is 1, so t is depth
    return _texture(origin + t[..., None] * rays_w).float(), t.float()


def _angle_deg(T: torch.Tensor) -> float:
    return math.degrees(float(se3_log(T)[3:].norm()))


@pytest.mark.parametrize("xi", [
    [0.03, -0.02, 0.04, 0.02, -0.015, 0.01],      # 5.4 cm, 1.6 deg
    [-0.02, 0.01, -0.03, -0.03, 0.02, 0.03],      # 3.7 cm, 2.8 deg (fr1/rpy's per-frame rotation)
])
def test_alignment_recovers_the_true_motion_and_exposure(xi):
    T_true = se3_exp(torch.tensor(xi, dtype=torch.float64))
    ref_rgb, ref_depth = plane_view(torch.eye(4, dtype=torch.float64))
    obs_rgb, obs_depth = plane_view(T_true)
    obs_rgb = apply_exposure(obs_rgb, 0.1, 0.02)            # the camera brightened by 10 %
    res = align_rgbd(ref_rgb, ref_depth, torch.ones(K.height, K.width, dtype=torch.bool), obs_rgb, obs_depth, K,
                     levels=3, iters=15)
    assert res.ok
    err = se3_inverse(T_true) @ res.T
    assert float(err[:3, 3].norm()) < 5e-4, f"translation error {1e3 * float(err[:3, 3].norm()):.2f} mm"
    assert _angle_deg(err) < 0.01
    # Colour is clipped nowhere here, so the affine model is exact up to the pixels that
    # leave the view.
    assert res.exposure[0] == pytest.approx(0.1, abs=0.02)
    assert res.exposure[1] == pytest.approx(0.02, abs=0.01)


def test_alignment_ignores_pixels_outside_the_mask():
    """A patch of the reference painted wrong (a 'ghost' in the map) is masked out: the
    pose stays right; with the mask it is used and the robust weights must carry it."""
    T_true = se3_exp(torch.tensor([0.02, 0.0, 0.01, 0.0, 0.02, 0.0], dtype=torch.float64))
    ref_rgb, ref_depth = plane_view(torch.eye(4, dtype=torch.float64))
    obs_rgb, obs_depth = plane_view(T_true)
    ref_rgb = ref_rgb.clone()
    ref_depth = ref_depth.clone()
    ref_rgb[30:70, 40:90] = 1.0
    ref_depth[30:70, 40:90] = 0.8   # something 1.2 m in front of the wall that is not there
    mask = torch.ones(K.height, K.width, dtype=torch.bool)
    mask[30:70, 40:90] = False
    # 1.3 mm is what bilinear sampling of this texture allows with a third of the view gone
    for m, tol_mm in ((mask, 2.0), (torch.ones_like(mask), 10.0)):
        res = align_rgbd(ref_rgb, ref_depth, m, obs_rgb, obs_depth, K, levels=3, iters=15)
        assert res.ok
        err = se3_inverse(T_true) @ res.T
        assert 1e3 * float(err[:3, 3].norm()) < tol_mm


def test_too_few_pixels_keeps_the_start_pose():
    ref_rgb, ref_depth = plane_view(torch.eye(4, dtype=torch.float64))
    mask = torch.zeros(K.height, K.width, dtype=torch.bool)
    mask[:3, :3] = True
    T0 = se3_exp(torch.tensor([0.01, 0, 0, 0, 0, 0], dtype=torch.float64))
    res = align_rgbd(ref_rgb, ref_depth, mask, ref_rgb, ref_depth, K, T_init=T0, exposure=(0.3, 0.1))
    assert torch.equal(res.T, T0)
    assert res.exposure == (0.3, 0.1)


def test_pose_jacobian_matches_finite_differences():
    """d(u, v)/dxi and dz/dxi for the left update against central differences of the
    projection of exp(xi) @ Y."""
    gen = torch.Generator().manual_seed(3)
    Y = torch.rand(5, 3, generator=gen, dtype=torch.float64) + torch.tensor([-0.5, -0.5, 1.0], dtype=torch.float64)
    J_uv, J_z, _ = _pose_jacobian(Y, K.fx, K.fy)

    def project(xi):
        T = se3_exp(xi)
        P = Y @ T[:3, :3].T + T[:3, 3]
        return torch.stack([K.fx * P[:, 0] / P[:, 2], K.fy * P[:, 1] / P[:, 2], P[:, 2]], dim=-1)

    eps = 1e-6
    for k in range(6):
        d = torch.zeros(6, dtype=torch.float64)
        d[k] = eps
        num = (project(d) - project(-d)) / (2 * eps)
        np.testing.assert_allclose(J_uv[:, :, k].numpy(), num[:, :2].numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(J_z[:, k].numpy(), num[:, 2].numpy(), rtol=1e-5, atol=1e-8)


def test_apply_exposure_is_the_affine_model():
    c = torch.rand(4, 4, 3)
    assert apply_exposure(c, 0.0, 0.0) is c
    np.testing.assert_allclose(apply_exposure(c, math.log(1.5), -0.1).numpy(), (1.5 * c - 0.1).numpy(), rtol=1e-6)
    a = torch.tensor(0.2, requires_grad=True)
    apply_exposure(c, a, 0.0).sum().backward()
    assert float(a.grad) == pytest.approx(float((c * math.exp(0.2)).sum()), rel=1e-5)


def test_align_frame_with_two_references_at_their_own_poses():
    """The fine phase's Gauss-Newton solve: the frame against two references taken from
    different poses (and brightness), each with its own exposure unknowns."""
    from gassidy_core.slam.odometry import Reference, align_frame

    T_a = se3_exp(torch.tensor([0.01, 0.0, 0.0, 0.0, 0.01, 0.0], dtype=torch.float64))
    T_b = se3_exp(torch.tensor([-0.02, 0.01, 0.02, 0.01, 0.0, -0.01], dtype=torch.float64))
    T_obs = se3_exp(torch.tensor([0.0, -0.01, 0.03, 0.015, -0.01, 0.02], dtype=torch.float64))
    rgb_a, d_a = plane_view(T_a)
    rgb_b, d_b = plane_view(T_b)
    rgb_o, d_o = plane_view(T_obs)
    ones = torch.ones(K.height, K.width, dtype=torch.bool)
    refs = [Reference(apply_exposure(rgb_a, -0.1, 0.0), d_a, ones, T_a, 1.0, 0.9),
            Reference(rgb_b, d_b, ones, T_b, 0.5)]
    res = align_frame(refs, rgb_o, d_o, K, T_a, levels=3, iters=15)
    assert res.ok
    err = se3_inverse(T_obs) @ res.T_w2c
    assert 1e3 * float(err[:3, 3].norm()) < 0.5 and _angle_deg(err) < 0.01
    assert res.exposures[0][0] == pytest.approx(0.1, abs=0.02)   # obs = exp(0.1) * (exp(-0.1) * rgb)
    assert res.exposures[1][0] == pytest.approx(0.0, abs=0.02)
