"""The one record a dataset hands to the rest of the pipeline."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gassidy_core.camera import Intrinsics


@dataclass(frozen=True)
class SourceImages:
    """A frame as the sensor gave it (undistorted, before the resize to processing size),
    in ``Frame.extras["source"]`` when the two sizes differ."""

    rgb: np.ndarray                # uint8 [H, W, 3]
    depth_m: np.ndarray            # float32 [H, W], 0 = invalid
    intrinsics: Intrinsics


@dataclass
class Frame:
    """One RGB-D frame, undistorted and at processing resolution.

    ``rgb``: uint8 [H, W, 3] (RGB order). ``depth_m``: float32 [H, W] metres, 0 = invalid
    (NaN in the source is turned into 0 by the loaders). ``gt_pose_c2w``: float64 [4, 4]
    camera-to-world ground truth, or None when the sequence has none for this frame.
    ``undistort_labels``: for a distorted camera, maps a label image of the raw (distorted)
    source image onto the undistorted source geometry, nearest-neighbour — mask folders hold
    masks of the raw images (`gassidy segment` reads the files as they are); an image of
    another size comes back unchanged. None when the camera has no distortion.
    """

    index: int                     # position in the processed sequence (after start/stride)
    timestamp: float               # seconds, the rgb timestamp
    rgb: np.ndarray                # uint8 [H, W, 3]
    depth_m: np.ndarray            # float32 [H, W], 0 = invalid
    intrinsics: Intrinsics
    gt_pose_c2w: np.ndarray | None = None
    rgb_path: Path | None = None   # source file, used to find its mask (masks/<stem>.png)
    depth_path: Path | None = None
    extras: dict = field(default_factory=dict)
    undistort_labels: Callable[[np.ndarray], np.ndarray] | None = None

    @property
    def stem(self) -> str:
        """The rgb file's stem: the key of this frame's mask file and labels."""
        return self.rgb_path.stem if self.rgb_path is not None else f"{self.timestamp:.6f}"
