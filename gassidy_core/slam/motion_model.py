"""Where tracking starts: the next frame's pose predicted from the poses tracked so far.

Three readings (``tracking.motion_model``):

- ``none``: the previous pose;
- ``constant_velocity``: the last frame-to-frame motion repeated, rotation and translation;
- ``rotation`` (the default): the last frame-to-frame rotation repeated about the camera's
  centre, the centre held where it was.

Why the translation is not carried on: a hand-held camera turns smoothly, but between two
frames at 30 Hz its centre moves a few millimetres, less than the tracker's own
frame-to-frame translation noise. Repeating the last tracked translation then adds that
noise to the start pose instead of removing motion from it. Measured on the tracked
trajectories of the three real slices against their ground truth (the distance between
the predicted and the true frame-to-frame motion, mean over each slice): translation
0.14 / 0.34 / 0.28 cm held (BONN crowd 420-569 / crowd 150-299 / TUM fr1/rpy) against
1.33 / 1.00 / 1.02 cm carried on; rotation 0.37 / 0.47 / 2.11 deg held against
0.42 / 0.38 / 0.67 deg carried on.

A predicted motion beyond what a hand-held camera does in one frame (``MAX_STEP_M``,
``MAX_STEP_RAD``) is a tracking failure, not a velocity: it is not extrapolated.
"""
from __future__ import annotations

from typing import Literal, Sequence

import numpy as np
import torch

from gassidy_core.geometry import se3_inverse, se3_log

__all__ = ["MotionModel", "MAX_STEP_M", "MAX_STEP_RAD", "within_motion_cap", "predict_w2c"]

MotionModel = Literal["rotation", "constant_velocity", "none"]

MAX_STEP_M = 0.1                 # the most a hand-held camera's centre moves between frames
MAX_STEP_RAD = float(np.radians(10.0))  # the most it turns between frames


def within_motion_cap(step: torch.Tensor, frames: int = 1) -> bool:
    """Is the relative motion ``step`` [4, 4] finite and within what a hand-held camera
    does in ``frames`` frames (``MAX_STEP_M`` and ``MAX_STEP_RAD`` each)?"""
    xi = se3_log(step)
    return bool(torch.isfinite(xi).all()) and float(xi[:3].norm()) <= MAX_STEP_M * frames \
        and float(xi[3:].norm()) <= MAX_STEP_RAD * frames


def predict_w2c(poses_c2w: Sequence[np.ndarray], model: MotionModel) -> torch.Tensor:
    """The next frame's world-to-camera start pose [4, 4] (float64) from the tracked
    camera-to-world poses (at least one)."""
    T_prev = se3_inverse(torch.as_tensor(poses_c2w[-1], dtype=torch.float64))
    if model == "none" or len(poses_c2w) < 2:
        return T_prev
    T_prev2 = se3_inverse(torch.as_tensor(poses_c2w[-2], dtype=torch.float64))
    step = T_prev @ se3_inverse(T_prev2)        # world-to-camera: T_prev = step @ T_prev2
    if not within_motion_cap(step):
        return T_prev
    if model == "rotation":
        # A world-to-camera step [R | 0] turns the camera about its own centre:
        # the centre -R_prev^T t_prev stays where it is.
        step = step.clone()
        step[:3, 3] = 0.0
    return step @ T_prev
