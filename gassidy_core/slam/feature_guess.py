"""Where tracking starts, measured instead of extrapolated: the camera's motion since the
last tracked frame from the two frames' own ORB features (OpenCV).

The last tracked frame's keypoints with valid depth are back-projected into its camera;
the new frame's keypoints are matched to them (Hamming distance, mutual best), and PnP
with RANSAC solves for the motion that carries the old camera to the new one. Only pixels
that no object covers take part on either side: a walking person's features move with the
person, and a motion model that repeats the last step knows nothing of this frame at all.

The guess only says where the photometric phases start; they still decide the pose. A
guess that fails (too few matches or inliers, a motion beyond the hand-held cap) returns
None and the motion model's guess stands.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gassidy_core.camera import Intrinsics

__all__ = ["FeatureGuess", "MIN_INLIERS"]

MIN_INLIERS = 20          # fewer RANSAC inliers than this: no guess (the motion model's stands)
# At 640x480, scaled with the image: ORB keypoints per frame (by area), the RANSAC inlier
# distance and the band kept off the objects' edges (by width).
_FEATURES = 2000
_REPROJECTION_PX = 2.0
_EDGE_BAND_PX = 4


@dataclass
class _Keypoints:
    points_cam: np.ndarray     # [M, 3] float64, back-projected with the frame's depth (camera frame)
    descriptors: np.ndarray    # [M, 32] uint8


class FeatureGuess:
    """Frame-to-frame camera motion from ORB + PnP-RANSAC on the pixels of no object.

    ``step(rgb, depth, usable, intrinsics)`` solves the new frame against the last one given to
    ``keep`` and returns the world-to-camera step [4, 4] (old camera -> new camera) or None;
    ``keep()`` makes the frame last solved the reference of the next one (call it only
    for a frame whose pose was tracked); ``reset()`` forgets the reference.
    """

    def __init__(self):
        self._orb: dict[tuple[int, int], cv2.ORB] = {}
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self._reference: _Keypoints | None = None
        self._pending: _Keypoints | None = None
        self.inliers = 0

    def reset(self) -> None:
        self._reference = self._pending = None

    def keep(self) -> None:
        if self._pending is not None:
            self._reference = self._pending

    def _keypoints(self, rgb: np.ndarray, depth: np.ndarray, usable: np.ndarray, K: np.ndarray):
        h, w = depth.shape
        orb = self._orb.get((w, h))
        if orb is None:
            orb = self._orb[(w, h)] = cv2.ORB_create(max(500, round(_FEATURES * w * h / (640 * 480))))
        gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        keypoints, descriptors = orb.detectAndCompute(gray, usable.astype(np.uint8) * 255)
        if descriptors is None or not keypoints:
            return np.zeros((0, 2)), np.zeros((0, 32), np.uint8), _Keypoints(np.zeros((0, 3)),
                                                                             np.zeros((0, 32), np.uint8))
        uv = np.array([k.pt for k in keypoints], dtype=np.float64)
        col = np.clip(np.rint(uv[:, 0]).astype(int), 0, depth.shape[1] - 1)
        row = np.clip(np.rint(uv[:, 1]).astype(int), 0, depth.shape[0] - 1)
        z = depth[row, col].astype(np.float64)
        ok = z > 0
        x = (uv[ok, 0] - K[0, 2]) * z[ok] / K[0, 0]
        y = (uv[ok, 1] - K[1, 2]) * z[ok] / K[1, 1]
        return uv, descriptors, _Keypoints(np.stack([x, y, z[ok]], axis=1), descriptors[ok])

    def step(self, rgb: np.ndarray, depth: np.ndarray, usable: np.ndarray,
             intrinsics: Intrinsics) -> np.ndarray | None:
        """The world-to-camera step [4, 4] (float64) from the reference frame's camera to
        this frame's, or None when the features do not determine it. ``rgb`` uint8
        [H, W, 3], ``depth`` metres [H, W] (0 = invalid), ``usable`` bool [H, W]: where
        keypoints may lie (no object)."""
        h, w = depth.shape
        K = intrinsics.K
        if usable.shape != (h, w):
            usable = cv2.resize(usable.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
        # A band off the objects' edges, where a mask misses hair, hands and blur.
        k = 2 * max(1, round(_EDGE_BAND_PX * w / 640)) + 1
        usable = cv2.erode(usable.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        uv, descriptors, self._pending = self._keypoints(rgb, depth, usable, K)
        self.inliers = 0
        ref = self._reference
        if ref is None or len(ref.descriptors) < MIN_INLIERS or len(descriptors) < MIN_INLIERS:
            return None
        matches = self._matcher.match(ref.descriptors, descriptors)
        if len(matches) < MIN_INLIERS:
            return None
        obj = np.array([ref.points_cam[m.queryIdx] for m in matches])
        img = np.array([uv[m.trainIdx] for m in matches])
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, K, None, reprojectionError=_REPROJECTION_PX * w / 640.0,
            iterationsCount=200, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inliers is None or len(inliers) < MIN_INLIERS:
            return None
        self.inliers = int(len(inliers))
        step = np.eye(4)
        step[:3, :3] = cv2.Rodrigues(rvec)[0]
        step[:3, 3] = tvec.ravel()
        return step
