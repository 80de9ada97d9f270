"""The last camera centre as a prior on the fine pose (gassidy_core/slam/centre_prior.py):
the loss's curvature against a closed form and against second differences of a rendered
loss, the fused pose against a numerical minimisation of the exact objective, and where on
a real render it pulls."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from gassidy_core.config import load_config
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_exp_np, se3_inverse
from gassidy_core.render import RenderSettings
from gassidy_core.slam.centre_prior import CURVATURE_STEP, fuse_centre_prior, loss_curvature
from gassidy_core.slam.mapping import Keyframe, Mapper
from gassidy_core.slam.tracking import Tracker, make_tracking_frame

W, H = 96, 72


@pytest.fixture(scope="module")
def fitted_frame():
    """A map fitted to one static synthetic frame at its ground-truth pose, and the frame."""
    f = generate_sequence("static", n_frames=1, width=W, height=H, seed=1).frames[0]
    cfg = load_config("synthetic", ["tracking.resolution_scale=1.0", "mapping.init_fill=false"])
    T_gt = se3_inverse(torch.as_tensor(f.gt_pose_c2w)).numpy()
    gmap = GaussianMap.empty()
    kf = Keyframe(0, 0, torch.as_tensor(f.rgb, dtype=torch.float32) / 255, torch.as_tensor(f.depth_m),
                  torch.zeros(H, W, dtype=torch.int64), torch.from_numpy(T_gt).float(), 0.9)
    Mapper(cfg.mapping, cfg.loss, f.intrinsics, RenderSettings()).initialize(gmap, kf)
    tf = make_tracking_frame(f.rgb, f.depth_m, np.zeros((H, W), np.int64), [], f.intrinsics, 0.9, 1.0)
    return cfg, gmap, tf, T_gt


class _SmoothLoss:
    """The pose-loss contract on a closed form: L(xi) = 0.5 (xi - a)^T Q (xi - a) + s sum cos(3 xi)."""

    def __init__(self, Q, a, s):
        self.Q, self.a, self.s = Q, a, s
        self.xi = None

    def evaluate(self, xi, T_start, expo, counts=True):
        self.xi = np.asarray(xi, float)
        d = self.xi - self.a
        return np.array([0.5 * d @ self.Q @ d + self.s * np.cos(3 * self.xi).sum()])

    def gradient(self, weights):
        return weights[0] * (self.Q @ (self.xi - self.a) - 3 * self.s * np.sin(3 * self.xi)), np.zeros(2)


def test_curvature_of_a_closed_form_loss():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 6))
    Q, a, s = A @ A.T + np.eye(6), rng.normal(size=6) * 0.01, 0.3
    Hc, level = loss_curvature(_SmoothLoss(Q, a, s), np.eye(4), np.array([2.0]), (0.0, 0.0))
    exact = 2.0 * (Q - 9 * s * np.eye(6))     # the Hessian at xi = 0, times the weight
    assert level == pytest.approx(2.0 * (0.5 * a @ Q @ a + 6 * s))
    # central differences: exact for the quadratic, O(step^2) for the cosines
    assert np.abs(Hc - exact).max() < 2.0 * 9 * s * (3 * CURVATURE_STEP.max()) ** 2


def test_curvature_of_the_rendered_loss_agrees_with_its_second_differences(fitted_frame):
    """On a render the L1 terms have kinks within a step, so the gradient's differences
    (a uniform average of the curvature over the step) and the loss's (a triangle-weighted
    one) differ; they agree within a factor of two on every diagonal entry, and both say
    the frame fixes its translation (a sign or axis mix-up would not)."""
    cfg, gmap, tf, T_gt = fitted_frame
    _, objective = Tracker(cfg.tracking, RenderSettings())._objective(gmap, T_gt, tf)
    Hc, level = loss_curvature(objective, T_gt, np.ones(1), (0.0, 0.0))

    def loss(xi):
        return float(objective.evaluate(np.asarray(xi, float), T_gt, (0.0, 0.0), counts=False)[0])

    assert level == pytest.approx(loss(np.zeros(6)))
    E = np.diag(CURVATURE_STEP)
    ref = np.array([(loss(E[i]) - 2 * level + loss(-E[i])) / CURVATURE_STEP[i] ** 2 for i in range(6)])
    ratio = np.diag(Hc) / ref
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    assert np.all(np.linalg.eigvalsh(Hc[:3, :3]) > 0)


def _exact_objective(xi, T, H, k, centre_prev):
    Tn = se3_exp_np(xi) @ T
    centre = -Tn[:3, :3].T @ Tn[:3, 3]
    return 0.5 * xi @ H @ xi + 0.5 * k * np.sum((centre - centre_prev) ** 2)


def test_fused_pose_is_the_minimum_of_the_exact_objective():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    Hm = A @ A.T * 1e-2 + np.diag([1e-3, 5e-2, 5e-2, 1.0, 1.0, 1.0])  # loose along x
    T = se3_exp_np(np.array([0.3, -0.1, 0.2, 0.2, -0.4, 0.1]))
    centre = -T[:3, :3].T @ T[:3, 3]
    centre_prev = centre + np.array([0.012, -0.004, 0.007])
    level, weight = 0.04, 2.0
    step = fuse_centre_prior(T, Hm, level, centre_prev, weight)
    k = weight * level
    ref = minimize(_exact_objective, np.zeros(6), args=(T, Hm, k, centre_prev), method="BFGS",
                   options={"gtol": 1e-14}).x
    assert np.abs(step.xi - ref).max() < 2e-4, (step.xi, ref)
    new_centre = -step.T_w2c[:3, :3].T @ step.T_w2c[:3, 3]
    # moved towards the last centre, most along the loose direction
    assert np.linalg.norm(new_centre - centre_prev) < np.linalg.norm(centre - centre_prev)
    assert step.level == level


def test_no_weight_keeps_the_pose_and_a_huge_one_takes_the_last_centre():
    T = se3_exp_np(np.array([0.1, 0.2, -0.1, 0.05, 0.1, -0.2]))
    centre_prev = -T[:3, :3].T @ T[:3, 3] + np.array([0.01, 0.0, -0.01])
    Hm = np.diag([1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0])
    assert np.allclose(fuse_centre_prior(T, Hm, 0.05, centre_prev, 0.0).T_w2c, T)
    far = fuse_centre_prior(T, Hm, 0.05, centre_prev, 1e9).T_w2c
    assert np.allclose(-far[:3, :3].T @ far[:3, 3], centre_prev, atol=1e-5)
    # a curvature that bends down is clipped: the prior alone decides along it
    bent = fuse_centre_prior(T, np.diag([-1.0, 1e-3, 1e-3, 1.0, 1.0, 1.0]), 0.05, centre_prev, 1e3)
    assert np.all(np.isfinite(bent.T_w2c)) and np.linalg.eigvalsh(bent.curvature).min() >= -1e-12


def test_the_prior_pulls_least_where_the_frame_pins_the_centre(fitted_frame):
    """The synthetic frame tracked at its true pose and the last centre 1.5 cm away (a true
    step): the fused pose gives back less of a step along the direction the frame pins best
    (the rotation-marginal curvature's largest eigenvector) than along the loosest."""
    cfg, gmap, tf, T_gt = fitted_frame
    _, objective = Tracker(cfg.tracking, RenderSettings())._objective(gmap, T_gt, tf)
    Hc, level = loss_curvature(objective, T_gt, np.ones(1), (0.0, 0.0))
    marginal = Hc[:3, :3] - Hc[:3, 3:] @ np.linalg.solve(Hc[3:, 3:], Hc[3:, :3])
    _, V = np.linalg.eigh(marginal)
    R = T_gt[:3, :3]
    centre = -R.T @ T_gt[:3, 3]
    given_back = []
    for axis in (V[:, 0], V[:, 2]):          # loosest, firmest (camera axes)
        offset = 0.015 * (R.T @ axis)      # in the world
        fused = fuse_centre_prior(T_gt, Hc, level, centre + offset, 100.0).T_w2c
        moved = -fused[:3, :3].T @ fused[:3, 3] - centre
        given_back.append(float(moved @ offset) / float(offset @ offset))
    assert 0.0 < given_back[1] < given_back[0] < 1.0, given_back


def test_the_system_fuses_every_fine_pose_when_asked():
    """An overwhelming weight pins every fused pose's centre to the previous one: each
    frame whose fine pose stands keeps the first frame's centre (the hook runs), and off
    the same frames move."""
    from fast_settings import FAST

    from gassidy_core.slam.system import SlamSystem

    seq = generate_sequence("walking", n_frames=5, width=64, height=48, seed=2)

    def centres(weight):
        cfg = load_config("synthetic", [*FAST, f"tracking.centre_prior={weight}", "slam.dynamic=false"])
        system = SlamSystem(cfg, seq.frames[0].intrinsics)
        out = []
        for f in seq.frames:
            ev = system.process(f, None)
            out.append((ev.pose_c2w[:3, 3].copy(), ev.flags))
        return out

    pinned = centres(1e9)
    kept = [c for c, flags in pinned[1:] if not ({"fine_rejected", "tracking_rejected"} & set(flags))]
    assert kept and all(np.allclose(c, pinned[0][0], atol=1e-4) for c in kept)
    free = centres(0.0)
    assert max(np.linalg.norm(c - free[0][0]) for c, _ in free[1:]) > 1e-3
