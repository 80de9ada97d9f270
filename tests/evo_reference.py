"""evo as the independent ATE reference of the tests (not a test module)."""
from __future__ import annotations

from pathlib import Path


def evo_ate_cm(gt_file: Path, est_file: Path) -> tuple[float, float, int]:
    """evo's reader, association (0.02 s), SE(3) alignment and translational APE:
    (RMSE cm, std cm, pairs)."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    gt = file_interface.read_tum_trajectory_file(str(gt_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    gt, est = sync.associate_trajectories(gt, est, max_diff=0.02)
    est.align(gt, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    s = ape.get_all_statistics()
    return s["rmse"] * 100, s["std"] * 100, est.num_poses
