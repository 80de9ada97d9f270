"""Where tracking starts: the next frame's pose predicted from the poses tracked so far.

Four readings (``tracking.motion_model``):

- ``none``: the previous pose;
- ``constant_velocity``: the last frame-to-frame motion repeated, rotation and translation;
- ``rotation`` (the default): the last frame-to-frame rotation repeated about the camera's
  centre, the centre held where it was;
- ``damped``: each part of the last motion (its twist's translation and rotation) carried
  on in proportion to how well one step foretold the next over the last second: the
  least-squares gain ``a`` of ``xi_{k+1} ~ a xi_k`` over the recent steps (their lag-1
  autocorrelation), clipped to [0, 1]. Steps that agree (a robot's glide, a steady pan)
  are carried on whole; steps that are the tracker's noise around a still centre
  alternate in sign and are not carried at all. No threshold: the history decides.

Why the translation is not carried on by default: a hand-held camera turns smoothly, but
between two frames at 30 Hz its centre moves a few millimetres, less than the tracker's
own frame-to-frame translation noise. Repeating the last tracked translation then adds
that noise to the start pose instead of removing motion from it. Measured on the tracked
trajectories of the three real slices against their ground truth (the distance between
the predicted and the true frame-to-frame motion, mean over each slice): translation
0.14 / 0.34 / 0.28 cm held (BONN crowd 420-569 / crowd 150-299 / TUM fr1/rpy) against
1.33 / 1.00 / 1.02 cm carried on; rotation 0.37 / 0.47 / 2.11 deg held against
0.42 / 0.38 / 0.67 deg carried on.

A predicted motion beyond what a hand-held camera does in one frame (``MAX_STEP_M``,
``MAX_STEP_RAD``) is a tracking failure, not a velocity: it is not extrapolated, and it
takes no part in the damped model's gains.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from gassidy_core.config import MotionModel
from gassidy_core.geometry import se3_exp, se3_inverse, se3_log

__all__ = [
    "MotionModel", "MAX_STEP_M", "MAX_STEP_RAD", "DAMPED_HISTORY", "within_motion_cap", "carry_gains", "predict_w2c",
]

MAX_STEP_M = 0.1                 # the most a hand-held camera's centre moves between frames
MAX_STEP_RAD = float(np.radians(10.0))  # the most it turns between frames
DAMPED_HISTORY = 30              # steps the damped model's gains look back on (1 s at 30 Hz)


def within_motion_cap(step: torch.Tensor, frames: int = 1) -> bool:
    """Is the relative motion ``step`` [4, 4] finite and within what a hand-held camera
    does in ``frames`` frames (``MAX_STEP_M`` and ``MAX_STEP_RAD`` each)?"""
    xi = se3_log(step)
    return _twist_within_cap(xi, frames)


def _twist_within_cap(xi: torch.Tensor, frames: int = 1) -> bool:
    return bool(torch.isfinite(xi).all()) and float(xi[:3].norm()) <= MAX_STEP_M * frames \
        and float(xi[3:].norm()) <= MAX_STEP_RAD * frames


def _w2c(poses_c2w: Sequence[np.ndarray]) -> torch.Tensor:
    """World-to-camera poses [N, 4, 4] (float64) of camera-to-world ones."""
    return se3_inverse(torch.as_tensor(np.stack([np.asarray(p) for p in poses_c2w]), dtype=torch.float64))


def carry_gains(steps: torch.Tensor) -> tuple[float, float]:
    """The damped model's gains (translation, rotation) from consecutive frame-to-frame
    twists ``steps`` [N, 6] (oldest first): for each part, the ``a`` in [0, 1] that best
    predicts each step from the one before (``sum xi_{k+1}.xi_k / sum |xi_k|^2``). A pair
    with a step beyond the motion cap takes no part; fewer than one pair gives 0."""
    ok = torch.tensor([_twist_within_cap(xi) for xi in steps], dtype=torch.bool)
    pair = ok[1:] & ok[:-1]
    gains = []
    for part in (slice(0, 3), slice(3, 6)):
        prev, nxt = steps[:-1, part][pair], steps[1:, part][pair]
        den = float((prev * prev).sum())
        gains.append(float(np.clip(float((nxt * prev).sum()) / den, 0.0, 1.0)) if den > 0.0 else 0.0)
    return gains[0], gains[1]


def predict_w2c(poses_c2w: Sequence[np.ndarray], model: MotionModel) -> torch.Tensor:
    """The next frame's world-to-camera start pose [4, 4] (float64) from the tracked
    camera-to-world poses (at least one)."""
    history = DAMPED_HISTORY + 1 if model == "damped" else 2
    T = _w2c(poses_c2w[-history:])
    T_prev = T[-1]
    if model == "none" or len(T) < 2:
        return T_prev
    step = T_prev @ se3_inverse(T[-2])        # world-to-camera: T_prev = step @ T_prev2
    if not within_motion_cap(step):
        return T_prev
    if model == "rotation":
        # A world-to-camera step [R | 0] turns the camera about its own centre:
        # the centre -R_prev^T t_prev stays where it is.
        step = step.clone()
        step[:3, 3] = 0.0
    elif model == "damped":
        steps = se3_log(T[1:] @ se3_inverse(T[:-1]))      # [N-1, 6], oldest first
        g_t, g_r = carry_gains(steps)
        xi = steps[-1].clone()
        xi[:3] *= g_t
        xi[3:] *= g_r
        step = se3_exp(xi)
    return step @ T_prev
