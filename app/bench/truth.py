"""The ground truth behind a finished run, for plots and for checking its numbers by hand:
the sequence's trajectory and which objects moved in which processed frame.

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
from gassidy_core.slam.outputs import CONFIG_FILE

__all__ = ["RunTruth", "run_truth", "write_tum_trajectory"]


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
