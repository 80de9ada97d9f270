"""The typed events through which information leaves the SLAM core (docs/design.md §8).

The core publishes dataclasses on an :class:`EventBus`; the output writers
(``slam/outputs.py``) and the viewer subscribe. Nothing else reads the core's state, so
every field a consumer needs is here, with its unit. Events are plain data: numpy arrays
for poses and images, Python numbers and lists elsewhere; :func:`to_json` turns any of
them into a JSON-ready dict.

Callbacks run synchronously in the publishing thread, in subscription order. A consumer
that needs its own thread (the viewer) copies the event into its own queue. A callback
that raises is logged, recorded in :attr:`EventBus.failures` and unsubscribed: a broken
consumer must never stop the run.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import threading
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

__all__ = [
    "ObjectDecision",
    "FrameImages",
    "FrameProcessed",
    "KeyframeAdded",
    "KeyframePosesRefined",
    "MapChanged",
    "MapSnapshot",
    "RunStarted",
    "RunFinished",
    "Event",
    "EventBus",
    "to_json",
    "json_ready",
    "FLAGS",
]

log = logging.getLogger("gassidy.events")

#: The per-frame flags the core may raise (FrameProcessed.flags).
FLAGS = (
    "no_valid_depth",     # tracking fell back to the photometric loss (docs/design.md §9)
    "nonfinite_loss",     # a pose update was rejected because the loss was not finite
    "segmenter_failed",   # the frame was processed with no objects
    "tracking_not_converged",  # the fine phase hit its iteration cap
    "fine_rejected",      # the fine phase's pose was implausible; the coarse phase's stands
    "retried_from_previous",  # neither phase's pose from the guess was plausible; a fine phase from the
                          # previous pose was, and stands
    "tracking_rejected",  # no pose was plausible; the previous pose stands (no keyframe)
    "recovered",          # tracked again after one or more rejected frames
)


@dataclass
class ObjectDecision:
    """One object's dynamic decision in one frame (docs/design.md §4 steps 2-3)."""

    id: int                   # persistent instance id (never 0)
    class_name: str
    p_dynamic: float          # mean GMM posterior of the non-static component; NaN when unknown
    dynamic_now: bool         # judged dynamic this frame (p_dynamic > theta; with flows_and_depth, see dynamic_by)
    excluded: bool            # lifecycle: left out of tracking and mapping
    static_streak: int        # consecutive static classifications while excluded
    frames_until_return: int  # static frames still needed before it is used again (0 = in use)
    loss_flow: list[float]    # [K-1] dL_k = L_{k+1} - L_k over the coarse iterations
    depth_conflict: float = float("nan")  # share of its pixels in front of the map's surface (NaN: map not there)
    dynamic_by: str = ""      # what made it dynamic this frame: "flows", "depth", "flows+depth"; "" = static
    # The accumulated decision (dynamics.filter: evidence; gassidy_core.slam.evidence):
    state: str = ""           # "undecided", "static" or "dynamic" ("" without dynamic handling)
    p_moving: float = float("nan")   # sigmoid of the accumulated log-odds of moving
    llr_depth: float = float("nan")  # this frame's depth vote in [-1, 1] x weight (NaN: no evidence)
    llr_flows: float = float("nan")  # this frame's loss-flow vote (NaN: no evidence)
    evidence_frames: int = 0  # frames so far that brought evidence
    free_space: float = float("nan")  # share of its pixels where an earlier frame saw through (NaN: none)


@dataclass
class FrameImages:
    """Thumbnails for the viewer; any may be None. uint8 arrays."""

    rgb: np.ndarray | None = None        # [h, w, 3] observed colour
    rendered: np.ndarray | None = None   # [h, w, 3] rendered colour at the final pose
    depth: np.ndarray | None = None      # [h, w] rendered depth, colour-mapped to 0..255
    mask_ids: np.ndarray | None = None   # [h, w] object id per pixel, 0 = background (ids mod 256)


@dataclass
class FrameProcessed:
    """A frame is tracked (and, when a keyframe, handed to mapping)."""

    frame: int                       # index in the processed sequence
    timestamp: float                 # seconds
    pose_c2w: np.ndarray             # [4, 4] float64 camera-to-world estimate
    keyframe: bool
    lambda_a: float                  # photometric weight used this frame
    theta: float                     # dynamic threshold used this frame
    objects: list[ObjectDecision]
    background_loss_flow: list[float]  # [K-1]
    iterations: tuple[int, int]      # (coarse, fine) iterations run
    timing_ms: dict[str, float]      # stage name -> milliseconds
    flags: list[str] = field(default_factory=list)   # from FLAGS
    ate_cm_so_far: float | None = None  # running ATE RMSE when ground truth exists
    n_gaussians: int = 0
    n_keyframes: int = 0
    images: FrameImages | None = None
    params_changed: list[str] = field(default_factory=list)  # "section.key=value" applied from this frame
    threads: int = 0                 # OpenMP threads the tracker used (slam.threads)
    exposure: tuple[float, float] = (0.0, 0.0)  # (log gain a, bias b) tracked for the frame: it shows
                                     # exp(a) * the map's colour + b (tracking.exposure; else 0, 0)


@dataclass
class KeyframeAdded:
    """Mapping finished its update for a new keyframe."""

    frame: int
    keyframe_index: int        # 0-based count of keyframes
    pose_c2w: np.ndarray       # [4, 4] float64
    n_new_gaussians: int
    n_pruned: int              # Gaussians of dynamic objects removed on this keyframe
    mapping_ms: float = 0.0    # the mapping job's own time (on the mapping thread when threaded)


