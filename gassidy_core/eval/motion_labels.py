"""Moving / still labels of the objects of a real sequence, from its ground-truth camera
poses and depth alone (no annotation needed).

Per frame and object: the object's mask is eroded by ``erode_px`` pixels (its edges bleed
onto the background behind it, whose depth would count as the object), its pixels with
valid depth are back-projected with the intrinsics, moved into the world by the frame's
ground-truth camera-to-world pose, and their component-wise median is the object's world
point in that frame. Its speed in frame ``t`` is the least-squares slope of that point
against the frame timestamps over the frames ``t - window .. t + window`` of the
processed sequence in which the same id has a point; the object moves in frame ``t``
when that speed exceeds ``speed_threshold_mps`` (0.5 m/s: a walking person goes 1-1.5 m/s,
one standing still sways by centimetres).

No label (``moving`` None), never "still", when the frame has no ground-truth pose, the
eroded mask has fewer than ``min_pixels`` valid-depth pixels, or no other frame within
the window has a point of the same id.

Furniture: the classes in :data:`FURNITURE_CLASSES` (chairs, tables, screens, keyboards
...) do not move in the sequences these labels are made for (BONN crowd, TUM fr1), so
they are labelled still in every frame whatever their point does; their speed is still
estimated and reported, which shows how much a static object's point jitters (masks
that change shape, depth noise, the ground truth's own error).

The ground-truth pose must be the one the ATE is computed against (for BONN, the
marker poses converted to camera poses by :func:`gassidy_core.data.bonn.marker_to_camera`):
the datasets hand out exactly that pose as ``Frame.gt_pose_c2w``.

    labeller = MotionLabeller()
    for frame, instances in frames_and_instances:
        labeller.add(frame.index, frame.timestamp, frame.gt_pose_c2w, frame.depth_m, frame.intrinsics,
                     instances)
    labels = labeller.labels()          # {frame: {id: MotionLabel}}

numpy only; a 150-frame sequence at 320x240 takes well under a second.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "FURNITURE_CLASSES", "SPEED_THRESHOLD_MPS", "WINDOW_FRAMES", "ERODE_PX", "MIN_PIXELS",
    "MotionLabel", "ObjectPoint", "MotionLabeller", "LabelFrame", "erode_mask", "object_point", "motion_labels",
]

#: COCO classes that never move in these sequences: furniture, fixtures and screens
#: (the monitor-like COCO classes are "tv" and "laptop"). Always labelled still.
FURNITURE_CLASSES: frozenset[str] = frozenset({
    "chair", "couch", "bench", "dining table", "bed", "potted plant", "tv", "laptop", "keyboard", "mouse",
    "book", "refrigerator", "microwave", "oven", "toaster", "sink", "toilet",
})
SPEED_THRESHOLD_MPS = 0.5   # above: moving
WINDOW_FRAMES = 3           # speed from the frames t - 3 .. t + 3
ERODE_PX = 3                # mask erosion before back-projection (pixels of the processed frame)
MIN_PIXELS = 50             # valid-depth pixels the eroded mask needs for a point

# why a label is what it is
SPEED = "speed"             # moving or still by its speed
FURNITURE = "furniture"     # still by its class
NO_POSE = "no ground-truth pose"
FEW_PIXELS = "too few valid pixels"
NO_NEIGHBOURS = "no neighbours in the window"


@dataclass(frozen=True)
class ObjectPoint:
    """One object in one frame, reduced to its median world point."""

    frame: int
    timestamp: float
    id: int
    class_name: str
    point_w: np.ndarray | None    # [3] metres, world frame; None: no pose or too few pixels
    n_pixels: int                 # valid-depth pixels of the eroded mask
    why_none: str = ""            # NO_POSE / FEW_PIXELS when point_w is None


@dataclass(frozen=True)
class MotionLabel:
    """The label of one (frame, object). ``moving``: True / False, or None for no label;
    ``why``: "speed", "furniture", or the reason there is no label; ``speed_mps``: the
    estimated speed (also for furniture), None when it could not be estimated."""

    frame: int
    id: int
    class_name: str
    moving: bool | None
    why: str
    speed_mps: float | None
    n_pixels: int
    neighbours: int               # other frames in the window with a point of this id

    @property
    def state(self) -> str | None:
        """"moving", "still" or None."""
        return None if self.moving is None else ("moving" if self.moving else "still")


@dataclass
class LabelFrame:
    """One frame's input to :func:`motion_labels`. ``instances``: objects with ``id``,
    ``class_name`` and ``mask`` (bool [H, W] at the depth's resolution), e.g.
    :class:`gassidy_core.segmentation.base.Instance`, or (id, class name, mask) tuples."""

    frame: int
    timestamp: float
    pose_c2w: np.ndarray | None   # [4, 4] ground truth, camera-to-world; None: none at this time
    depth_m: np.ndarray           # [H, W] metres, 0 / NaN = invalid
    intrinsics: Any               # gassidy_core.camera.Intrinsics (fx, fy, cx, cy) of the depth image
    instances: Sequence[Any]


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _erode_box(mask: np.ndarray, box: tuple[int, int, int, int], r: int) -> np.ndarray:
    """The erosion (see :func:`erode_mask`) of ``mask`` inside its bounding box ``box``
    (r0, r1, c0, c1): every pixel outside the box is not mask, and the box's sides that
    lie on the image border do not erode."""
    r0, r1, c0, c1 = box
    sub = mask[r0:r1, c0:c1]
    H, W = mask.shape
    pads = [(r if r0 == 0 else 0, r if r1 == H else 0), (r if c0 == 0 else 0, r if c1 == W else 0)]
    padded = np.pad(sub, pads, constant_values=True)    # beyond the image border: as if mask
    padded = np.pad(padded, [(r - a, r - b) for a, b in pads], constant_values=False)  # beyond the box: not
    holes = np.zeros((padded.shape[0] + 1, padded.shape[1] + 1), dtype=np.int32)
    holes[1:, 1:] = np.cumsum(np.cumsum(~padded, axis=0, dtype=np.int32), axis=1)
    k = 2 * r + 1
    h, w = sub.shape
    count = holes[k:k + h, k:k + w] - holes[:h, k:k + w] - holes[k:k + h, :w] + holes[:h, :w]
    return (count == 0) & sub


def erode_mask(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """bool [H, W]: the pixels of ``mask`` whose (2r+1)x(2r+1) square lies inside it. The
    image border does not erode (an object cut by the border keeps its edge there), as
    ``cv2.erode`` with a square kernel and its default border."""
    mask = np.asarray(mask, dtype=bool)
    r = int(radius_px)
    box = _bbox(mask)
    if r <= 0 or box is None:
        return mask.copy()
    out = np.zeros_like(mask)
    r0, r1, c0, c1 = box
    out[r0:r1, c0:c1] = _erode_box(mask, box, r)
    return out


def object_point(mask: np.ndarray, depth_m: np.ndarray, intrinsics: Any, pose_c2w: np.ndarray | None, *,
                 erode_px: int = ERODE_PX, min_pixels: int = MIN_PIXELS) -> tuple[np.ndarray | None, int, str]:
    """(median world point [3] or None, valid pixels of the eroded mask, why None or "").

    ``mask``: bool [H, W] at the depth's resolution; ``depth_m``: [H, W] metres;
    ``intrinsics``: fx, fy, cx, cy of that image (pixel column u at x = u, as
    :mod:`gassidy_core.camera`); ``pose_c2w``: [4, 4] or None."""
    depth = np.asarray(depth_m)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != depth.shape:
        raise ValueError(f"mask of shape {mask.shape} does not match the depth image's {depth.shape}")
    box = _bbox(mask)
    if box is None:
        return None, 0, NO_POSE if pose_c2w is None else FEW_PIXELS
    r0, r1, c0, c1 = box
    inner = _erode_box(mask, box, int(erode_px)) if erode_px > 0 else mask[r0:r1, c0:c1]
    vs, us = np.nonzero(inner)
    z = depth[r0:r1, c0:c1][vs, us].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    n = int(ok.sum())
    if pose_c2w is None:
        return None, n, NO_POSE
    if n < max(int(min_pixels), 1):
        return None, n, FEW_PIXELS
    z, us, vs = z[ok], us[ok] + c0, vs[ok] + r0
    pts = np.stack([(us - intrinsics.cx) / intrinsics.fx * z, (vs - intrinsics.cy) / intrinsics.fy * z, z], axis=1)
    pose = np.asarray(pose_c2w, dtype=np.float64)
    world = pts @ pose[:3, :3].T + pose[:3, 3]
    return np.median(world, axis=0), n, ""


def _instance_fields(inst: Any) -> tuple[int, str, np.ndarray]:
    if isinstance(inst, tuple):
        oid, name, mask = inst
        return int(oid), str(name), mask
    return int(inst.id), str(inst.class_name), inst.mask


class MotionLabeller:
    """Collects each frame's object points (:meth:`add`, cheap: one erosion and one median
    per object) and labels them once the whole sequence is in (:meth:`labels`), since a
    frame's speed needs the frames after it. Options as in the module docstring."""

    def __init__(self, *, speed_threshold_mps: float = SPEED_THRESHOLD_MPS, window: int = WINDOW_FRAMES,
                 erode_px: int = ERODE_PX, min_pixels: int = MIN_PIXELS,
                 furniture: Iterable[str] = FURNITURE_CLASSES) -> None:
        if not speed_threshold_mps > 0:
            raise ValueError(f"speed_threshold_mps must be > 0, got {speed_threshold_mps!r}")
        if int(window) != window or window < 1:
            raise ValueError(f"window must be an integer >= 1, got {window!r}")
        self.speed_threshold_mps = float(speed_threshold_mps)
        self.window = int(window)
        self.erode_px = int(erode_px)
        self.min_pixels = int(min_pixels)
        self.furniture = frozenset(furniture)
        self.points: list[ObjectPoint] = []
        self.frames: list[int] = []

    def options(self) -> dict[str, Any]:
        return {"speed_threshold_mps": self.speed_threshold_mps, "window_frames": self.window,
                "erode_px": self.erode_px, "min_pixels": self.min_pixels}

    def add(self, frame: int, timestamp: float, pose_c2w: np.ndarray | None, depth_m: np.ndarray, intrinsics: Any,
            instances: Iterable[Any]) -> list[ObjectPoint]:
        """One frame: its index in the processed sequence, rgb timestamp (s), ground-truth
        pose (or None), depth (metres), intrinsics and objects (see :class:`LabelFrame`)."""
        added = []
        for inst in instances or ():
            oid, name, mask = _instance_fields(inst)
            point, n, why = object_point(mask, depth_m, intrinsics, pose_c2w, erode_px=self.erode_px,
                                         min_pixels=self.min_pixels)
            added.append(ObjectPoint(int(frame), float(timestamp), oid, name, point, n, why))
        self.points.extend(added)
        self.frames.append(int(frame))
        return added

    def labels(self) -> dict[int, dict[int, MotionLabel]]:
        """{frame: {id: MotionLabel}} for every (frame, object) added."""
        by_id: dict[int, list[ObjectPoint]] = {}
        for p in self.points:
            by_id.setdefault(p.id, []).append(p)
        out: dict[int, dict[int, MotionLabel]] = {f: {} for f in self.frames}
        for oid, pts in by_id.items():
            pts = sorted(pts, key=lambda p: p.frame)
            have = [p for p in pts if p.point_w is not None]
            frames = np.array([p.frame for p in have], dtype=np.int64)
            for p in pts:
                speed, neighbours = None, 0
                if p.point_w is not None:
                    lo, hi = np.searchsorted(frames, [p.frame - self.window, p.frame + self.window + 1])
                    near = have[lo:hi]
                    neighbours = len(near) - 1
                    speed = _speed(near)
                furniture = p.class_name in self.furniture
                if furniture:
                    moving, why = False, FURNITURE
                elif p.point_w is None:
                    moving, why = None, p.why_none
                elif speed is None:
                    moving, why = None, NO_NEIGHBOURS
                else:
                    moving, why = bool(speed > self.speed_threshold_mps), SPEED
                out.setdefault(p.frame, {})[oid] = MotionLabel(p.frame, oid, p.class_name, moving, why, speed,
                                                               p.n_pixels, neighbours)
        return out


