"""The tracker's loss at one pose and its pose gradient: the fused CPU path against the
autograd path (render + component_losses + autograd)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_exp, se3_inverse, se3_pose_gradient
from gassidy_core.render import RenderSettings
from gassidy_core.render.cpu import available as cpu_available
from gassidy_core.slam.losses import apply_exposure
from gassidy_core.slam.pose_loss import AutogradPoseLoss, FusedPoseLoss, pose_loss
from gassidy_core.slam.tracking import make_tracking_frame

W, H = 96, 72


@pytest.mark.parametrize("scale", [0.0, 0.05, 0.6])
def test_se3_pose_gradient_matches_autograd_through_se3_exp(scale):
    g = torch.Generator().manual_seed(3)
    T_start = se3_exp(torch.randn(6, generator=g, dtype=torch.float64) * 0.5)
    xi0 = torch.randn(6, generator=g, dtype=torch.float64) * scale
    A = torch.randn(4, 4, generator=g, dtype=torch.float64)

    def loss(M):  # a smooth, non-linear function of the whole matrix
        return (A * M).sum() + (M[:3, :3] @ M[:3, 3]).pow(2).sum()

    xi = xi0.clone().requires_grad_(True)
    loss(se3_exp(xi) @ T_start).backward()
    T = (se3_exp(xi0) @ T_start).requires_grad_(True)
    loss(T).backward()
    got = se3_pose_gradient(T.grad, T.detach(), xi0)
    assert np.allclose(got, xi.grad.numpy(), rtol=1e-9, atol=1e-9), (got, xi.grad)


@pytest.mark.parametrize("scale", [0.0, 1e-5, 0.05, 0.6, 2.5])
def test_numpy_se3_exp_matches_the_matrix_exponential_of_the_twist(scale):
    from scipy.linalg import expm

    from gassidy_core.geometry import se3_exp_np

    xi = np.random.default_rng(4).normal(size=6) * scale
    twist = np.zeros((4, 4))
    twist[:3, :3] = [[0, -xi[5], xi[4]], [xi[5], 0, -xi[3]], [-xi[4], xi[3], 0]]
    twist[:3, 3] = xi[:3]
    assert np.allclose(se3_exp_np(xi), expm(twist), rtol=0, atol=1e-12)
    assert np.allclose(se3_exp_np(xi), se3_exp(torch.from_numpy(xi)).numpy(), rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def scene():
    """A map of the synthetic walking scene's first frame, viewed from its third frame:
    objects, depth holes and pixels the map leaves uncovered."""
    seq = generate_sequence("walking", n_frames=3, width=W, height=H, seed=2)
    f0, f2 = seq.frames[0], seq.frames[2]
    pts_T = se3_inverse(torch.as_tensor(f0.gt_pose_c2w))
    from gassidy_core.geometry import backproject_depth

    pts_cam, valid = backproject_depth(f0.depth_m, f0.intrinsics)
    pick = torch.arange(0, pts_cam.shape[0], 3)
    pick = pick[valid.reshape(-1)[pick]]
    c2w = se3_inverse(pts_T).float()
    pts = pts_cam[pick] @ c2w[:3, :3].T + c2w[:3, 3]
    colors = torch.as_tensor(f0.rgb, dtype=torch.float32).reshape(-1, 3)[pick] / 255
    gmap = GaussianMap.from_points(pts, colors, 0.02 * torch.ones(len(pick)), torch.zeros(len(pick), dtype=torch.int64), keyframe_id=0)
    depth = f2.depth_m.copy()
    depth[::7, ::5] = 0.0  # holes
    ids = np.zeros((H, W), np.int64)
    ids[10:40, 20:50] = 3
    ids[50:70, 60:90] = 5
    tf = make_tracking_frame(f2.rgb, depth, ids, [3, 5], f2.intrinsics, 0.9, 1.0)
    T = se3_inverse(torch.as_tensor(f2.gt_pose_c2w)).double()
    return gmap, tf, T


@pytest.mark.skipif(not cpu_available(), reason="the compiled CPU rasterizer could not be built here")
@pytest.mark.parametrize("exposure", [False, True])
def test_fused_loss_and_gradient_match_the_autograd_path(scene, exposure):
    gmap, tf, T = scene
    xi = np.array([0.01, -0.005, 0.008, 0.01, 0.004, -0.006])
    params = (gmap.means, gmap.quats, gmap.log_scales, gmap.colors, gmap.opacity_logits)
    expo = (0.08, -0.02)
    weights = np.array([1.0, 1.0, 0.0])
    results = []
    for cls in (FusedPoseLoss, AutogradPoseLoss):
        obj = cls(params, tf.rgb, tf.depth_m, tf.sets, tf.lam, tf.intrinsics, RenderSettings(backend="cpu"), exposure)
        losses = obj.evaluate(xi, T.numpy(), expo)
        results.append((losses, *obj.gradient(weights), obj.output))
    (l_f, gx_f, ge_f, out_f), (l_a, gx_a, ge_a, out_a) = results
    assert np.isfinite(l_f).all() and float(l_f[0]) > 0
    assert np.allclose(l_f, l_a, rtol=1e-5, atol=1e-7), (l_f, l_a)
    assert float(np.linalg.norm(gx_a)) > 0
    assert np.allclose(gx_f, gx_a, rtol=1e-3, atol=1e-5 * float(np.linalg.norm(gx_a))), (gx_f, gx_a)
    assert np.allclose(ge_f, ge_a, rtol=1e-3, atol=1e-6), (ge_f, ge_a)
    if not exposure:
        assert not ge_f.any()
    assert torch.equal(out_f.visible_counts, out_a.visible_counts)
    assert torch.allclose(out_f.depth, out_a.depth) and torch.allclose(out_f.color, out_a.color)


@pytest.mark.skipif(not cpu_available(), reason="the compiled CPU rasterizer could not be built here")
def test_an_evaluation_without_counts_is_the_same_and_its_output_still_counts(scene):
    """The coarse phase's iterations skip the per-Gaussian pixel counts; the losses and the
    gradient are those of a counting render, and the phase's output counts all the same."""
    gmap, tf, T = scene
    xi = np.array([0.004, 0.002, -0.003, -0.006, 0.003, 0.002])
    params = (gmap.means, gmap.quats, gmap.log_scales, gmap.colors, gmap.opacity_logits)
    weights = np.array([1.0, 0.0, 1.0])
    runs = []
    for counts in (True, False):
        obj = FusedPoseLoss(params, tf.rgb, tf.depth_m, tf.sets, tf.lam, tf.intrinsics, RenderSettings(backend="cpu"),
                            True)
        losses = obj.evaluate(xi, T.numpy(), (0.05, 0.01), counts=counts)
        skipped = obj._state[2].counts
        runs.append((losses, *obj.gradient(weights), obj.output, skipped))
    (l_c, gx_c, ge_c, out_c, _), (l_n, gx_n, ge_n, out_n, skipped) = runs
    assert not skipped.any() and out_c.visible_counts.sum() > 0   # the fast render counted nothing ...
    assert np.array_equal(l_c, l_n) and np.array_equal(gx_c, gx_n) and np.array_equal(ge_c, ge_n)
    assert torch.equal(out_c.visible_counts, out_n.visible_counts)   # ... its output does
    assert torch.equal(out_c.color, out_n.color) and torch.equal(out_c.depth, out_n.depth)


