"""The run's output folder (docs/design.md §7), written as the run goes so a crash keeps every
finished frame.

Files in ``out_dir``:

- ``trajectory.txt`` — TUM format ``timestamp tx ty tz qx qy qz qw`` (camera-to-world;
  a ``#`` header line, which evo and the TUM tools skip), one line per processed frame,
  timestamp with 6 decimals, pose values with 9; with ``mapping.optimise_poses`` it is
  rewritten at the end (temporary file and rename) with the keyframes' refined poses
  (``KeyframePosesRefined``), so that the lines written during the run are the poses as
  tracked and the final file the poses as refined;
- ``decisions.jsonl`` — one JSON object per frame, keys exactly :data:`DECISION_KEYS`,
  each object exactly :data:`OBJECT_KEYS` (NaN / inf are written as ``null``);
- ``config.yaml`` — the resolved config (:func:`gassidy_core.config.save_config`);
- ``metrics.json`` — at the end, ``{"n_frames", "interrupted", "error", "metrics"}``;
- ``map.ply`` — :func:`gassidy_core.ply.save_ply`, on :meth:`RunWriter.write_map`;
- ``camera.json`` — the processing camera ``{"fx", "fy", "cx", "cy", "width", "height"}``
  the map was built with (from ``RunStarted``), so that a finished run can be rendered
  again without its dataset (``gassidy export``); read back by :func:`read_camera`.

Durability. Each line is encoded first and handed to the kernel in one ``os.write`` on
an unbuffered ``O_APPEND`` descriptor, so a process that dies (exception, Ctrl-C, even
SIGKILL between writes) leaves only whole lines; only a SIGKILL (or power loss) in the
middle of that one call can leave a torn last line, which the readers below report
instead of failing on. ``fsync`` additionally protects against an OS crash or power
loss; it cost about 0.4 ms per call on this project's development disk against a frame
time of tens to hundreds of milliseconds, so both line files are fsync'ed after every
frame by default (``fsync_every=1``; raise it on slow network filesystems).
``metrics.json``, ``config.yaml``, ``camera.json`` and ``map.ply`` are written to a temporary file and
renamed into place, so they are either the old or the new version, never half.
"""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gassidy_core.config import GassidyConfig, config_from_dict, save_config
from gassidy_core.errors import GassidyError
from gassidy_core.geometry import tum_from_pose_c2w
from gassidy_core.ply import save_ply
from gassidy_core.slam.events import (
    EventBus,
    FrameProcessed,
    KeyframePosesRefined,
    ObjectDecision,
    RunFinished,
    RunStarted,
    json_ready,
)

__all__ = [
    "TRAJECTORY_FILE",
    "DECISIONS_FILE",
    "CONFIG_FILE",
    "METRICS_FILE",
    "MAP_FILE",
    "CAMERA_FILE",
    "DECISION_KEYS",
    "OBJECT_KEYS",
    "RunWriter",
    "LinesRead",
    "decision_record",
    "read_trajectory_lines",
    "tum_line",
    "TRAJECTORY_HEADER",
    "read_decisions",
    "read_camera",
]

log = logging.getLogger("gassidy.outputs")

TRAJECTORY_FILE = "trajectory.txt"
DECISIONS_FILE = "decisions.jsonl"
CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.json"
MAP_FILE = "map.ply"
CAMERA_FILE = "camera.json"
_CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height")

#: The keys of every decisions.jsonl line, in file order.
DECISION_KEYS = (
    "frame", "timestamp", "keyframe", "lambda", "theta", "objects", "timing_ms", "flags", "iterations",
    "params_changed",  # "section.key=value" changed during the run (viewer controls), applied from this frame
    "threads",         # OpenMP threads the tracker used for the frame (slam.threads)
    "exposure",        # [a, b]: the frame is exp(a) * the map's colour + b (tracking.exposure)
)  # fmt: skip
#: The keys of every object in a line's ``objects`` list, in file order.
OBJECT_KEYS = (
    "id", "class", "p_dynamic", "dynamic_now", "excluded", "loss_flow", "static_streak", "frames_until_return",
    "depth_conflict", "dynamic_by", "state", "p_moving", "llr_depth", "llr_flows", "evidence_frames",
    "free_space",
)  # fmt: skip