def _speed(points: Sequence[ObjectPoint]) -> float | None:
    """|least-squares velocity| of the points against their timestamps; None with fewer
    than two distinct timestamps."""
    if len(points) < 2:
        return None
    t = np.array([p.timestamp for p in points], dtype=np.float64)
    x = np.stack([p.point_w for p in points])
    dt = t - t.mean()
    den = float(dt @ dt)
    if den <= 0:
        return None
    velocity = dt @ (x - x.mean(axis=0)) / den
    return float(np.linalg.norm(velocity))


def motion_labels(frames: Iterable[LabelFrame | Mapping[str, Any]], *,
                  speed_threshold_mps: float = SPEED_THRESHOLD_MPS, window: int = WINDOW_FRAMES,
                  erode_px: int = ERODE_PX, min_pixels: int = MIN_PIXELS) -> dict[int, dict[int, MotionLabel]]:
    """{frame: {id: MotionLabel}} of a whole sequence given frame by frame (each a
    :class:`LabelFrame` or a dict with its fields)."""
    labeller = MotionLabeller(speed_threshold_mps=speed_threshold_mps, window=window, erode_px=erode_px,
                              min_pixels=min_pixels)
    for f in frames:
        if isinstance(f, Mapping):
            f = LabelFrame(**f)
        labeller.add(f.frame, f.timestamp, f.pose_c2w, f.depth_m, f.intrinsics, f.instances)
    return labeller.labels()
