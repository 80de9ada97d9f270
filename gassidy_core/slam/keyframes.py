"""Keyframe selection: co-visibility with the last keyframe, plus the GS-SLAM translation
and gap checks so that fast motion still makes keyframes (docs/design.md §4 step 5, paper §III-C).

A frame is a keyframe when any of these holds (all are reported in the decision):

- it is the first frame;
- ``IoU < iou_max`` AND ``OC > oc_min``: the view has moved on from the last keyframe
  (IoU low) but still shares enough of the map with it (OC high) to be registered
  against it, where for the visible sets A (this frame) and B (the last keyframe)
  ``IoU = |A ∩ B| / |A ∪ B|`` and ``OC = |A ∩ B| / min(|A|, |B|)``;
- ``translation_m > translation_frac * median_depth_m`` (camera centres, world frame);
- ``frame_index - last_keyframe_index >= max_gap``.

**Identifier contract.** The visible sets must be given as *stable Gaussian identifiers*:
an id names the same Gaussian for as long as it exists and is never reused after it is
pruned. Positions in the map tensors are not stable (adding or pruning Gaussians shifts
them), so passing ``render(...).visible`` alone would compare unrelated Gaussians. Give
either the ids of the visible Gaussians (a 1-D integer tensor / array, or a Python set),
or the bool mask together with ``uids`` (the stable id of each position, same length).
A Gaussian pruned since the last keyframe is simply absent from the new set, which lowers
the IoU exactly as its disappearing from view would.

Empty sets give IoU = OC = 0 (no co-visibility evidence), so the co-visibility rule never
fires on them; the translation and gap rules still do.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import AbstractSet, Iterable

import numpy as np
import torch
from torch import Tensor

__all__ = ["KeyframeDecision", "KeyframeSelector", "covisibility"]


@dataclass(frozen=True)
class KeyframeDecision:
    """Why a frame is or is not a keyframe. ``reason``: "first", or the rules that fired
    joined by "+" ("covisibility", "translation", "max_gap"), or "none"."""

    is_keyframe: bool
    reason: str
    iou: float            # co-visibility IoU with the last keyframe (NaN for the first frame)
    oc: float             # overlap coefficient with the last keyframe (NaN for the first frame)
    translation_m: float  # camera-centre distance to the last keyframe, metres (0 for the first)


VisibleSet = Tensor | np.ndarray | AbstractSet[int] | Iterable[int]


def _as_ids(visible: VisibleSet, uids: Tensor | np.ndarray | None) -> Tensor:
    """Sorted unique int64 ids of the visible Gaussians (CPU).

    visible: bool [N] (with uids [N]), or integer ids [K], or a set / iterable of ints
    """
    if isinstance(visible, (Tensor, np.ndarray)):
        v = torch.as_tensor(visible).detach().cpu()
        if v.dtype == torch.bool:
            if uids is None:
                raise ValueError(
                    "KeyframeSelector: a bool visibility mask needs `uids` (the stable id of each Gaussian); "
                    "positions change when the map grows or is pruned"
                )
            u = torch.as_tensor(uids).detach().cpu()
            if u.ndim != 1 or v.ndim != 1 or u.shape != v.shape:
                raise ValueError(
                    f"KeyframeSelector: visible mask {tuple(v.shape)} and uids {tuple(u.shape)} must be 1-D and equal length"
                )
            if u.dtype.is_floating_point or u.dtype == torch.bool:
                raise ValueError(f"KeyframeSelector: uids must be integers, got {u.dtype}")
            ids = u[v]
        else:
            if uids is not None:
                raise ValueError("KeyframeSelector: `uids` is only for a bool visibility mask; got integer ids too")
            if v.ndim != 1 or v.dtype.is_floating_point:
                raise ValueError(f"KeyframeSelector: visible ids must be a 1-D integer array, got {v.dtype} {tuple(v.shape)}")
            ids = v
    else:
        if uids is not None:
            raise ValueError("KeyframeSelector: `uids` is only for a bool visibility mask")
        ids = torch.as_tensor(sorted(int(i) for i in visible), dtype=torch.int64)
    return torch.unique(ids.to(torch.int64))


def covisibility(a: Tensor, b: Tensor) -> tuple[float, float]:
    """(IoU, overlap coefficient) of two id sets; 0 where a denominator is 0.

    a, b: Tensor  # [Ka], [Kb] unique int64 ids
    """
    if a.numel() == 0 or b.numel() == 0:
        return 0.0, 0.0
    inter = int(torch.isin(a, b).sum())
    union = a.numel() + b.numel() - inter
    return inter / union, inter / min(a.numel(), b.numel())


def _camera_centre(pose_c2w: Tensor | np.ndarray) -> np.ndarray:
    T = np.asarray(pose_c2w.detach().cpu() if isinstance(pose_c2w, Tensor) else pose_c2w, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"KeyframeSelector: pose_c2w must be a finite 4x4 matrix, got shape {T.shape}")
    return T[:3, 3].copy()


class KeyframeSelector:
    """Decides keyframes frame by frame; remembers the last keyframe's visible set and pose.

    ``decide`` commits: when it returns a keyframe, that frame becomes the reference of
    the next calls. Defaults are docs/design.md §4 step 5 / GS-SLAM (``KeyframeConfig``).
    """

    def __init__(self, iou_max: float = 0.8, oc_min: float = 0.2, translation_frac: float = 0.08, max_gap: int = 30,
                 max_uncovered: float = 1.0):
        if not 0 < iou_max <= 1:
            raise ValueError(f"KeyframeSelector: iou_max must be in (0, 1], got {iou_max!r}")
        if not 0 <= oc_min <= 1:
            raise ValueError(f"KeyframeSelector: oc_min must be in [0, 1], got {oc_min!r}")
        if not translation_frac > 0:
            raise ValueError(f"KeyframeSelector: translation_frac must be > 0, got {translation_frac!r}")
        if int(max_gap) != max_gap or max_gap < 1:
            raise ValueError(f"KeyframeSelector: max_gap must be an integer >= 1, got {max_gap!r}")
        self.iou_max = float(iou_max)
        self.oc_min = float(oc_min)
        self.translation_frac = float(translation_frac)
        self.max_gap = int(max_gap)
        if not 0 <= max_uncovered <= 1:
            raise ValueError(f"KeyframeSelector: max_uncovered must be in [0, 1], got {max_uncovered!r}")
        self.max_uncovered = float(max_uncovered)
        self.reset()

    @classmethod
    def from_config(cls, cfg) -> "KeyframeSelector":  # cfg: gassidy_core.config.KeyframeConfig
        return cls(cfg.iou_max, cfg.oc_min, cfg.translation_frac, cfg.max_gap, cfg.max_uncovered)

    def reset(self) -> None:
        """Forget the last keyframe: the next frame is a keyframe."""
        self._last_ids: Tensor | None = None
        self._last_centre: np.ndarray | None = None
        self._last_index: int | None = None

    @property
    def last_keyframe_index(self) -> int | None:
        return self._last_index

    def decide(
        self,
        frame_index: int,
        visible: VisibleSet,
        pose_c2w: Tensor | np.ndarray,
        median_depth_m: float,
        uids: Tensor | np.ndarray | None = None,
        uncovered: float = 0.0,
    ) -> KeyframeDecision:
        """Is this frame a keyframe? See the module docstring for the rules and the id contract.

        visible: bool [N] with ``uids`` [N], or integer ids [K], or a set of ids
        pose_c2w: [4, 4] camera-to-world of this frame
        median_depth_m: median valid depth of this frame; when it is not finite or <= 0
            (no valid depth) the translation rule is skipped
        uncovered: share of the frame's pixels with depth where the map renders nothing:
            the view has moved on to surfaces the map lacks (the Gaussians the view touches
            can still overlap the last keyframe's well, since new surface has none)
        """
        ids = _as_ids(visible, uids)
        centre = _camera_centre(pose_c2w)
        if self._last_index is None:
            self._commit(frame_index, ids, centre)
            return KeyframeDecision(True, "first", float("nan"), float("nan"), 0.0)
        if frame_index <= self._last_index:
            raise ValueError(
                f"KeyframeSelector: frame_index {frame_index} is not after the last keyframe {self._last_index}"
            )
        iou, oc = covisibility(ids, self._last_ids)
        translation_m = float(np.linalg.norm(centre - self._last_centre))
        reasons = []
        if iou < self.iou_max and oc > self.oc_min:
            reasons.append("covisibility")
        if np.isfinite(median_depth_m) and median_depth_m > 0 and translation_m > self.translation_frac * median_depth_m:
            reasons.append("translation")
        if frame_index - self._last_index >= self.max_gap:
            reasons.append("max_gap")
        if uncovered > self.max_uncovered:
            reasons.append("uncovered")
        if reasons:
            self._commit(frame_index, ids, centre)
        return KeyframeDecision(bool(reasons), "+".join(reasons) or "none", iou, oc, translation_m)

    def _commit(self, frame_index: int, ids: Tensor, centre: np.ndarray) -> None:
        self._last_index = int(frame_index)
        self._last_ids = ids
        self._last_centre = centre
