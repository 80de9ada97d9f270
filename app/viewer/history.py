"""The viewer's model of a run: what the SLAM core said, frame by frame, kept compactly.

The SLAM thread only ever touches :class:`EventInbox` (its callback appends to a deque and
returns); the viewer's update thread drains the inbox into a :class:`RunHistory`, which the
panels and the scene read. Nothing here imports viser, so all of it is tested without a
browser.

Memory bound. Per processed frame the history keeps a :class:`FrameRecord`: pose, λ, θ,
counts, timings and every object's decision and loss flow (as Python objects about
1.6 KB plus about 0.45 KB per object, loss flows of ~40 float32 values included:
2.1 KB a frame with two objects, measured with tracemalloc), for *every* frame of the run, so the frame slider can go
back to any of them. Images are kept only as small encoded thumbnails: the object-id
mask as PNG (about 0.5-3 KB at 240 px wide) for the last ``mask_frames`` frames
(default 5000), the observed RGB, rendered RGB and depth as JPEG (about 5-15 KB each)
for the last ``image_frames`` frames (default 300). With the defaults that is at most
about 15 MB of thumbnails, however long the run; older frames show their decisions and
loss flows without pictures. The map itself is never kept: only the latest
:class:`MapSnapshot` (one copy).
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gassidy_core.slam.events import (
    FrameProcessed,
    KeyframeAdded,
    KeyframePosesRefined,
    MapChanged,
    MapSnapshot,
    ObjectDecision,
    RunFinished,
    RunStarted,
)

__all__ = [
    "EventInbox", "FrameRecord", "ObjectRecord", "RunHistory", "align_ground_truth",
    "encode_jpeg", "encode_png", "decode_image", "IMAGE_FRAMES", "MASK_FRAMES",
]

IMAGE_FRAMES = 300   # frames whose RGB / rendered / depth thumbnails are kept (JPEG)
MASK_FRAMES = 5000   # frames whose object-id mask is kept (PNG)
JPEG_QUALITY = 80
KEYFRAME_RATE_WINDOW = 6  # keyframes the mapping rate of the status line is taken over


# ----------------------------------------------------------------------------- encoding


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """uint8 [h, w, 3] RGB or [h, w] grey -> JPEG bytes."""
    import cv2

    img = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


def encode_png(image: np.ndarray) -> bytes:
    """uint8 [h, w] -> PNG bytes (lossless: mask ids must survive exactly)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


def decode_image(data: bytes) -> np.ndarray:
    """JPEG / PNG bytes -> uint8 [h, w, 3] RGB or [h, w] for single-channel images."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("image bytes could not be decoded")
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- the inbox


class EventInbox:
    """The SLAM thread's only contact with the viewer: ``inbox(event)`` is an EventBus
    callback that stores the event and returns at once (no encoding, no viser call, no
    lock held for more than an append). Map snapshots replace each other: only the
    newest is worth drawing, and each is a full copy of the map."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: deque[tuple[float, Any]] = deque()
        self._snapshot: MapSnapshot | None = None
        self.has_new = threading.Event()   # set on every event: wakes the update thread early

    def __call__(self, event: Any) -> None:
        now = time.perf_counter()
        with self._lock:
            if isinstance(event, MapSnapshot):
                self._snapshot = event
            else:
                if isinstance(event, RunStarted):
                    self._snapshot = None   # an earlier run's map: the snapshot held is always this run's
                self._events.append((now, event))
        self.has_new.set()

    def drain(self) -> tuple[list[tuple[float, Any]], MapSnapshot | None]:
        """(arrival time, event) pairs since the last call, and the newest snapshot since the
        last RunStarted (or None)."""
        with self._lock:
            events, self._events = list(self._events), deque()
            snap, self._snapshot = self._snapshot, None
            self.has_new.clear()
        return events, snap


# ----------------------------------------------------------------------------- records


