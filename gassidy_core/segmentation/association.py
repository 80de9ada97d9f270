"""Persistent ids for sources that have none: frame-to-frame association by mask IoU and
class, solved as an assignment problem (Hungarian, scipy's linear_sum_assignment).

A detection is matched to a track by the IoU of its mask with the track's mask where the
track is expected to be now:

- Motion. A track seen at least twice is predicted by moving its last mask by the
  displacement of its bounding-box centre between its last two observations (per frame,
  times the frames since it was last seen, at most ``max_predict`` frames, so a lost
  track's prediction does not run away; what leaves the frame is cut off, nothing wraps
  around). A track seen once is expected where it was. A pair's IoU is the larger of the
  IoU with the predicted mask and with the last mask as it was, so a person who stops, or
  whose box centre jitters as the frame edge cuts it, still matches where it stood.
- Class. A detection of the track's class (its reported class or its last observed one)
  matches at IoU >= ``iou_threshold``; of another class only at IoU >= ``cross_class_iou``
  (higher), and the switch adds ``class_switch_cost`` to the pair's cost, so the same mask
  labelled person in one frame and chair or couch in the next (a detector's class flip)
  keeps its id, and an overlapping detection of the track's own class is preferred.
- Occlusion. A track not seen for up to ``max_age`` frames (default 30: about 1 s at the
  30 Hz of TUM and BONN) stays matchable; after that it is dropped and a reappearance gets
  a new id. A track lost with its last box mostly inside the box (grown by a few pixels)
  of a track of its class seen in that frame went behind that one, its occluder. While
  the occluder is in view, a detection of the lost track's class that no track claimed
  and that comes out from behind the occluder (its box touches the occluder's, its mask
  is mostly not the occluder's) takes the lost track's id, the nearest such track first.
  People walking past each other in front of a camera are hidden this way, and the hidden
  one comes out on the other side, where no mask overlap can find it. An object hidden by
  one of another class (a chair behind a person walking past) is left to the overlap
  test: it most often stays where it was, and a newcomer beside the occluder is another
  object.
- Duplicates. A detector sometimes reports one object twice in a frame (the whole and a
  part). Of two tracks seen in one frame whose masks cover each other by
  ``duplicate_share`` of the smaller, with a class in common, the younger (if seen at most
  a few times: two established tracks that overlap are two objects, e.g. crossing) is the
  older's duplicate: when it is matched in a frame where the older is not, it takes the
  older's id and the older's track ends, so the object's id goes on with whichever of the
  two masks the detector keeps.

The class an output instance reports is its track's majority class: the class it was
observed with most often (a tie keeps the class it had), not the detection's class of
this frame. An id then keeps one class through a detector's occasional flips, which is
what its consumers store: a mask folder holds one class per id (the latest written,
precompute.py) and the SLAM keeps one name per id for its per-class metrics (its
decisions never depend on class names). With the detection's class, a flip at an id's
last frame would name it, and the mask folder's writer would warn at every flip.

Ids are never reused. The result depends only on the frames' instances and their order
(no randomness, no timing). ``MaskAssociator.options()`` (with ``ASSOCIATION_VERSION``)
goes into the record of a mask cache made through it (mask_cache.py), so a cache made by
another version or with other parameters is made again.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from gassidy_core.segmentation.base import Instance, Segmenter

#: Incremented whenever the association's ids for the same detections change.
ASSOCIATION_VERSION = 2

#: The defaults of MaskAssociator's parameters (the factory and the cache record use them).
DEFAULTS: dict[str, Any] = {
    "iou_threshold": 0.3,
    "cross_class_iou": 0.5,
    "class_switch_cost": 0.1,
    "max_age": 30,
    "max_predict": 3,
    "occlusion_handoff": True,
    "duplicate_share": 0.8,
}

Box = tuple[int, int, int, int]   # (y0, y1, x0, x1), half-open
_EMPTY: Box = (0, 0, 0, 0)
#: A lost track went behind a visible one when this share of its last box is inside the
#: visible one's box grown by _HANDOFF_MARGIN pixels; a detection comes out from behind
#: the occluder when its box touches the occluder's grown box ...
_OCCLUDED_SHARE = 0.5
_HANDOFF_MARGIN = 8
#: ... and it is not a part of the occluder: at most this share of its mask is the occluder's.
_PART_SHARE = 0.8
#: Only a track seen at most this many times can be found to be another's duplicate.
_DUPLICATE_YOUNG = 5


def mask_bbox(mask: np.ndarray) -> Box:
    """(y0, y1, x0, x1) half-open bounding box of a bool mask; (0, 0, 0, 0) when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return _EMPTY
    cols = np.flatnonzero(mask[rows[0]:rows[-1] + 1].any(axis=0))
    return (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)


