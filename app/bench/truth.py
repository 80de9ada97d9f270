"""The ground truth behind a finished run, for plots and for checking its numbers by hand:
the sequence's trajectory, which objects moved in which processed frame, and (for real
sequences, which have no motion labels of their own) moving / still labels made from the
ground-truth poses and depth (:func:`run_motion_labels`, :func:`label_finished_run`).

The run folder keeps only the run's own outputs, so the sequence is opened again with
the run's resolved config.yaml: the same frames, without processing any. For the
generated synthetic scenes this costs no rendering (poses and motion are analytic).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from app.bench.runs import RunSpec
from gassidy_core.errors import GassidyError
from gassidy_core.slam.outputs import CONFIG_FILE, DECISIONS_FILE, METRICS_FILE

__all__ = ["RunTruth", "run_truth", "write_tum_trajectory", "RunMotionLabels", "run_motion_labels",
           "label_finished_run", "finished_run_spec"]


@dataclass
class RunTruth:
    gt: object | None                        # gassidy_core.eval Trajectory, or None
    moving: dict[int, set[int]] | None       # {processed frame: ids that moved}, or None


def run_truth(spec: RunSpec, decisions: Sequence[dict]) -> RunTruth:
    """Ground truth of ``spec``'s sequence as the run saw it; ``decisions``: its
    decisions.jsonl records (frame index and timestamp of every processed frame)."""
    from gassidy_core.config import load_config
    from gassidy_core.slam.metrics import as_eval_trajectory
    from gassidy_core.slam.pipeline import dataset_from_config, dataset_labels

    cfg = load_config(Path(spec.out_dir) / CONFIG_FILE)
    ds = dataset_from_config(spec.source, cfg, spec.data_root, is_path=spec.is_path)
    gt = as_eval_trajectory(ds.gt_trajectory(), f"{ds.name} ground truth")
    stems = {int(d["frame"]): f"{float(d['timestamp']):.6f}" for d in decisions}
    moving: dict[int, set[int]] | None = None
    labels = dataset_labels(ds)
    if labels is not None:
        moving = {f: set(labels[s].moving & labels[s].present) for f, s in stems.items() if s in labels}
    elif getattr(ds, "generator", None) is not None:  # generated in memory: motion is analytic
        gen = ds.generator
        by_stem = {f"{gen.timestamp(k):.6f}": k for k in range(gen.n_frames)}
        moving = {f: set(gen.moving_ids(by_stem[s])) for f, s in stems.items() if s in by_stem}
    return RunTruth(gt, moving)


def write_tum_trajectory(path: str | Path, traj) -> Path:
    """``traj`` (timestamps [N], poses_c2w [N, 4, 4]) as a TUM file, the format
    `gassidy eval --gt` and evo read."""
    from gassidy_core.slam.outputs import TRAJECTORY_HEADER, tum_line

    lines = [tum_line(t, pose) for t, pose in zip(np.asarray(traj.timestamps), np.asarray(traj.poses_c2w))]
    path = Path(path)
    path.write_text(TRAJECTORY_HEADER + "".join(line for line in lines if line is not None))
    return path


# ----------------------------------------------------------------------------- motion labels


@dataclass
class RunMotionLabels:
    """Moving / still labels of a finished run's frames and objects. ``labels``:
    {processed frame: {id: MotionLabel}}, or None with ``note`` saying why there are none;
    ``options``: the labelling options; ``objects``: where the masks came from."""

    labels: dict | None
    note: str | None
    options: dict
    objects: str = ""

    def summary(self, decisions: Sequence[dict]) -> dict | str:
        """What metrics.json holds under ``motion_labels`` for these decisions: the
        figures, or the reason there are none (a string)."""
        from gassidy_core.eval.motion_scores import motion_labels_summary

        if self.labels is None:
            return self.note or "no labels"
        return motion_labels_summary(decisions, self.labels, self.options)


def run_motion_labels(spec: RunSpec, decisions: Sequence[dict], **options) -> RunMotionLabels:
    """Labels of exactly the frames in ``decisions`` (the run's decisions.jsonl records),
    at the resolution the run processed, with the objects (same ids) of the masks the run
    read: the sequence and its segmenter are opened again from the run's config.yaml as
    `gassidy run` opened them (:class:`app.commands.source_args.SourceOpener`). ``options``:
    those of :class:`gassidy_core.eval.motion_labels.MotionLabeller` (speed threshold,
    window, erosion, minimum pixels). A frame whose timestamp differs from its record's
    raises GassidyError (the run read other frames than this config selects)."""
    from app.commands.source_args import SourceOpener
    from gassidy_core.config import load_config
    from gassidy_core.eval.motion_labels import MotionLabeller
    from gassidy_core.slam.pipeline import _cap_depth

    labeller = MotionLabeller(**options)
    cfg = load_config(Path(spec.out_dir) / CONFIG_FILE)
    opener = SourceOpener(spec.source, spec.is_path, spec.data_root, spec.masks, spec.seg_model, progress_bar=False)
    dataset, segmenter = opener(cfg)
    objects = getattr(opener.choice, "detail", "")
    try:
        if dataset.gt_trajectory() is None:
            return RunMotionLabels(None, f"{dataset.name} has no ground-truth trajectory", labeller.options(), objects)
        if segmenter is None:
            return RunMotionLabels(None, f"no object masks for {dataset.name} ({objects})", labeller.options(),
                                   objects)
        for rec in decisions:
            frame = dataset[int(rec["frame"])]
            if abs(float(frame.timestamp) - float(rec["timestamp"])) > 1e-4:
                raise GassidyError(f"{spec.out_dir}: frame {rec['frame']} was read at {float(rec['timestamp']):.6f} s "
                                   f"but its config selects {frame.timestamp:.6f} s of {dataset.name}")
            _cap_depth(frame, cfg.data.max_depth_m)
            labeller.add(frame.index, frame.timestamp, frame.gt_pose_c2w, frame.depth_m, frame.intrinsics,
                         segmenter.segment(frame))
    finally:
        if segmenter is not None:
            segmenter.close()
    return RunMotionLabels(labeller.labels(), None, labeller.options(), objects)


def finished_run_spec(run_dir: str | Path, source: str | None = None, *, is_path: bool | None = None,
                      data_root: str | None = None, masks: str | None = None,
                      seg_model: str | None = None) -> RunSpec:
    """The :class:`RunSpec` that re-opens a finished run's input. ``source`` (a short name or
    folder) defaults to the sequence named in its metrics.json, looked up under the data
    root (``data_root``, $GASSIDY_DATA or ./data) as `gassidy run --dataset` does."""
    import json

    run_dir = Path(run_dir)
    if source is None:
        try:
            source = json.loads((run_dir / METRICS_FILE).read_text())["metrics"]["sequence"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise GassidyError(f"{run_dir}: no sequence name in {METRICS_FILE} ({exc}); name the source") from None
    if is_path is None:
        is_path = Path(str(source)).expanduser().is_dir()
    return RunSpec(str(source), str(run_dir), is_path=is_path, data_root=data_root, masks=masks, seg_model=seg_model)


def label_finished_run(run_dir: str | Path, source: str | None = None, *, is_path: bool | None = None,
                       data_root: str | None = None, masks: str | None = None, seg_model: str | None = None,
                       **options) -> dict | str:
    """The ``motion_labels`` figures of a finished run folder (what metrics.json holds for a
    run that computed them itself), from its config.yaml and decisions.jsonl; a string
    saying why when there can be none. Arguments as :func:`finished_run_spec`, ``options``
    as :func:`run_motion_labels`."""
    from gassidy_core.slam.outputs import read_decisions

    spec = finished_run_spec(run_dir, source, is_path=is_path, data_root=data_root, masks=masks, seg_model=seg_model)
    decisions = read_decisions(Path(run_dir) / DECISIONS_FILE).records
    return run_motion_labels(spec, decisions, **options).summary(decisions)
