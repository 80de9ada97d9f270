"""The last camera centre as a prior on the fine pose, weighed against what the frame itself
says (``tracking.centre_prior``, opt-in; docs/experiments.md, Tracking).

A hand-held camera's centre hardly moves between frames (BONN crowd 420-569: 0.1-0.3 cm),
while a frame whose background is a white wall pins its translation poorly: the fine
phase's pose then lands anywhere along a shallow valley of the loss. After the fine phase,
its loss ``L`` is modelled as a quadratic around the pose it found (the curvature ``H``
[6 x 6] over the left update ``xi = (rho, phi)``, from central differences of the loss's
gradient), and the pose is moved to the minimum of

    0.5 * xi^T H xi + 0.5 * w * L0 * |c(xi) - c_prev|^2

with ``c`` the camera centre (world), ``c_prev`` the last frame's and ``L0`` the loss's own
value there. For the L1 terms of the tracking loss, a Laplace likelihood's scale is the
mean absolute residual, so ``H / L0`` is the frame's information up to its pixel count: the
prior weighs more where the frame is noisy (a real frame's loss is 4 times a synthetic
one's) and along the directions it leaves loose, and the rotation is free to take up what
the translation gives back (the minimum is over all six coordinates). To first order
``c(xi) = c - R^T rho``, so the problem is linear: ``(H + w L0 P^T P) xi = w L0 P^T R (c -
c_prev)``, ``P`` the translation rows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gassidy_core.geometry import se3_exp_np

#: Central-difference steps of the curvature: 5 mm of translation, 0.14 deg of rotation
#: (the scale of the tracker's per-frame error; the L1 terms are not smooth below a pixel).
CURVATURE_STEP = np.array([0.005] * 3 + [0.0025] * 3)


@dataclass
class CentrePriorStep:
    T_w2c: np.ndarray          # [4, 4] float64, the fused pose
    xi: np.ndarray             # [6] the left update that took the fine pose there
    curvature: np.ndarray      # [6, 6] H, clipped to positive semi-definite
    level: float               # L0, the weighted loss at the fine pose


def loss_curvature(objective, T_w2c: np.ndarray, weights: np.ndarray, exposure: tuple[float, float],
                   step: np.ndarray = CURVATURE_STEP) -> tuple[np.ndarray, float]:
    """(H [6, 6], L0): the curvature of ``sum_c weights[c] L_c`` at ``T_w2c`` over the left
    update, central differences of the gradient (symmetrised), and the loss there.
    ``objective``: a :mod:`gassidy_core.slam.pose_loss` loss over poses relative to ``T_w2c``."""
    level = float(np.nansum(objective.evaluate(np.zeros(6), T_w2c, exposure, counts=False) * weights))
    H = np.zeros((6, 6))
    for i in range(6):
        e = np.zeros(6)
        e[i] = step[i]
        g = []
        for sign in (1.0, -1.0):
            objective.evaluate(sign * e, T_w2c, exposure, counts=False)
            g.append(objective.gradient(weights)[0])
        H[:, i] = (g[0] - g[1]) / (2.0 * step[i])
    return 0.5 * (H + H.T), level


def fuse_centre_prior(T_w2c: np.ndarray, curvature: np.ndarray, level: float, centre_prev: np.ndarray,
                      weight: float) -> CentrePriorStep:
    """The pose at the minimum of the quadratic model plus the centre prior (module
    docstring). ``curvature`` is clipped to positive semi-definite first: along a direction
    the loss curves down the model has no minimum, and the prior alone decides there."""
    ev, V = np.linalg.eigh(0.5 * (curvature + curvature.T))
    H = (V * np.clip(ev, 0.0, None)) @ V.T
    R, t = T_w2c[:3, :3], T_w2c[:3, 3]
    centre = -R.T @ t
    k = float(weight) * max(float(level), 0.0)
    A = H.copy()
    A[:3, :3] += k * np.eye(3)
    b = np.zeros(6)
    b[:3] = k * (R @ (centre - np.asarray(centre_prev, dtype=np.float64)))
    xi = np.linalg.lstsq(A, b, rcond=None)[0]
    return CentrePriorStep(se3_exp_np(xi) @ T_w2c, xi, H, float(level))
