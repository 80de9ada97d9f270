"""Where tracking starts (slam/motion_model.py), against poses built in closed form."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gassidy_core.slam.motion_model import MAX_STEP_M, carry_gains, predict_w2c


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _c2w(R: np.ndarray, centre) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, centre
    return T


def _c2w_of(T_w2c) -> np.ndarray:
    return np.linalg.inv(np.asarray(T_w2c, dtype=np.float64))


def test_rotation_model_turns_on_about_the_centre_and_holds_it():
    # A camera panning 2 deg per frame about a tilted axis while its centre jitters by
    # millimetres: the next start pose turns 2 deg further, from the last centre.
    tilt = _rot_x(0.3)
    centres = [np.array([0.5, -0.2, 1.0]), np.array([0.503, -0.198, 1.002]), np.array([0.501, -0.203, 0.999])]
    step = np.radians(2.0)
    poses = [_c2w(tilt @ _rot_z(k * step), c) for k, c in enumerate(centres)]
    got = _c2w_of(predict_w2c(poses, "rotation"))
    np.testing.assert_allclose(got[:3, 3], centres[-1], atol=1e-12)
    np.testing.assert_allclose(got[:3, :3], tilt @ _rot_z(3 * step), atol=1e-12)


def test_constant_velocity_repeats_the_whole_motion():
    # A constant screw motion in the camera's frame (turn 1.5 deg about its x axis, move
    # 1 cm along its x): the prediction is exactly the next pose of the same motion.
    delta = np.eye(4)
    delta[:3, :3] = _rot_x(np.radians(1.5))
    delta[:3, 3] = [0.01, 0.0, 0.002]
    poses = [_c2w(_rot_z(0.4), [0.1, 0.2, 0.3])]
    for _ in range(3):
        poses.append(poses[-1] @ delta)
    got = _c2w_of(predict_w2c(poses[:3], "constant_velocity"))
    np.testing.assert_allclose(got, poses[3], atol=1e-12)
    # The rotation model takes the same turn but stays at the last centre.
    rot = _c2w_of(predict_w2c(poses[:3], "rotation"))
    np.testing.assert_allclose(rot[:3, :3], poses[3][:3, :3], atol=1e-12)
    np.testing.assert_allclose(rot[:3, 3], poses[2][:3, 3], atol=1e-12)


@pytest.mark.parametrize("model", ["rotation", "damped", "constant_velocity", "none"])
def test_no_history_a_step_beyond_the_cap_or_none_start_from_the_previous_pose(model):
    first = _c2w(_rot_z(0.2), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(_c2w_of(predict_w2c([first], model)), first, atol=1e-12)
    # The last step moved the centre further than a hand-held camera does in a frame.
    jumped = _c2w(_rot_z(0.25), [1.5 * MAX_STEP_M, 0.0, 0.0])
    np.testing.assert_allclose(_c2w_of(predict_w2c([first, jumped], model)), jumped, atol=1e-12)
    turned = _c2w(_rot_z(0.23), [0.001, 0.0, 0.0])
    moved = _c2w_of(predict_w2c([first, turned], model))
    if model in ("none", "damped"):  # damped: one step foretells nothing yet
        np.testing.assert_allclose(moved, turned, atol=1e-12)
    else:
        assert np.allclose(moved[:3, :3], _rot_z(0.26), atol=1e-12)


def _screw(rot_deg: float, shift) -> np.ndarray:
    delta = np.eye(4)
    delta[:3, :3] = _rot_x(np.radians(rot_deg))
    delta[:3, 3] = shift
    return delta


def test_damped_carries_a_steady_screw_motion_whole():
    # Every step the same: each step foretells the next exactly, gains 1, the whole motion.
    poses = [_c2w(_rot_z(0.4), [0.1, 0.2, 0.3])]
    for _ in range(6):
        poses.append(poses[-1] @ _screw(1.5, [0.01, 0.0, 0.002]))
    np.testing.assert_allclose(_c2w_of(predict_w2c(poses[:6], "damped")), poses[6], atol=1e-9)


def test_damped_holds_a_jittering_centre_and_carries_a_steady_turn():
    # A pan of 2 deg a frame about a tilted axis, the centre 3 mm back and forth: the
    # translation steps alternate in sign (gain 0), the rotation steps agree (gain 1):
    # the rotation model's start.
    tilt = _rot_x(0.3)
    centre, d = np.array([0.5, -0.2, 1.0]), np.array([0.003, -0.001, 0.002])
    poses = [_c2w(tilt @ _rot_z(k * np.radians(2.0)), centre + (k % 2) * d) for k in range(12)]
    np.testing.assert_allclose(_c2w_of(predict_w2c(poses, "damped")), _c2w_of(predict_w2c(poses, "rotation")),
                               atol=1e-9)


def test_damped_gains_ignore_a_step_beyond_the_cap():
    # A steady glide with one dropped-frame jump of 40 cm in its history: the pairs with the
    # jump take no part, the steady steps still carry the motion whole.
    delta = _screw(1.0, [0.008, 0.0, 0.0])
    poses = [_c2w(np.eye(3), [0.0, 0.0, 0.0])]
    for k in range(10):
        poses.append(poses[-1] @ delta)
        if k == 4:
            poses[-1] = poses[-1] @ _screw(0.0, [0.4, 0.0, 0.0])
    expected = poses[-1] @ delta
    np.testing.assert_allclose(_c2w_of(predict_w2c(poses, "damped")), expected, atol=1e-9)


def test_carry_gains_are_the_least_squares_fit_of_each_step_from_the_last():
    # Independent reference: numpy's least squares of xi_{k+1} = a xi_k per part, on steps
    # drawn as a noisy AR(1) sequence (a = 0.6 in translation, 0.9 in rotation).
    rng = np.random.default_rng(3)
    steps = np.zeros((25, 6))
    steps[0] = rng.normal(0, 0.01, 6)
    for k in range(1, 25):
        steps[k, :3] = 0.6 * steps[k - 1, :3] + rng.normal(0, 0.004, 3)
        steps[k, 3:] = 0.9 * steps[k - 1, 3:] + rng.normal(0, 0.002, 3)
    got = carry_gains(torch.as_tensor(steps))
    for part, g in zip((slice(0, 3), slice(3, 6)), got):
        a, *_ = np.linalg.lstsq(steps[:-1, part].reshape(-1, 1), steps[1:, part].reshape(-1), rcond=None)
        assert g == pytest.approx(float(np.clip(a[0], 0, 1)), abs=1e-12)
    assert 0.2 < got[0] < 0.9 and 0.6 < got[1] <= 1.0
