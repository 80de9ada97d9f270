"""What every dataset offers: frame selection (start/stride/max_frames), processing
resolution, random access, iteration and the ground-truth trajectory for evaluation.

Subclasses list their frames (:meth:`Dataset._num_raw`) and decode one raw frame
(:meth:`Dataset._load_raw`); this base class does the selection and the resize, so every
dataset treats the options the same way.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.errors import DatasetError
from gassidy_core.data.frame import Frame, SourceImages
from gassidy_core.data.resize import downscale_depth


@dataclass(frozen=True)
class Trajectory:
    """Timestamped camera-to-world poses, sorted by time."""

    timestamps: np.ndarray    # float64 [N] seconds
    poses_c2w: np.ndarray     # float64 [N, 4, 4]

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise DatasetError(f"dataset option {name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class Dataset:
    """An RGB-D sequence seen through the processing options.

    Options (every dataset): ``start`` (first raw frame, 0-based), ``stride`` (take every
    n-th raw frame), ``max_frames`` (0 = all), ``width``/``height`` (processing resolution;
    rgb resized with ``cv2.INTER_AREA``, depth with :func:`~gassidy_core.data.resize.downscale_depth`
    (block means at the colour's pixel centres), intrinsics via
    :meth:`Intrinsics.scaled`; giving only one keeps the aspect ratio), ``depth_scale``
    (raw depth units per metre). ``ds[i]`` is the i-th selected frame and ``Frame.index == i``.
    """

    def __init__(self, *, start: int = 0, stride: int = 1, max_frames: int = 0,
                 width: int | None = None, height: int | None = None) -> None:
        self.start = _check_int("start", start, 0)
        self.stride = _check_int("stride", stride, 1)
        self.max_frames = _check_int("max_frames", max_frames, 0)
        self._width = None if width is None else _check_int("width", width, 1)
        self._height = None if height is None else _check_int("height", height, 1)
        self._selection: range | None = None
        self._out_intrinsics: Intrinsics | None = None

    # ---- what subclasses provide -------------------------------------------------------
    name: str = "dataset"
    root: Path | None = None

    def _num_raw(self) -> int:
        raise NotImplementedError

    def _load_raw(self, raw_index: int) -> Frame:
        """The raw frame (undistorted, at source resolution), ``index`` set to ``raw_index``."""
        raise NotImplementedError

    @property
    def source_intrinsics(self) -> Intrinsics:
        """Undistorted intrinsics at source resolution."""
        raise NotImplementedError

    def gt_trajectory(self) -> Trajectory | None:
        """All ground-truth poses (camera-to-world), or None when the sequence has none."""
        return None

    # ---- selection and resolution ------------------------------------------------------
    def _selected(self) -> range:
        if self._selection is None:
            sel = range(self.start, self._num_raw(), self.stride)
            if self.max_frames:
                sel = sel[: self.max_frames]
            self._selection = sel
        return self._selection

    @property
    def raw_indices(self) -> range:
        """Indices into the full (associated) sequence of the selected frames."""
        return self._selected()

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the frames handed out: undistorted, at processing resolution."""
        if self._out_intrinsics is None:
            src = self.source_intrinsics
            w, h = self._width, self._height
            if w is None and h is None:
                self._out_intrinsics = src
            else:
                if w is None:
                    w = max(1, round(src.width * h / src.height))
                if h is None:
                    h = max(1, round(src.height * w / src.width))
                self._out_intrinsics = src if (w, h) == (src.width, src.height) else src.scaled(w, h)
        return self._out_intrinsics

    @property
    def has_ground_truth(self) -> bool:
        return self.gt_trajectory() is not None

    def __len__(self) -> int:
        return len(self._selected())

    def __getitem__(self, i: int) -> Frame:
        sel = self._selected()
        if isinstance(i, (slice,)):
            raise TypeError("dataset indices must be integers")
        if not -len(sel) <= i < len(sel):
            raise IndexError(f"frame {i} out of range: {self.name} has {len(sel)} frames")
        i = i % len(sel)
        frame = self._load_raw(sel[i])
        frame.index = i
        return self._to_processing(frame)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def _to_processing(self, frame: Frame) -> Frame:
        k = self.intrinsics
        h, w = frame.depth_m.shape
        if (w, h) != (k.width, k.height):
            # Kept for what needs the sensor's detail (tracking's feature guess); nothing is copied.
            frame.extras["source"] = SourceImages(frame.rgb, frame.depth_m, frame.intrinsics)
            frame.rgb = cv2.resize(frame.rgb, (k.width, k.height), interpolation=cv2.INTER_AREA)
            frame.depth_m = downscale_depth(frame.depth_m, k.width, k.height)
        frame.intrinsics = k
        return frame

    def __repr__(self) -> str:
        k = self.intrinsics
        return (f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, "
                f"{k.width}x{k.height}, gt={self.has_ground_truth})")