@dataclass
class ObjectRecord:
    id: int
    class_name: str
    p_dynamic: float          # NaN when the GMM had nothing to say
    dynamic_now: bool
    excluded: bool
    static_streak: int
    frames_until_return: int
    loss_flow: np.ndarray     # [K-1] float32
    depth_conflict: float = float("nan")  # share of its pixels in front of the map's surface; NaN: map not there
    dynamic_by: str = ""      # "flows", "depth", "flows+depth"; "" when static
    evidence_state: str = ""  # accumulated: "undecided", "static", "dynamic" ("" = the paper's lifecycle table)
    p_moving: float = float("nan")   # accumulated P(moving)
    llr_depth: float = float("nan")  # this frame's depth vote (NaN: none)
    llr_flows: float = float("nan")  # this frame's loss-flow vote (NaN: none)
    free_space: float = float("nan")  # share of its pixels where the frame free_space_gap back saw through (NaN: none)

    @classmethod
    def from_decision(cls, d: ObjectDecision) -> ObjectRecord:
        return cls(int(d.id), str(d.class_name), float(d.p_dynamic), bool(d.dynamic_now), bool(d.excluded),
                   int(d.static_streak), int(d.frames_until_return), np.asarray(d.loss_flow, np.float32),
                   float(d.depth_conflict), str(d.dynamic_by), str(d.state), float(d.p_moving),
                   float(d.llr_depth), float(d.llr_flows), float(d.free_space))

    @property
    def decision(self) -> str:
        """This frame's decision in words."""
        if self.dynamic_now:
            return f"dynamic ({self.dynamic_by})" if self.dynamic_by else "dynamic"
        if not any(math.isfinite(v) for v in (self.p_dynamic, self.depth_conflict, self.free_space)):
            return "unknown"
        return "static"

    @property
    def state(self) -> str:
        """The accumulated state in words."""
        if self.evidence_state == "undecided":
            return "excluded (undecided)"
        if self.evidence_state == "dynamic" or self.excluded:
            return "excluded (dynamic)"
        return "in use"


@dataclass
class FrameRecord:
    """One processed frame, compact (see the module docstring for the sizes)."""

    position: int             # 0-based position in this run's history (the slider value)
    frame: int                # the core's frame index
    timestamp: float
    pose_c2w: np.ndarray      # [4, 4] float64
    keyframe: bool
    lambda_a: float
    theta: float
    objects: list[ObjectRecord]
    background_loss_flow: np.ndarray  # [K-1] float32
    total_ms: float
    ate_cm_so_far: float | None
    n_gaussians: int
    n_keyframes: int
    flags: list[str]
    params_changed: list[str]
    arrival_s: float          # time.perf_counter() when the event reached the viewer
    rgb_jpeg: bytes | None = None
    rendered_jpeg: bytes | None = None
    depth_jpeg: bytes | None = None
    mask_png: bytes | None = None

    def image_bytes(self) -> int:
        return sum(len(b) for b in (self.rgb_jpeg, self.rendered_jpeg, self.depth_jpeg, self.mask_png) if b)


def align_ground_truth(gt_poses_c2w: np.ndarray, gt_timestamps: np.ndarray, first_timestamp: float,
                       first_pose_c2w: np.ndarray) -> np.ndarray:
    """Ground-truth poses [M, 4, 4] in the estimate's world.

    The estimate's world is the first processed camera; the ground truth's is its own. The
    ground-truth pose nearest in time to the first frame is mapped onto the first estimated
    pose: ``T = E_0 @ inv(G_k)``, ``G_i' = T @ G_i``. (Display only: the ATE in the status
    line is the core's, with its Umeyama alignment.)"""
    gt = np.asarray(gt_poses_c2w, np.float64)
    ts = np.asarray(gt_timestamps, np.float64)
    if gt.ndim != 3 or gt.shape[1:] != (4, 4) or len(ts) != len(gt) or len(gt) == 0:
        raise ValueError(f"ground truth: expected [M, 4, 4] poses with M timestamps, got {gt.shape} and {ts.shape}")
    k = int(np.argmin(np.abs(ts - float(first_timestamp))))
    T = np.asarray(first_pose_c2w, np.float64) @ np.linalg.inv(gt[k])
    return T[None] @ gt


@dataclass
class RunInfo:
    sequence: str = ""
    n_frames: int = 0
    has_ground_truth: bool = False
    intrinsics: dict[str, float] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)