def shift_mask(mask: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``mask`` moved by (dy, dx) pixels (down, right): a slice of it copied into a zero
    array, so what leaves the frame is lost and nothing wraps around (unlike np.roll)."""
    h, w = mask.shape[:2]
    out = np.zeros_like(mask)
    if abs(dy) >= h or abs(dx) >= w:
        return out
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
        mask[max(-dy, 0):h - max(dy, 0), max(-dx, 0):w - max(dx, 0)]
    return out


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


def _inter(a: Box, b: Box) -> Box:
    y0, y1, x0, x1 = max(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), min(a[3], b[3])
    return (y0, y1, x0, x1) if y1 > y0 and x1 > x0 else _EMPTY


def _area(b: Box) -> int:
    return (b[1] - b[0]) * (b[3] - b[2])


def _centre(b: Box) -> np.ndarray:
    """(y, x) centre of a box."""
    return np.array([(b[0] + b[1]) / 2.0, (b[2] + b[3]) / 2.0])


@dataclass
class _Placed:
    """A mask given as its crop and where the crop lies in the frame (possibly partly
    outside it, for a predicted mask); ``box`` is the part inside the frame."""

    crop: np.ndarray
    y: int
    x: int
    box: Box
    area: int

    @staticmethod
    def at(crop: np.ndarray, y: int, x: int, h: int, w: int) -> "_Placed":
        """``crop`` with its top-left pixel at (y, x) of an [h, w] frame."""
        box = _inter((y, y + crop.shape[0], x, x + crop.shape[1]), (0, h, 0, w))
        area = 0 if box == _EMPTY else int(np.count_nonzero(crop[box[0] - y:box[1] - y, box[2] - x:box[3] - x]))
        return _Placed(crop, y, x, box, area)

    def window(self, b: Box) -> np.ndarray:
        """The crop's pixels over frame box ``b`` (inside ``self.box``)."""
        return self.crop[b[0] - self.y:b[1] - self.y, b[2] - self.x:b[3] - self.x]


def _overlap(a: _Placed, b: _Placed) -> int:
    r = _inter(a.box, b.box)
    if r == _EMPTY:
        return 0
    return int(np.count_nonzero(a.window(r) & b.window(r)))


def _iou(a: _Placed, b: _Placed) -> float:
    inter = _overlap(a, b)
    union = a.area + b.area - inter
    return inter / union if union > 0 else 0.0


@dataclass
class _Track:
    id: int
    class_name: str                  # the reported (majority) class
    last_class: str                  # the class of the last detection
    mask: _Placed                    # the last mask, as a crop of its box
    last_seen: int
    counts: dict[str, int] = field(default_factory=dict)
    velocity: np.ndarray | None = None   # (dy, dx) of the box centre per frame, last two observations
    occluder: int | None = None          # while lost: the id of the track it went behind
    parent: int | None = None            # the id of the track it is a duplicate of

    def observe(self, class_name: str, mask: _Placed, frame: int) -> None:
        if frame > self.last_seen:
            self.velocity = (_centre(mask.box) - _centre(self.mask.box)) / float(frame - self.last_seen)
        self.mask, self.last_seen, self.last_class, self.occluder = mask, frame, class_name, None
        self.count(class_name, 1)

    def count(self, class_name: str, n: int) -> None:
        self.counts[class_name] = self.counts.get(class_name, 0) + n
        if self.counts[class_name] > self.counts.get(self.class_name, 0):
            self.class_name = class_name

    def matches_class(self, class_name: str) -> bool:
        return class_name in (self.class_name, self.last_class)

    def predicted(self, frame: int, max_predict: int, h: int, w: int) -> _Placed | None:
        """The last mask moved to where the track is expected at ``frame``; None when it
        is expected where it was."""
        if self.velocity is None or max_predict == 0:
            return None
        dy, dx = np.rint(self.velocity * min(frame - self.last_seen, max_predict))
        if dy == 0 and dx == 0:
            return None
        m = self.mask
        return _Placed.at(m.crop, m.y + int(dy), m.x + int(dx), h, w)


class MaskAssociator:
    """Stateful frame-to-frame association (module docstring). ``update(instances)``
    returns copies of the instances, in their order, with persistent ids (the incoming
    ids are ignored) and the class of their track (its majority class).

    ``iou_threshold``: the least IoU of a same-class match; ``cross_class_iou``: of a match
    across classes (taken as ``iou_threshold`` when lower; 1.0 allows only identical
    masks); ``class_switch_cost``: added to such a pair's cost; ``max_age``: frames a track
    stays matchable unseen; ``max_predict``: at most this many frames of motion are
    extrapolated (0: no prediction, the last mask only); ``occlusion_handoff``: the id of a
    track lost behind another goes to a detection coming out from behind that one;
    ``duplicate_share``: how much two masks of a frame must cover each other for the
    younger track to be a duplicate (above 1: never)."""

    def __init__(self, iou_threshold: float = DEFAULTS["iou_threshold"], max_age: int = DEFAULTS["max_age"], *,
                 cross_class_iou: float = DEFAULTS["cross_class_iou"],
                 class_switch_cost: float = DEFAULTS["class_switch_cost"],
                 max_predict: int = DEFAULTS["max_predict"],
                 occlusion_handoff: bool = DEFAULTS["occlusion_handoff"],
                 duplicate_share: float = DEFAULTS["duplicate_share"]):
        if not 0.0 < iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must be in (0, 1], got {iou_threshold}")
        if not 0.0 < cross_class_iou <= 1.0:
            raise ValueError(f"cross_class_iou must be in (0, 1], got {cross_class_iou}")
        if class_switch_cost < 0:
            raise ValueError(f"class_switch_cost must be >= 0, got {class_switch_cost}")
        if max_age < 0:
            raise ValueError(f"max_age must be >= 0, got {max_age}")
        if max_predict < 0:
            raise ValueError(f"max_predict must be >= 0, got {max_predict}")
        if duplicate_share <= 0:
            raise ValueError(f"duplicate_share must be > 0, got {duplicate_share}")
        self.iou_threshold = float(iou_threshold)
        self.cross_class_iou = max(float(cross_class_iou), self.iou_threshold)   # never below it
        self.class_switch_cost = float(class_switch_cost)
        self.max_age = int(max_age)
        self.max_predict = int(max_predict)
        self.occlusion_handoff = bool(occlusion_handoff)
        self.duplicate_share = float(duplicate_share)
        self.tracks: list[_Track] = []
        self.next_id = 1
        self.frame = -1

    def options(self) -> dict[str, Any]:
        """What decides the ids: ``version`` (ASSOCIATION_VERSION) and the parameters."""
        return {"version": ASSOCIATION_VERSION, "iou_threshold": self.iou_threshold,
                "cross_class_iou": self.cross_class_iou, "class_switch_cost": self.class_switch_cost,
                "max_age": self.max_age, "max_predict": self.max_predict,
                "occlusion_handoff": self.occlusion_handoff, "duplicate_share": self.duplicate_share}

    def reset(self) -> None:
        """Forget the tracks (ids still never repeat)."""
        self.tracks = []

    def update(self, instances: list[Instance]) -> list[Instance]:
        self.frame += 1
        # Tracks unseen for more than max_age frames can no longer be matched.
        self.tracks = [t for t in self.tracks if self.frame - t.last_seen <= self.max_age + 1]
        if not instances:
            self._note_occluders()
            return []
        masks = [i.mask.astype(bool, copy=False) for i in instances]
        h, w = masks[0].shape[:2]
        dets = []
        for mk in masks:
            b = mask_bbox(mk)
            dets.append(_Placed.at(mk[b[0]:b[1], b[2]:b[3]], b[0], b[2], h, w))
        assigned: list[int | None] = [None] * len(instances)   # detection -> track index
        if self.tracks:
            self._match(instances, dets, assigned, h, w)
            if self.occlusion_handoff:
                self._hand_off(instances, dets, assigned, h, w)
        for k, c in enumerate(assigned):
            if c is not None:
                self.tracks[c].observe(instances[k].class_name, dets[k], self.frame)
        for k, inst in enumerate(instances):
            if assigned[k] is None:
                assigned[k] = len(self.tracks)
                self.tracks.append(_Track(self.next_id, inst.class_name, inst.class_name, dets[k], self.frame,
                                          {inst.class_name: 1}))
                self.next_id += 1
        self._duplicates(sorted(assigned), dets, assigned)
        out = [replace(inst, id=self.tracks[c].id, class_name=self.tracks[c].class_name, mask=mask)
               for inst, mask, c in zip(instances, masks, assigned)]
        self._note_occluders()
        return out

    # -- the stages of a frame ------------------------------------------------------------
    def _match(self, instances, dets: list[_Placed], assigned: list, h: int, w: int) -> None:
        """Stage 1: the assignment by IoU (with the predicted and the last mask) and class."""
        n, m = len(dets), len(self.tracks)
        views: list[tuple[int, _Placed]] = []     # (track index, its last or predicted mask)
        for j, t in enumerate(self.tracks):
            views.append((j, t.mask))
            pred = t.predicted(self.frame, self.max_predict, h, w)
            if pred is not None and pred.box != _EMPTY:
                views.append((j, pred))
        # Pixels are counted only for pairs whose boxes allow the least IoU that can
        # match: IoU <= m / (a + b - m), m = min(box intersection, a, b).
        db = np.array([d.box for d in dets], dtype=np.int64).reshape(n, 4)
        vb = np.array([v.box for _, v in views], dtype=np.int64).reshape(len(views), 4)
        da = np.array([d.area for d in dets], dtype=np.float64)[:, None]
        va = np.array([v.area for _, v in views], dtype=np.float64)[None, :]
        iy = np.minimum(db[:, None, 1], vb[None, :, 1]) - np.maximum(db[:, None, 0], vb[None, :, 0])
        ix = np.minimum(db[:, None, 3], vb[None, :, 3]) - np.maximum(db[:, None, 2], vb[None, :, 2])
        most = np.minimum(np.clip(iy, 0, None) * np.clip(ix, 0, None), np.minimum(da, va))
        bound = np.divide(most, da + va - most, out=np.zeros_like(most), where=most > 0)
        iou = np.zeros((n, m))
        for i, v in zip(*np.nonzero(bound >= self.iou_threshold)):
            j, view = views[v]
            iou[i, j] = max(iou[i, j], _iou(view, dets[i]))
        same = np.array([[t.matches_class(i.class_name) for t in self.tracks] for i in instances])
        ok = np.where(same, iou >= self.iou_threshold, iou >= self.cross_class_iou)
        if not ok.any():
            return
        # The higher IoU first, then the same class; among equal costs the more recently seen track.
        age = np.array([self.frame - t.last_seen for t in self.tracks], dtype=np.float64)
        cost = np.where(ok, -iou + self.class_switch_cost * ~same + 1e-6 * age[None, :], 1e3)
        for r, c in zip(*linear_sum_assignment(cost)):
            if ok[r, c]:
                assigned[r] = int(c)

    def _hand_off(self, instances, dets: list[_Placed], assigned: list, h: int, w: int) -> None:
        """Stage 2: a detection no track claimed that comes out from behind a track seen
        now takes the id of a lost track of its class that went behind that one."""
        where = {self.tracks[c].id: k for k, c in enumerate(assigned) if c is not None}
        taken = {c for c in assigned if c is not None}
        lost = [j for j, t in enumerate(self.tracks) if j not in taken and t.occluder in where]
        free = [k for k, c in enumerate(assigned) if c is None]
        if not lost or not free:
            return
        diag = float(np.hypot(h, w))
        cost = np.full((len(free), len(lost)), 1e3)
        for a, k in enumerate(free):
            d = dets[k]
            for b, j in enumerate(lost):
                t = self.tracks[j]
                if not t.matches_class(instances[k].class_name):
                    continue
                o = dets[where[t.occluder]]
                g = _HANDOFF_MARGIN
                grown = (o.box[0] - g, o.box[1] + g, o.box[2] - g, o.box[3] + g)
                if _inter(d.box, grown) == _EMPTY or _overlap(d, o) > _PART_SHARE * d.area:
                    continue   # not next to the occluder, or mostly the occluder itself
                dist = float(np.abs(_centre(d.box) - _centre(t.mask.box)).sum()) / diag
                cost[a, b] = dist + 1e-6 * (self.frame - t.last_seen)
        for r, c in zip(*linear_sum_assignment(cost)):
            if cost[r, c] < 1e3:
                assigned[free[r]] = lost[c]

    def _duplicates(self, seen: list[int], dets: list[_Placed], assigned: list) -> None:
        """Of two tracks seen in this frame whose masks cover each other (``duplicate_share``
        of the smaller) with a class in common, the younger is the older's duplicate; one
        seen beside its parent stays a duplicate only while the masks cover each other. A
        duplicate seen in a frame where its parent is not takes the parent's id."""
        det_of = {c: k for k, c in enumerate(assigned)}

        def cover(i: int, j: int) -> bool:
            a, b = dets[det_of[i]], dets[det_of[j]]
            return _overlap(a, b) >= self.duplicate_share * min(a.area, b.area) > 0

        by_id = {t.id: j for j, t in enumerate(self.tracks)}
        for j in seen:
            t = self.tracks[j]
            p = by_id.get(t.parent) if t.parent is not None else None
            if p is None or (p in det_of and not cover(j, p)):
                t.parent = None
        for x, i in enumerate(seen):
            for j in seen[x + 1:]:
                ti, tj = self.tracks[i], self.tracks[j]
                old, young = (ti, tj) if ti.id < tj.id else (tj, ti)
                if (young.parent is None and sum(young.counts.values()) <= _DUPLICATE_YOUNG
                        and young.matches_class(old.last_class) and cover(i, j)):
                    young.parent = old.id
        gone: set[int] = set()
        for j in seen:
            t = self.tracks[j]
            p = by_id.get(t.parent) if t.parent is not None else None
            if p is None or p in det_of or p in gone:
                continue
            parent = self.tracks[p]
            merged = dict(parent.counts)
            for name, n in t.counts.items():
                merged[name] = merged.get(name, 0) + n
            t.counts, t.class_name = merged, parent.class_name   # the id keeps its class ...
            for name, n in merged.items():                       # ... unless outvoted
                if n > merged[t.class_name]:
                    t.class_name = name
            old = t.id
            t.id, t.parent = parent.id, None
            for other in self.tracks:
                if other.occluder == old:
                    other.occluder = t.id
                if other.parent == old:
                    other.parent = t.id
            gone.add(p)
        if gone:
            index = {j: i for i, j in enumerate(j for j in range(len(self.tracks)) if j not in gone)}
            for k, c in enumerate(assigned):
                assigned[k] = index[c]
            self.tracks = [t for j, t in enumerate(self.tracks) if j not in gone]

    def _note_occluders(self) -> None:
        """A track lost in this frame whose last box lies mostly inside the box of a track
        seen now went behind that one."""
        g = _HANDOFF_MARGIN
        visible = [(t, (t.mask.box[0] - g, t.mask.box[1] + g, t.mask.box[2] - g, t.mask.box[3] + g))
                   for t in self.tracks if t.last_seen == self.frame]
        for t in self.tracks:
            if t.last_seen != self.frame - 1:
                continue
            area = max(_area(t.mask.box), 1)
            best, share = None, _OCCLUDED_SHARE
            for o, grown in visible:
                if not o.matches_class(t.class_name):
                    continue
                s = _area(_inter(t.mask.box, grown)) / area
                if s >= share:
                    best, share = o.id, s
            t.occluder = best


class TrackingSegmenter(Segmenter):
    """Wraps a segmenter whose ids are not persistent and gives its instances persistent ids
    by mask-IoU + class association (``MaskAssociator``; ``options``: its other keyword
    arguments)."""

    def __init__(self, inner: Segmenter, iou_threshold: float = DEFAULTS["iou_threshold"],
                 max_age: int = DEFAULTS["max_age"], **options):
        self.inner = inner
        self.associator = MaskAssociator(iou_threshold=iou_threshold, max_age=max_age, **options)

    def segment(self, frame) -> list[Instance]:
        return self.associator.update(self.inner.segment(frame))

    def close(self) -> None:
        self.inner.close()
