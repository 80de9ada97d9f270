"""One headless run over a sequence (``gassidy run``; the viewer drives the same function
from its own thread): frames -> segmenter -> :class:`~gassidy_core.slam.system.SlamSystem`
-> the output folder and metrics.json.

    ds = dataset_from_config("synthetic/walking", cfg)
    summary = run_sequence(ds, default_segmenter(ds), cfg, "out/run1")

Faults (docs/design.md §9). An output folder that cannot be written fails before the first frame.
A segmenter that throws costs that frame its objects (flag ``segmenter_failed``, one log
line). Ctrl-C or ``control.stop()`` ends the run cleanly (``interrupted``). A dataset error in
the middle (a corrupt PNG at frame k) ends the run with ``error`` set and is re-raised as a
:class:`GassidyError` naming the file once the outputs are closed. In every case the
frames finished before the fault are in trajectory.txt and decisions.jsonl, and map.ply,
metrics.json and a ``RunFinished`` event are written last.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from gassidy_core.config import GassidyConfig, config_to_dict
from gassidy_core.data.base import Dataset
from gassidy_core.data.frame import Frame
from gassidy_core.errors import DatasetError, GassidyError
from gassidy_core.eval.decisions import FrameLabels, load_labels
from gassidy_core.segmentation.base import Instance, Segmenter
from gassidy_core.slam.control import RunControl, config_changes
from gassidy_core.slam.events import EventBus, KeyframePosesRefined, RunFinished, RunStarted
from gassidy_core.slam.metrics import IMAGE_EVERY, RunMetrics, as_eval_trajectory
from gassidy_core.slam.outputs import RunWriter

__all__ = [
    "RunSummary", "run_sequence", "dataset_kind", "default_config_name", "dataset_from_config",
    "default_segmenter", "dataset_labels",
]

log = logging.getLogger("gassidy.pipeline")

LABELS_FILE = "labels.json"
_DEFAULT_DEPTH_SCALE = 5000.0  # data.depth_scale's default: the loaders' own choice stands


@dataclass
class RunSummary:
    """How a run ended. ``metrics``: the ``metrics`` object of metrics.json."""

    out_dir: Path
    n_frames: int                 # frames processed (each has its trajectory/decision line)
    metrics: dict[str, Any]
    interrupted: bool = False
    error: str | None = None


# ----------------------------------------------------------------------------- set-up


def dataset_kind(name_or_path: str | Path) -> str:
    """'synthetic', 'bonn' or 'tum' (the default config's name) for a short name or folder.

    A folder is synthetic when ``gassidy synth`` wrote it (its sequence.json says so),
    BONN when named like one without a calibration file of its own, TUM otherwise."""
    from gassidy_core.data.registry import _is_bonn

    text = str(name_or_path)
    prefix = text.split("/", 1)[0]
    if prefix in ("synthetic", "bonn", "tum") and not Path(text).is_dir():
        return prefix
    folder = Path(text).expanduser()
    meta = folder / "sequence.json"
    if meta.is_file():
        try:
            if str(json.loads(meta.read_text()).get("generator", "")).startswith("gassidy-synth"):
                return "synthetic"
        except (OSError, ValueError, AttributeError):
            pass  # not ours: judge by the name
    return "bonn" if _is_bonn(folder.resolve()) else "tum"


def default_config_name(name_or_path: str | Path) -> str:
    """The shipped config for a dataset: configs/<kind>.yaml (tum, bonn or synthetic)."""
    return dataset_kind(name_or_path)


def dataset_from_config(name_or_path: str | Path, cfg: GassidyConfig, data_root: str | Path | None = None,
                        *, is_path: bool = False) -> Dataset:
    """Open a dataset with the ``data`` section's options (start, stride, max_frames,
    width / height with 0 = native, depth_scale when changed from its default, so that a
    calibration file's own scale otherwise stands; never for the synthetic scenes, whose
    depth is generated in metres).
    ``is_path``: ``name_or_path`` is a folder, never a short name."""
    from gassidy_core.data.registry import open_dataset

    d = cfg.data
    opts: dict[str, Any] = {"start": d.start, "stride": d.stride, "max_frames": d.max_frames,
                            "width": d.width or None, "height": d.height or None}
    target: str | Path = Path(name_or_path).expanduser().absolute() if is_path else name_or_path
    if dataset_kind(target) != "synthetic" or is_path:
        if d.depth_scale != _DEFAULT_DEPTH_SCALE:  # else a calibration file's scale wins
            opts["depth_scale"] = d.depth_scale
    return open_dataset(target, data_root, **opts)


def default_segmenter(dataset: Dataset, masks: str | Path | None = None, seg_model: str | None = None,
                      **options) -> Segmenter | None:
    """The segmenter a run uses: ``--masks`` / ``--seg-model`` if given (``none``: no
    objects); else (``auto``, also ``seg_model`` None) the synthetic scene's ground truth,
    the sequence folder's ``masks/``, or a YOLO-seg model found in the documented places
    and run once ahead of SLAM into the mask cache; else None (every frame without
    objects, with a warning in the log saying where it looked and how to fix it). See
    :func:`gassidy_core.segmentation.auto.choose_segmenter`, which also returns why (the
    command line and the viewer show that); this is the same choice for library callers."""
    from gassidy_core.segmentation.auto import choose_segmenter

    segmenter, choice = choose_segmenter(dataset, masks, seg_model, **options)
    log.info("objects: %s", choice.detail)
    if choice.warning:
        log.warning("%s", choice.warning)
    return segmenter


def dataset_labels(dataset: Dataset) -> dict[str, FrameLabels] | None:
    """Ground-truth motion labels of a sequence folder (``labels.json``), or None. Synthetic
    datasets generated in memory carry theirs on each frame (``extras["label"]``)."""
    root = getattr(dataset, "root", None)
    if root is not None and (Path(root) / LABELS_FILE).is_file():
        return load_labels(Path(root) / LABELS_FILE)
    return None


def _frame_labels(frame: Frame, labels: dict[str, FrameLabels] | None) -> FrameLabels | None:
    if labels is not None:
        return labels.get(frame.stem)
    entry = frame.extras.get("label")
    if entry is None:
        return None
    return FrameLabels(frozenset(int(i) for i in entry["present"]), frozenset(int(i) for i in entry["moving"]))


def _default_system(cfg: GassidyConfig, intrinsics, bus: EventBus, gt_trajectory):
    from gassidy_core.slam.system import SlamSystem

    return SlamSystem(cfg, intrinsics, bus, gt_trajectory=gt_trajectory)


# ----------------------------------------------------------------------------- the loop


def _segment(segmenter: Segmenter | None, frame: Frame) -> tuple[list[Instance] | None, list[str], float | None]:
    """(instances, flags, milliseconds); a failing segmenter gives no instances."""
    if segmenter is None:
        return None, [], None
    t0 = time.perf_counter()
    try:
        instances = segmenter.segment(frame)
    except Exception as exc:  # noqa: BLE001 - any segmenter fault costs the frame its objects only
        log.warning("frame %d (%s): segmenter failed (%s: %s); processing it with no objects",
                    frame.index, frame.stem, type(exc).__name__, exc)
        return None, ["segmenter_failed"], (time.perf_counter() - t0) * 1e3
    return instances, [], (time.perf_counter() - t0) * 1e3


def _cap_depth(frame: Frame, max_depth_m: float) -> None:
    if max_depth_m > 0:
        frame.depth_m = np.where(frame.depth_m > max_depth_m, 0.0, frame.depth_m).astype(np.float32)


def _progress_bar(total: int, name: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="frame", disable=not enabled, dynamic_ncols=True, leave=True)


def run_sequence(dataset: Dataset, segmenter: Segmenter | None, cfg: GassidyConfig, out_dir: str | Path, *,
                 bus: EventBus | None = None, progress: bool = True,
                 system_factory: Callable[..., Any] | None = None,
                 labels: dict[str, FrameLabels] | None = None, control: RunControl | None = None,
                 thumbnail_width: int = 0, map_snapshots: bool = False) -> RunSummary:
    """Run the SLAM system over ``dataset`` and write ``out_dir`` (see the module docstring).

    ``segmenter``: instance source, or None for no objects; with ``slam.dynamic: false``
    (the baseline) its instances never reach the system and it is only run when labels
    exist (the static-pixel metrics need the moving objects' masks). ``bus``: extra
    subscribers (the viewer). ``system_factory(cfg, intrinsics, bus, gt_trajectory)`` builds the
    system (default :class:`~gassidy_core.slam.system.SlamSystem`). ``labels``: ground
    truth motion labels by rgb stem (default: the folder's labels.json, or each synthetic
    frame's own). ``control``: pause / step / stop (after the current frame) and live
    config changes from another thread (:class:`~gassidy_core.slam.control.RunControl`); changes apply from the next
    frame and are recorded in that frame's ``params_changed``. ``thumbnail_width`` > 0 and
    ``map_snapshots`` make the events carry images and map copies for a viewer.
    Returns the :class:`RunSummary`; raises GassidyError after closing the outputs when
    the dataset fails mid-sequence.
    """
    bus = bus or EventBus()
    out_dir = Path(out_dir)
    writer = RunWriter(out_dir, config=cfg)  # an unwritable folder fails here, before any frame
    writer.attach(bus)
    if labels is None:
        labels = dataset_labels(dataset)
    gt = as_eval_trajectory(dataset.gt_trajectory(), f"{dataset.name} ground truth")
    mode = "gassidy" if cfg.slam.dynamic else "baseline"
    metrics = RunMetrics(gt, every=IMAGE_EVERY, info={"sequence": dataset.name, "mode": mode})
    bus.subscribe(lambda event: metrics.refine_poses(event) if isinstance(event, KeyframePosesRefined) else None)
    n_total = len(dataset)
    interrupted, error, fault = False, None, None
    system = None
    prefetch = None
    frame: Frame | None = None
    image_queue: list = []   # due frames whose image scores wait for their keyframes' map
    t_loop = time.perf_counter()
    try:
        system = (system_factory or _default_system)(cfg, dataset.intrinsics, bus, gt)
        system.thumbnail_width, system.map_snapshots = int(thumbnail_width), bool(map_snapshots)
        if control is not None:
            control.start(cfg)
        bus.publish(_run_started(cfg, dataset, n_total))
        from gassidy_core.data.prefetch import Prefetcher

        prefetch = Prefetcher(dataset, depth=cfg.data.prefetch)
        frames = iter(prefetch)
        t_loop = time.perf_counter()
        base_stride, skip = cfg.data.stride, 0
        with _progress_bar(n_total, dataset.name, progress) as bar:
            while True:
                if control is not None and not control.wait_for_frame():
                    interrupted = True
                    break
                changed: list[str] = []
                new_cfg = control.take_config() if control is not None else None
                if new_cfg is not None:
                    changed = config_changes(cfg, new_cfg)
                    cfg = new_cfg
                    system.apply_config(cfg)
                    log.info("frame %d on: %s", metrics.n_frames, ", ".join(changed) or "no change")
                t0 = time.perf_counter()
                # A live data.stride is relative to the stride the dataset was opened with.
                for _ in range(skip):
                    if next(frames, None) is None:
                        break
                skip = max(cfg.data.stride // base_stride, 1) - 1
                frame = next(frames, None)
                if frame is None:
                    break
                timing = {"data_wait": (time.perf_counter() - t0) * 1e3}
                _cap_depth(frame, cfg.data.max_depth_m)
                frame_labels = _frame_labels(frame, labels)
                instances, flags = None, []
                if cfg.slam.dynamic or frame_labels is not None:
                    instances, flags, seg_ms = _segment(segmenter, frame)
                    if seg_ms is not None:
                        timing["segmentation"] = seg_ms
                event = system.process(frame, instances if cfg.slam.dynamic else None, flags=flags,
                                       timing_ms=timing, params_changed=changed)
                metrics.add_frame(frame, event, frame_labels, instances)
                if metrics.images_due(event.frame):
                    image_queue.append((frame, event, instances, frame_labels))
                _score_images(image_queue, metrics, system)
                bar.update(1)
                if event.ate_cm_so_far is not None:
                    bar.set_postfix_str(f"ATE {event.ate_cm_so_far:.2f} cm", refresh=False)
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted after %d frames", metrics.n_frames)
    except GassidyError as exc:
        error, fault = str(exc), exc
    except Exception as exc:  # a bug: record it in the outputs, then let it surface with its traceback
        error, fault = f"{type(exc).__name__}: {exc}", exc
    finally:
        wall_s = time.perf_counter() - t_loop
        if prefetch is not None:
            prefetch.close()
        summary_metrics = _finish(writer, bus, system, metrics, wall_s, interrupted, error, image_queue)
    if isinstance(fault, GassidyError):
        where = f"after {metrics.n_frames} of {n_total} frames of {dataset.name}"
        kind = type(fault) if isinstance(fault, DatasetError) else GassidyError
        raise kind(f"{fault} ({where}; the finished frames are in {out_dir})") from fault
    if fault is not None:
        raise fault
    return RunSummary(out_dir, metrics.n_frames, summary_metrics, interrupted, error)


def _run_started(cfg: GassidyConfig, dataset: Dataset, n_frames: int) -> RunStarted:
    k = dataset.intrinsics
    gt = dataset.gt_trajectory()
    return RunStarted(
        config_to_dict(cfg), dataset.name, n_frames, gt is not None,
        intrinsics={"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height},
        gt_timestamps=None if gt is None else np.asarray(gt.timestamps, np.float64),
        gt_poses_c2w=None if gt is None else np.asarray(gt.poses_c2w, np.float64))


def _score_images(queue: list, metrics: RunMetrics, system, everything: bool = False) -> None:
    """Image scores of the queued due frames whose keyframes are all in the map now (with
    threaded mapping a keyframe's Gaussians arrive frames later; scoring a frame before then
    would count the mapping thread's lag as a rendering error, e.g. black where fr1/rpy's
    fast turn has just looked). ``everything``: the end of the run, score what is left."""
    mapped = getattr(system, "n_keyframes_mapped", None)   # a system_factory's own system may not say
    while queue and (everything or mapped is None or queue[0][1].n_keyframes <= mapped):
        frame, event, instances, labels = queue.pop(0)
        metrics.add_images(frame, event, instances, labels, system.render_view)


def _finish(writer: RunWriter, bus: EventBus, system, metrics: RunMetrics, wall_s: float,
            interrupted: bool, error: str | None, image_queue: list | None = None) -> dict[str, Any]:
    """map.ply, metrics.json and RunFinished; each step guarded so the others still happen."""
    if system is not None:
        try:
            if hasattr(system, "finish"):
                system.finish()  # the keyframe being mapped on the mapping thread, if any
        except Exception as exc:  # noqa: BLE001 - the map tracked so far is still written
            log.error("the last keyframe's mapping failed: %s", exc)
            error = error or f"mapping failed: {exc}"
        try:
            _score_images(image_queue or [], metrics, system, everything=True)
        except Exception as exc:  # noqa: BLE001 - the other metrics still matter
            log.error("image scores of the last frames could not be computed: %s", exc)
        try:
            writer.write_map(system.gaussians)
        except Exception as exc:  # noqa: BLE001 - the line files and metrics still matter
            log.error("map.ply could not be written: %s", exc)
            error = error or f"map.ply not written: {exc}"
    try:
        summary = metrics.summary(wall_s)
    except Exception as exc:  # noqa: BLE001
        log.exception("metrics could not be computed")
        summary = {"note": f"metrics could not be computed: {type(exc).__name__}: {exc}"}
    bus.publish(RunFinished(metrics.n_frames, summary, interrupted, error))
    if not writer.closed:  # the writer was unsubscribed after a failure of its own
        writer.write_metrics(summary, metrics.n_frames, interrupted, error)
        writer.close()
    return summary
