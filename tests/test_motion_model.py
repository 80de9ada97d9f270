"""Where tracking starts (slam/motion_model.py), against poses built in closed form."""
from __future__ import annotations

import numpy as np
import pytest

from gassidy_core.slam.motion_model import MAX_STEP_M, predict_w2c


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


@pytest.mark.parametrize("model", ["rotation", "constant_velocity", "none"])
def test_no_history_a_step_beyond_the_cap_or_none_start_from_the_previous_pose(model):
    first = _c2w(_rot_z(0.2), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(_c2w_of(predict_w2c([first], model)), first, atol=1e-12)
    # The last step moved the centre further than a hand-held camera does in a frame.
    jumped = _c2w(_rot_z(0.25), [1.5 * MAX_STEP_M, 0.0, 0.0])
    np.testing.assert_allclose(_c2w_of(predict_w2c([first, jumped], model)), jumped, atol=1e-12)
    turned = _c2w(_rot_z(0.23), [0.001, 0.0, 0.0])
    moved = _c2w_of(predict_w2c([first, turned], model))
    if model == "none":
        np.testing.assert_allclose(moved, turned, atol=1e-12)
    else:
        assert np.allclose(moved[:3, :3], _rot_z(0.26), atol=1e-12)