class RunHistory:
    """Everything the viewer shows about the current run. Owned by the update thread
    (:meth:`ingest` and the readers are meant to be called from it; GUI callbacks read
    through :attr:`lock`)."""

    def __init__(self, image_frames: int = IMAGE_FRAMES, mask_frames: int = MASK_FRAMES) -> None:
        if image_frames < 1 or mask_frames < 1:
            raise ValueError(f"image_frames and mask_frames must be >= 1, got {image_frames}, {mask_frames}")
        self.image_frames, self.mask_frames = int(image_frames), int(mask_frames)
        self.lock = threading.RLock()
        self.generation = 0  # +1 on every RunStarted: the scene and panels start over
        self._reset()

    def _reset(self) -> None:
        self.info = RunInfo()
        self.frames: list[FrameRecord] = []
        self.keyframe_poses: list[np.ndarray] = []   # [4, 4] each, in keyframe order
        self.keyframe_maps: list[tuple[float, float]] = []  # (arrival s, mapping ms) of the last keyframes
        self._gt_raw: tuple[np.ndarray, np.ndarray] | None = None  # (timestamps, poses) as received
        self.gt_timestamps: np.ndarray | None = None
        self.gt_poses_c2w: np.ndarray | None = None  # aligned to the estimate once frame 0 is in
        self.finished: RunFinished | None = None
        self.snapshot: MapSnapshot | None = None
        self.n_gaussians = 0
        self.frames_lost = 0        # frames whose tracking was rejected (the last good pose stands)
        self.frames_recovered = 0   # frames tracked again after lost ones

    # ------------------------------------------------------------------ ingest

    def ingest(self, events: list[tuple[float, Any]], snapshot: MapSnapshot | None = None) -> set[str]:
        """Apply drained events; returns what changed: a subset of {"run", "frames",
        "keyframes", "map", "finished"} ("run": a new run started, start over)."""
        changed: set[str] = set()
        with self.lock:
            for arrival, event in events:
                if isinstance(event, RunStarted):
                    self._reset()
                    self.generation += 1
                    self.info = RunInfo(event.sequence, int(event.n_frames), bool(event.has_ground_truth),
                                        dict(event.intrinsics), dict(event.config))
                    if event.gt_poses_c2w is not None and event.gt_timestamps is not None \
                            and len(event.gt_poses_c2w):
                        self._gt_raw = (np.asarray(event.gt_timestamps, np.float64),
                                        np.asarray(event.gt_poses_c2w, np.float64))
                    changed = {"run"}
                elif isinstance(event, FrameProcessed):
                    self._add_frame(event, arrival)
                    changed.add("frames")
                elif isinstance(event, KeyframeAdded):
                    self.keyframe_poses.append(np.asarray(event.pose_c2w, np.float64).copy())
                    self.keyframe_maps = (self.keyframe_maps + [(float(arrival), float(event.mapping_ms))])[
                        -KEYFRAME_RATE_WINDOW:]
                    changed.add("keyframes")
                elif isinstance(event, KeyframePosesRefined):
                    if self._refine_poses(event):
                        changed.add("frames")
                elif isinstance(event, MapChanged):
                    self.n_gaussians = int(event.n_gaussians)
                elif isinstance(event, RunFinished):
                    self.finished = event
                    changed.add("finished")
            # The inbox drops a snapshot on RunStarted, so one that comes with a batch holding
            # RunStarted was made after it (the first frame's map can come before the frame).
            if snapshot is not None:
                self.snapshot = snapshot
                changed.add("map")
        return changed

    def _refine_poses(self, ev: KeyframePosesRefined) -> bool:
        """Mapping refined these keyframes' poses: their frames' trajectory points move."""
        refined = dict(zip(ev.frames, ev.poses_c2w))
        moved = False
        for rec in reversed(self.frames):   # the window's keyframes are recent: found early
            if rec.frame in refined:
                rec.pose_c2w = np.asarray(refined.pop(rec.frame), np.float64).copy()
                moved = True
            if not refined:
                break
        return moved

    def _add_frame(self, ev: FrameProcessed, arrival: float) -> None:
        rec = FrameRecord(
            position=len(self.frames), frame=int(ev.frame), timestamp=float(ev.timestamp),
            pose_c2w=np.asarray(ev.pose_c2w, np.float64).copy(), keyframe=bool(ev.keyframe),
            lambda_a=float(ev.lambda_a), theta=float(ev.theta),
            objects=[ObjectRecord.from_decision(o) for o in ev.objects],
            background_loss_flow=np.asarray(ev.background_loss_flow, np.float32),
            total_ms=float(ev.timing_ms.get("total", float("nan"))), ate_cm_so_far=ev.ate_cm_so_far,
            n_gaussians=int(ev.n_gaussians), n_keyframes=int(ev.n_keyframes), flags=list(ev.flags),
            params_changed=list(ev.params_changed), arrival_s=arrival)
        self.frames_lost += "tracking_rejected" in rec.flags
        self.frames_recovered += "recovered" in rec.flags
        img = ev.images
        if img is not None:
            if img.rgb is not None:
                rec.rgb_jpeg = encode_jpeg(img.rgb)
            if img.rendered is not None:
                rec.rendered_jpeg = encode_jpeg(img.rendered)
            if img.depth is not None:
                rec.depth_jpeg = encode_jpeg(img.depth)
            if img.mask_ids is not None:
                rec.mask_png = encode_png(img.mask_ids)
        self.frames.append(rec)
        self.n_gaussians = rec.n_gaussians
        # Enforce the bound: drop the pictures of frames that fell out of the windows.
        old = len(self.frames) - 1 - self.image_frames
        if old >= 0:
            o = self.frames[old]
            o.rgb_jpeg = o.rendered_jpeg = o.depth_jpeg = None
        old = len(self.frames) - 1 - self.mask_frames
        if old >= 0:
            self.frames[old].mask_png = None
        if self._gt_raw is not None and self.gt_poses_c2w is None:
            ts, poses = self._gt_raw
            self.gt_timestamps = ts
            self.gt_poses_c2w = align_ground_truth(poses, ts, rec.timestamp, rec.pose_c2w)

    # ------------------------------------------------------------------ readers

    @property
    def n_processed(self) -> int:
        return len(self.frames)

    def frame_at(self, position: int) -> FrameRecord | None:
        with self.lock:
            if not self.frames:
                return None
            return self.frames[min(max(int(position), 0), len(self.frames) - 1)]

    def estimated_positions(self) -> np.ndarray:
        """[n, 3] camera centres of the processed frames."""
        with self.lock:
            if not self.frames:
                return np.zeros((0, 3))
            return np.stack([f.pose_c2w[:3, 3] for f in self.frames])

    def gt_positions(self, until_timestamp: float | None = None) -> np.ndarray:
        """[m, 3] aligned ground-truth camera centres up to ``until_timestamp`` (all when None)."""
        with self.lock:
            if self.gt_poses_c2w is None or self.gt_timestamps is None:
                return np.zeros((0, 3))
            keep = np.ones(len(self.gt_timestamps), bool)
            if self.frames:
                keep &= self.gt_timestamps >= self.frames[0].timestamp - 1e-6
            if until_timestamp is not None:
                keep &= self.gt_timestamps <= until_timestamp + 1e-6
            return self.gt_poses_c2w[keep, :3, 3]

    def fps(self, window: int = 10) -> float | None:
        """SLAM frames per second over the last ``window`` frames, from the core's own per
        frame time (so a pause or a slow viewer does not change it)."""
        with self.lock:
            ms = [f.total_ms for f in self.frames[-window:] if math.isfinite(f.total_ms) and f.total_ms > 0]
        return 1000.0 / (sum(ms) / len(ms)) if ms else None

    def mapping_rate(self) -> tuple[float, float] | None:
        """(keyframes mapped per second, mean ms of mapping per keyframe) over the last
        ``KEYFRAME_RATE_WINDOW`` keyframes, the first (the map's initialisation) left out;
        None until two keyframes after the first have arrived."""
        with self.lock:
            maps = self.keyframe_maps[1:] if len(self.keyframe_poses) <= KEYFRAME_RATE_WINDOW else self.keyframe_maps
        if len(maps) < 2 or maps[-1][0] <= maps[0][0]:
            return None
        return (len(maps) - 1) / (maps[-1][0] - maps[0][0]), float(np.mean([ms for _, ms in maps]))

    def image_memory_bytes(self) -> int:
        with self.lock:
            return sum(f.image_bytes() for f in self.frames)