TRAJECTORY_HEADER = "# timestamp tx ty tz qx qy qz qw\n"


def _object_record(obj: ObjectDecision) -> dict[str, Any]:
    return {
        "id": int(obj.id),
        "class": str(obj.class_name),
        "p_dynamic": float(obj.p_dynamic),
        "dynamic_now": bool(obj.dynamic_now),
        "excluded": bool(obj.excluded),
        "loss_flow": [float(v) for v in obj.loss_flow],
        "static_streak": int(obj.static_streak),
        "frames_until_return": int(obj.frames_until_return),
        "depth_conflict": float(obj.depth_conflict),
        "dynamic_by": str(obj.dynamic_by),
        "state": str(obj.state),
        "p_moving": float(obj.p_moving),
        "llr_depth": float(obj.llr_depth),
        "llr_flows": float(obj.llr_flows),
        "evidence_frames": int(obj.evidence_frames),
        "free_space": float(obj.free_space),
    }


def decision_record(event: FrameProcessed) -> dict[str, Any]:
    """The decisions.jsonl object of one frame (JSON-ready: non-finite numbers -> None)."""
    coarse, fine = event.iterations
    record = {
        "frame": int(event.frame),
        "timestamp": float(event.timestamp),
        "keyframe": bool(event.keyframe),
        "lambda": float(event.lambda_a),
        "theta": float(event.theta),
        "objects": [_object_record(o) for o in event.objects],
        "timing_ms": {str(k): float(v) for k, v in event.timing_ms.items()},
        "flags": [str(f) for f in event.flags],
        "iterations": {"coarse": int(coarse), "fine": int(fine)},
        "params_changed": [str(c) for c in event.params_changed],
        "threads": int(event.threads),
        "exposure": [float(v) for v in event.exposure],
    }
    return json_ready(record)