def test_pose_loss_picks_autograd_off_the_cpu_kernel(scene):
    gmap, tf, _ = scene
    params = (gmap.means, gmap.quats, gmap.log_scales, gmap.colors, gmap.opacity_logits)
    args = (tf.rgb, tf.depth_m, tf.sets, tf.lam, tf.intrinsics)
    assert isinstance(pose_loss(params, *args, RenderSettings(backend="reference"), True), AutogradPoseLoss)
    if cpu_available():
        assert isinstance(pose_loss(params, *args, RenderSettings(backend="cpu"), True), FusedPoseLoss)


def test_numpy_set_combination_matches_autograd_of_combine_set_sums():
    from gassidy_core.slam.losses import combine_set_sums, combine_set_sums_and_gradient

    # background, an object with depth, one without valid depth, an empty set
    sums = torch.tensor([[30.0, 12.0, 200.0, 250.0], [4.0, 3.0, 10.0, 40.0], [2.0, 0.0, 0.0, 9.0],
                         [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    weights = torch.tensor([1.0, 1.0, 0.5, 1.0], dtype=torch.float64)
    s = sums.clone().requires_grad_(True)
    ref = combine_set_sums(s, 0.88)
    (torch.nan_to_num(ref, nan=0.0) * weights).sum().backward()
    losses, grad = combine_set_sums_and_gradient(sums.numpy(), 0.88, weights.numpy())
    assert np.isnan(losses[3]) and torch.isnan(ref[3])
    assert np.allclose(losses[:3], ref.detach().numpy()[:3], rtol=1e-12)
    # The counts (columns 2, 3) are not differentiable quantities: only the error sums carry gradient.
    assert np.allclose(grad[:, :2], s.grad.numpy()[:, :2], rtol=1e-12, atol=0)
    assert not grad[:, 2:].any() and grad[0, 0] > 0


def test_apply_exposure_is_the_affine_model():
    """exp(a) * colour + b, the identity at a = b = 0, and its gradient on a."""
    c = torch.rand(4, 4, 3)
    assert apply_exposure(c, 0.0, 0.0) is c
    np.testing.assert_allclose(apply_exposure(c, math.log(1.5), -0.1).numpy(), (1.5 * c - 0.1).numpy(), rtol=1e-6)
    a = torch.tensor(0.2, requires_grad=True)
    apply_exposure(c, a, 0.0).sum().backward()
    assert float(a.grad) == pytest.approx(float((c * math.exp(0.2)).sum()), rel=1e-5)
