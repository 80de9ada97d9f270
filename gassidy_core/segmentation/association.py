"""Persistent ids for sources that have none: frame-to-frame association by mask IoU and
class, solved as an assignment problem (Hungarian, scipy's linear_sum_assignment).

Ids are never reused. An object not seen for up to ``max_age`` frames stays matchable
against its last mask; after that its track is dropped and a reappearance gets a new id.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from gassidy_core.segmentation.base import Instance, Segmenter


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) half-open bounding box of a bool mask; (0, 0, 0, 0) when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return (0, 0, 0, 0)
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)


def mask_iou_matrix(a: list[np.ndarray], b: list[np.ndarray], boxes_a=None, boxes_b=None) -> np.ndarray:
    """IoU of every mask in ``a`` with every mask in ``b`` (bool [H, W] each): [len(a), len(b)].

    Intersections are counted only inside overlapping bounding boxes (``boxes_*`` from
    ``mask_bbox``; computed when not given)."""
    out = np.zeros((len(a), len(b)), dtype=np.float64)
    if not a or not b:
        return out
    boxes_a = boxes_a or [mask_bbox(m) for m in a]
    boxes_b = boxes_b or [mask_bbox(m) for m in b]
    area_a = [int(np.count_nonzero(m[y0:y1, x0:x1])) for m, (y0, y1, x0, x1) in zip(a, boxes_a)]
    area_b = [int(np.count_nonzero(m[y0:y1, x0:x1])) for m, (y0, y1, x0, x1) in zip(b, boxes_b)]
    for i, (ma, ba) in enumerate(zip(a, boxes_a)):
        for j, (mb, bb) in enumerate(zip(b, boxes_b)):
            y0, y1 = max(ba[0], bb[0]), min(ba[1], bb[1])
            x0, x1 = max(ba[2], bb[2]), min(ba[3], bb[3])
            if y1 <= y0 or x1 <= x0:
                continue
            inter = int(np.count_nonzero(ma[y0:y1, x0:x1] & mb[y0:y1, x0:x1]))
            union = area_a[i] + area_b[j] - inter
            if union > 0:
                out[i, j] = inter / union
    return out


@dataclass
class _Track:
    id: int
    class_name: str
    mask: np.ndarray
    bbox: tuple[int, int, int, int]
    last_seen: int


class MaskAssociator:
    """Stateful frame-to-frame association. ``update(instances)`` returns copies of the
    instances with persistent ids (the incoming ids are ignored)."""

    def __init__(self, iou_threshold: float = 0.3, max_age: int = 30):
        if not 0.0 < iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must be in (0, 1], got {iou_threshold}")
        if max_age < 0:
            raise ValueError(f"max_age must be >= 0, got {max_age}")
        self.iou_threshold = float(iou_threshold)
        self.max_age = int(max_age)
        self.tracks: list[_Track] = []
        self.next_id = 1
        self.frame = -1

    def reset(self) -> None:
        """Forget the tracks (ids still never repeat)."""
        self.tracks = []

    def update(self, instances: list[Instance]) -> list[Instance]:
        self.frame += 1
        # Tracks unseen for more than max_age frames can no longer be matched.
        self.tracks = [t for t in self.tracks if self.frame - t.last_seen <= self.max_age + 1]
        n, m = len(instances), len(self.tracks)
        assigned: list[int | None] = [None] * n
        masks = [i.mask.astype(bool, copy=False) for i in instances]
        boxes = [mask_bbox(mk) for mk in masks]
        if n and m:
            iou = mask_iou_matrix(
                masks, [t.mask for t in self.tracks], boxes, [t.bbox for t in self.tracks]
            )
            same = np.array(
                [[i.class_name == t.class_name for t in self.tracks] for i in instances]
            )
            ok = same & (iou >= self.iou_threshold)
            # Prefer the higher IoU; among equal IoU, the more recently seen track.
            age = np.array([self.frame - t.last_seen for t in self.tracks], dtype=np.float64)
            cost = np.where(ok, -iou + 1e-6 * age[None, :], 1e3)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if ok[r, c]:
                    assigned[r] = c
        out: list[Instance] = []
        for k, inst in enumerate(instances):
            mask = masks[k]
            c = assigned[k]
            if c is None:
                track = _Track(self.next_id, inst.class_name, mask, boxes[k], self.frame)
                self.next_id += 1
                self.tracks.append(track)
            else:
                track = self.tracks[c]
                track.mask = mask
                track.bbox = boxes[k]
                track.last_seen = self.frame
            out.append(replace(inst, id=track.id, mask=mask))
        return out


class TrackingSegmenter(Segmenter):
    """Wraps a segmenter whose ids are not persistent and gives its instances persistent ids
    by mask-IoU + class association (see ``MaskAssociator``)."""

    def __init__(self, inner: Segmenter, iou_threshold: float = 0.3, max_age: int = 30):
        self.inner = inner
        self.associator = MaskAssociator(iou_threshold=iou_threshold, max_age=max_age)

    def segment(self, frame) -> list[Instance]:
        return self.associator.update(self.inner.segment(frame))

    def close(self) -> None:
        self.inner.close()
