"""Tracking's feature guess (slam/feature_guess.py) against camera motions known in closed
form: a textured slanted plane seen from two poses, the second image warped from the first
by the plane's homography H = K (R + t n^T / d) K^-1 (n.x = d in the first camera)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.geometry import se3_exp, se3_log
from gassidy_core.slam.feature_guess import FeatureGuess

K = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
KM = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1.0]])
PLANE_NORMAL = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
PLANE_DISTANCE_M = 2.0


def _texture(seed: int = 0) -> np.ndarray:
    """A 640x480 image with corners at every scale: smoothed noise plus random rectangles."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2.0)
    for _ in range(300):
        x, y = rng.integers(0, 620), rng.integers(0, 460)
        w, h = rng.integers(5, 40, size=2)
        cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), float(rng.uniform(0, 255)), -1)
    gray = np.clip(img, 0, 255).astype(np.uint8)
    return np.repeat(gray[:, :, None], 3, axis=2)


def _view_after(image: np.ndarray, step: np.ndarray) -> np.ndarray:
    """The plane seen by a camera moved by ``step`` (old camera -> new camera coordinates,
    x_new = R x_old + t)."""
    R, t = step[:3, :3], step[:3, 3]
    H = KM @ (R + np.outer(t, PLANE_NORMAL) / PLANE_DISTANCE_M) @ np.linalg.inv(KM)
    return cv2.warpPerspective(image, H, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _step(xi) -> np.ndarray:
    return se3_exp(torch.tensor(xi, dtype=torch.float64)).numpy()


def _error(found: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) of found^-1 true."""
    d = se3_log(torch.as_tensor(np.linalg.inv(found) @ true))
    return float(d[:3].norm()), float(d[3:].norm())


def _plane_depth() -> np.ndarray:
    """Depth of the plane at every pixel of the first camera: z = d / (n . K^-1 [u, v, 1])."""
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], axis=-1)
    return (PLANE_DISTANCE_M / (rays @ PLANE_NORMAL)).astype(np.float32)


DEPTH = _plane_depth()
EVERYWHERE = np.ones((480, 640), bool)


@pytest.mark.parametrize("xi", [(0.02, -0.01, 0.005, 0.01, -0.02, 0.005),
                                (-0.005, 0.003, -0.02, -0.03, 0.01, 0.02)])
def test_the_step_between_two_views_of_a_plane_is_found(xi):
    first = _texture()
    true = _step(xi)
    second = _view_after(first, true)
    guess = FeatureGuess()
    assert guess.step(first, DEPTH, EVERYWHERE, K) is None      # no reference yet
    guess.keep()
    found = guess.step(second, DEPTH, EVERYWHERE, K)
    assert found is not None and guess.inliers >= 100
    dt, dr = _error(found, true)
    # The motion is 2-4 cm / 1-2 deg; what is left comes from ORB's keypoints, placed on
    # its pyramid levels' pixel grids (0.9 px median reprojection error at the true pose).
    assert dt < 0.008 and dr < np.radians(0.25), (dt, np.degrees(dr))


def test_only_usable_pixels_take_part():
    """An object that moves with the camera (pasted at the same place in both views) holds
    the motion at zero wherever it is allowed to vote; kept out, the plane decides."""
    first = _texture()
    true = _step((0.0, 0.02, 0.03, 0.0, 0.0, 0.03))
    second = _view_after(first, true)
    patch = _texture(seed=1)
    box = (slice(0, 480), slice(0, 400))        # most of the image: more keypoints than the plane's
    first[box], second[box] = patch[box], patch[box]
    usable = EVERYWHERE.copy()
    usable[box] = False
    guess = FeatureGuess()
    guess.step(first, DEPTH, usable, K)
    guess.keep()
    dt, dr = _error(guess.step(second, DEPTH, usable, K), true)
    assert dt < 0.01 and dr < np.radians(0.3), (dt, np.degrees(dr))
    guess.reset()
    guess.step(first, DEPTH, EVERYWHERE, K)
    guess.keep()
    dt_all, _ = _error(guess.step(second, DEPTH, EVERYWHERE, K), true)
    assert dt_all > 0.02      # the pasted object's zero motion won the vote


def test_no_guess_without_texture_depth_or_reference():
    first = _texture()
    second = _view_after(first, _step((0.01, 0, 0, 0, 0, 0)))
    guess = FeatureGuess()
    guess.step(first, np.zeros_like(DEPTH), EVERYWHERE, K)   # no depth: no 3D points to solve from
    guess.keep()
    assert guess.step(second, DEPTH, EVERYWHERE, K) is None
    guess.keep()
    assert guess.step(np.full_like(first, 128), DEPTH, EVERYWHERE, K) is None   # flat grey: no keypoints
    guess.reset()
    assert guess.step(second, DEPTH, EVERYWHERE, K) is None
    guess.keep()
    assert guess.step(second, DEPTH, np.zeros_like(EVERYWHERE), K) is None     # nothing usable


class _FixedSteps:
    """Stands in for FeatureGuess: hands out the given steps in turn, records what it saw."""

    def __init__(self, steps):
        self.steps, self.seen, self.kept = list(steps), [], 0

    def step(self, rgb, depth, usable, intrinsics):
        self.seen.append((rgb.shape, usable.shape, intrinsics.width))
        return self.steps.pop(0) if self.steps else None

    def keep(self):
        self.kept += 1

    def reset(self):
        pass


def test_tracking_starts_where_the_features_put_the_frame(monkeypatch):
    """The coarse phase starts at the features' step times the last pose; a step beyond the
    hand-held cap, or none, leaves the motion model's guess (one pose tracked: the last)."""
    from fast_settings import FAST

    from gassidy_core.config import load_config
    from gassidy_core.data.synthetic import generate_sequence
    from gassidy_core.geometry import se3_inverse
    from gassidy_core.slam.system import SlamSystem

    seq = generate_sequence("static", n_frames=4, width=64, height=48, seed=2)
    cfg = load_config("synthetic", [*FAST, "tracking.feature_guess=true", "slam.dynamic=false",
                                    "mapping.threaded=false", "tracking.motion_model=none"])
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    measured = _step((0.02, 0.0, -0.01, 0.0, 0.01, 0.0))
    too_far = _step((0.2, 0.0, 0.0, 0.0, 0.0, 0.0))
    system.feature_guess = stub = _FixedSteps([None, measured, too_far])   # the first frame's call: no reference
    starts = []
    coarse = system.tracker.coarse
    monkeypatch.setattr(system.tracker, "coarse",
                        lambda gmap, T, *a, **k: (starts.append(T.clone()), coarse(gmap, T, *a, **k))[1])
    last = []
    for f in seq.frames:
        if system.poses_c2w:
            last.append(se3_inverse(torch.as_tensor(system.poses_c2w[-1])))
        system.process(f, None)
    assert torch.allclose(starts[0], torch.as_tensor(measured) @ last[0])
    assert torch.allclose(starts[1], last[1]) and torch.allclose(starts[2], last[2])
    assert len(stub.seen) == 4 and stub.seen[0][2] == 64      # every frame, at the frame's own size here
    assert stub.kept == 4                                     # each tracked frame is the next reference