def tum_line(timestamp: float, pose_c2w: np.ndarray) -> str | None:
    """One TUM trajectory line (``timestamp tx ty tz qx qy qz qw``, newline included) of a
    camera-to-world pose [4, 4]; None when the pose is not a finite 4x4 matrix."""
    pose = np.asarray(pose_c2w, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return None
    t, q = tum_from_pose_c2w(pose)
    return f"{float(timestamp):.6f} " + " ".join(f"{v:.9f}" for v in (*t, *q)) + "\n"


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class _LineFile:
    """An append-only file written one whole line per ``os.write``."""

    def __init__(self, path: Path):
        self.path = path
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)

    def write_line(self, line: str) -> None:
        if self._fd is None:
            raise GassidyError(f"{self.path} is already closed")
        data = line.encode("utf-8")
        try:
            written = os.write(self._fd, data)
            while written < len(data):  # short writes are rare on local files, but legal
                written += os.write(self._fd, data[written:])
        except OSError as exc:
            raise GassidyError(f"cannot write {self.path}: {exc.strerror or exc}") from None

    def sync(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError as exc:
                raise GassidyError(f"cannot sync {self.path} to disk: {exc.strerror or exc}") from None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class RunWriter:
    """Writes a run's output folder from the core's events.

    Subscribe it to the bus with ``RunWriter(out).attach(bus)``, which puts it before the
    bus's other consumers (a viewer subscribed earlier included), so a frame is in the files
    before anyone else sees it:
    ``RunStarted`` writes config.yaml and camera.json, every ``FrameProcessed`` appends one trajectory
    line and one decisions line, ``RunFinished`` writes metrics.json and closes the files.
    The map is not an event: the system calls :meth:`write_map` with the final map.

    The folder is created and both line files are opened (truncated) here, so an
    unwritable ``out_dir`` raises :class:`GassidyError` before any frame is processed.
    """

    def __init__(self, out_dir: str | os.PathLike, config: GassidyConfig | None = None, fsync_every: int = 1):
        if int(fsync_every) != fsync_every or fsync_every < 1:
            raise ValueError(f"RunWriter: fsync_every must be an integer >= 1, got {fsync_every!r}")
        self.out_dir = Path(out_dir)
        self.fsync_every = int(fsync_every)
        self.n_frames = 0
        self.closed = False
        self._files: list[_LineFile] = []
        self._lines: dict[int, tuple[float, np.ndarray]] = {}  # frame -> (timestamp, pose) written
        self._refined = False   # a KeyframePosesRefined changed one of them
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            if not self.out_dir.is_dir():
                raise NotADirectoryError(f"not a directory: {self.out_dir}")
            self._trajectory = self._open(TRAJECTORY_FILE)
            self._decisions = self._open(DECISIONS_FILE)
            self._trajectory.write_line(TRAJECTORY_HEADER)
        except OSError as exc:
            self._close_files()
            raise GassidyError(
                f"output folder {self.out_dir} is not writable ({exc.strerror or exc}); "
                "choose another folder with --out or fix its permissions"
            ) from None
        if config is not None:
            self.write_config(config)

    def _open(self, name: str) -> _LineFile:
        f = _LineFile(self.out_dir / name)
        self._files.append(f)
        return f

    # ------------------------------------------------------------------ events

    def attach(self, bus: EventBus) -> "RunWriter":
        """Subscribe before every other consumer: a frame a viewer shows is on disk already."""
        bus.subscribe(self, first=True)
        return self

    def __call__(self, event: Any) -> None:
        if self.closed:
            return  # events after RunFinished (a viewer restart re-publishes) are not ours
        if isinstance(event, FrameProcessed):
            self.write_frame(event)
        elif isinstance(event, RunStarted):
            self.write_config(config_from_dict(event.config))
            if event.intrinsics and all(k in event.intrinsics for k in _CAMERA_KEYS):
                self.write_camera(event.intrinsics)
        elif isinstance(event, KeyframePosesRefined):
            self.refine_poses(event)
        elif isinstance(event, RunFinished):
            self.finish(event)

    def refine_poses(self, event: KeyframePosesRefined) -> None:
        """Keyframes' refined poses: trajectory.txt is rewritten with them when the run closes."""
        for frame, pose in zip(event.frames, event.poses_c2w):
            if frame in self._lines and tum_line(self._lines[frame][0], pose) is not None:
                self._lines[frame] = (self._lines[frame][0], np.asarray(pose, np.float64))
                self._refined = True

    def write_frame(self, event: FrameProcessed) -> None:
        """Append the frame's trajectory and decision lines (each one whole write)."""
        # The decision line first: an interrupt between the two writes then leaves a frame
        # without a pose (as a non-finite pose does), never a pose without its decisions.
        self._decisions.write_line(json.dumps(decision_record(event), allow_nan=False) + "\n")
        line = tum_line(event.timestamp, event.pose_c2w)
        if line is None:
            # A non-finite pose would make the whole file unreadable for evo; the
            # decision line still records the frame.
            log.error("frame %d: pose is not a finite 4x4 matrix; no trajectory line written", event.frame)
        else:
            self._trajectory.write_line(line)
            self._lines[event.frame] = (event.timestamp, np.asarray(event.pose_c2w, np.float64))
        self.n_frames += 1
        if self.n_frames % self.fsync_every == 0:
            self._sync()

    def write_config(self, config: GassidyConfig) -> Path:
        return save_config(config, self.out_dir / CONFIG_FILE)

    def write_camera(self, intrinsics: dict[str, float]) -> Path:
        """camera.json: the processing intrinsics (fx fy cx cy width height)."""
        record = {k: (int(intrinsics[k]) if k in ("width", "height") else float(intrinsics[k])) for k in _CAMERA_KEYS}
        path = self.out_dir / CAMERA_FILE
        _atomic_write_text(path, json.dumps(record, indent=2) + "\n")
        return path

    def write_map(self, gmap) -> Path:  # gmap: gassidy_core.gaussians.GaussianMap
        return save_ply(gmap, self.out_dir / MAP_FILE)

    def write_metrics(
        self, metrics: dict[str, Any], n_frames: int, interrupted: bool = False, error: str | None = None
    ) -> Path:
        payload = {"n_frames": int(n_frames), "interrupted": bool(interrupted), "error": error, "metrics": metrics}
        path = self.out_dir / METRICS_FILE
        _atomic_write_text(path, json.dumps(json_ready(payload), indent=2, allow_nan=False) + "\n")
        return path

    def finish(self, event: RunFinished) -> None:
        """Write metrics.json and close the line files."""
        self.write_metrics(event.metrics, event.n_frames, event.interrupted, event.error)
        self.close()

    # ------------------------------------------------------------------ closing

    def _sync(self) -> None:
        for f in self._files:
            f.sync()

    def _close_files(self) -> None:
        for f in self._files:
            f.close()

    def close(self) -> None:
        """Flush to disk and close; idempotent. Does not write metrics."""
        if self.closed:
            return
        self._sync()
        self._close_files()
        self.closed = True
        if self._refined:
            try:
                _atomic_write_text(self._trajectory.path, TRAJECTORY_HEADER + "".join(
                    tum_line(t, pose) for t, pose in self._lines.values()))
            except OSError as exc:   # the tracked poses written during the run stand
                log.error("cannot rewrite %s with the refined keyframe poses: %s", self._trajectory.path,
                          exc.strerror or exc)

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------- readers


@dataclass
class LinesRead:
    """What a reader found. ``torn_line``: the text of an incomplete last line (a run killed
    mid-write), or None; it is not part of ``records``."""

    records: list[Any]
    torn_line: str | None = None


def _split_lines(path: Path) -> tuple[list[tuple[int, str]], str | None]:
    """(numbered complete lines, torn tail or None). A line is complete when it ends in
    a newline: the writer emits every line, newline included, in one write."""
    if not path.is_file():
        raise GassidyError(f"{path} does not exist")
    data = path.read_bytes()
    parts = data.split(b"\n")
    tail = parts.pop()  # b"" when the file ends with a newline
    lines = [(i + 1, p.decode("utf-8", errors="replace")) for i, p in enumerate(parts)]
    torn = tail.decode("utf-8", errors="replace") if tail else None
    return lines, torn


def read_trajectory_lines(path: str | os.PathLike) -> LinesRead:
    """Rows of a TUM trajectory file: ``records`` is a list of 8-float tuples
    ``(timestamp, tx, ty, tz, qx, qy, qz, qw)``. Comment and blank lines are skipped. A
    malformed complete line raises GassidyError with its line number."""
    path = Path(path)
    lines, torn = _split_lines(path)
    rows = []
    for number, text in lines:
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        try:
            values = tuple(float(v) for v in fields)
        except ValueError:
            values = ()
        if len(values) != 8:
            raise GassidyError(f"{path}:{number}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {text!r}")
        rows.append(values)
    if torn is not None:
        log.warning("%s: the last line is incomplete (the run was killed mid-write): %r", path, torn)
    return LinesRead(rows, torn)


def read_decisions(path: str | os.PathLike) -> LinesRead:
    """The objects of a decisions.jsonl file (``records``: list of dicts). A complete line
    that is not a JSON object raises GassidyError with its line number."""
    path = Path(path)
    lines, torn = _split_lines(path)
    records = []
    for number, text in lines:
        if not text.strip():
            continue
        try:
            record = json.loads(text)
        except json.JSONDecodeError as exc:
            raise GassidyError(f"{path}:{number}: not valid JSON ({exc.msg})") from None
        if not isinstance(record, dict):
            raise GassidyError(f"{path}:{number}: expected a JSON object, got {type(record).__name__}")
        records.append(record)
    if torn is not None:
        log.warning("%s: the last line is incomplete (the run was killed mid-write): %r", path, torn)
    return LinesRead(records, torn)



def read_camera(path: str | os.PathLike):
    """The :class:`~gassidy_core.camera.Intrinsics` of a run's camera.json; GassidyError
    naming the file and what is wrong when it is missing or malformed."""
    from gassidy_core.camera import Intrinsics

    path = Path(path)
    if not path.is_file():
        raise GassidyError(f"{path} does not exist")
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GassidyError(f"{path}: not a readable JSON file ({exc})") from None
    missing = [k for k in _CAMERA_KEYS if not isinstance(record, dict) or k not in record]
    if missing:
        raise GassidyError(f"{path}: missing key(s) {', '.join(missing)} (expected {', '.join(_CAMERA_KEYS)})")
    try:
        return Intrinsics(float(record["fx"]), float(record["fy"]), float(record["cx"]), float(record["cy"]),
                          int(record["width"]), int(record["height"]))
    except (TypeError, ValueError) as exc:
        raise GassidyError(f"{path}: not a valid camera ({exc})") from None