@dataclass
class KeyframePosesRefined:
    """Mapping refined these keyframes' poses with the map (``mapping.optimise_poses``):
    they replace the poses their frames were tracked at."""

    frames: list[int]             # frame indices (FrameProcessed.frame)
    poses_c2w: list[np.ndarray]   # each [4, 4] float64, the refined pose


@dataclass
class MapChanged:
    """The Gaussian count changed outside a keyframe update (opacity pruning, restart)."""

    n_gaussians: int
    reason: str


@dataclass
class MapSnapshot:
    """A copy of the Gaussian map for display, published after each keyframe's mapping
    (and after initialisation) when a consumer asked for it (``run_sequence(...,
    map_snapshots=True)``). Activated values, not logits; float32 numpy arrays."""

    frame: int
    means: np.ndarray          # [N, 3] world positions, metres
    covariances: np.ndarray    # [N, 3, 3] world covariances, m^2
    colors: np.ndarray         # [N, 3] RGB in 0..1
    opacities: np.ndarray      # [N] in 0..1
    object_ids: np.ndarray     # [N] int32, 0 = background
    excluded_ids: list[int]    # objects the lifecycle keeps out of the map right now


@dataclass
class RunStarted:
    config: dict[str, Any]     # gassidy_core.config.config_to_dict of the resolved config
    sequence: str              # dataset short name or path
    n_frames: int              # frames that will be processed (after start / stride)
    has_ground_truth: bool
    intrinsics: dict[str, float] = field(default_factory=dict)  # fx fy cx cy width height (processing)
    # Ground truth in its own world frame (the estimate's world is the first frame's camera:
    # align by the ground-truth pose nearest the first frame's timestamp). None without.
    gt_timestamps: np.ndarray | None = None   # [M] seconds
    gt_poses_c2w: np.ndarray | None = None    # [M, 4, 4] float64


@dataclass
class RunFinished:
    n_frames: int              # frames actually processed
    metrics: dict[str, Any]
    interrupted: bool = False  # stopped by the user (Ctrl-C, viewer restart)
    error: str | None = None   # the message of the error that ended the run


Event = FrameProcessed | KeyframeAdded | KeyframePosesRefined | MapChanged | MapSnapshot | RunStarted | RunFinished

Callback = Callable[[Any], None]


class EventBus:
    """Synchronous publish / subscribe. Thread-safe: publishing from the SLAM thread while
    the viewer subscribes from another is fine."""

    def __init__(self) -> None:
        self._subscribers: list[Callback] = []
        self._lock = threading.Lock()
        self.failures: list[tuple[str, str]] = []  # (callback name, error) of removed callbacks

    def subscribe(self, callback: Callback, *, first: bool = False) -> Callable[[], None]:
        """Add ``callback(event)``, after the others or (``first``) before them; returns a
        function that unsubscribes it."""
        if not callable(callback):
            raise TypeError(f"EventBus.subscribe: {callback!r} is not callable")
        with self._lock:
            if first:
                self._subscribers.insert(0, callback)
            else:
                self._subscribers.append(callback)
        return lambda: self.unsubscribe(callback)

    def unsubscribe(self, callback: Callback) -> None:
        with self._lock:
            if callback in self._subscribers:
                self._subscribers.remove(callback)

    @property
    def n_subscribers(self) -> int:
        with self._lock:
            return len(self._subscribers)

    def publish(self, event: Any) -> None:
        """Call every subscriber with ``event``, in subscription order."""
        with self._lock:
            subscribers = list(self._subscribers)  # a callback may (un)subscribe while we iterate
        for callback in subscribers:
            try:
                callback(event)
            except Exception as exc:  # noqa: BLE001 - a consumer's bug must not stop the run
                name = getattr(callback, "__qualname__", repr(callback))
                log.exception("event consumer %s failed on %s and was unsubscribed", name, type(event).__name__)
                self.failures.append((name, f"{type(exc).__name__}: {exc}"))
                self.unsubscribe(callback)


def _plain(value: Any, include_images: bool) -> Any:
    """JSON-ready copy: dataclasses -> dicts, numpy -> lists/scalars, non-finite -> None."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        if isinstance(value, FrameImages) and not include_images:
            return None
        return {f.name: _plain(getattr(value, f.name), include_images) for f in dataclasses.fields(value)}
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), include_images)
    if isinstance(value, np.generic):
        return _plain(value.item(), include_images)
    if isinstance(value, float):
        # JSON has no NaN/Infinity; null keeps the file readable by every parser.
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _plain(v, include_images) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, include_images) for v in value]
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if hasattr(value, "tolist"):  # torch tensors, without importing torch here
        return _plain(value.tolist(), include_images)
    raise TypeError(f"to_json: cannot convert {type(value).__name__}")


def json_ready(value: Any) -> Any:
    """A JSON-ready copy of ``value`` (dataclasses, numpy, dicts, lists; NaN / inf -> None;
    ``FrameImages`` -> None)."""
    return _plain(value, include_images=False)


def to_json(event: Any, include_images: bool = False) -> dict[str, Any]:
    """The event as a JSON-ready dict with its type under ``"event"``.

    numpy arrays become nested lists, NaN / inf become None. ``FrameImages`` are left out
    (None) unless ``include_images``: logs and web messages should not carry pixels by
    default.
    """
    if not (dataclasses.is_dataclass(event) and not isinstance(event, type)):
        raise TypeError(f"to_json: expected an event dataclass, got {type(event).__name__}")
    return {"event": type(event).__name__, **_plain(event, include_images)}
