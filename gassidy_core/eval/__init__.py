"""Evaluation metrics: trajectory ATE (as TUM / evo compute it), rendered-image quality
(PSNR, SSIM, LPIPS when available), precision / recall of the dynamic decisions, and
moving / still labels made from the ground truth (real sequences) with the decisions
scored against them."""
from gassidy_core.eval.decisions import (FrameLabels, FrameScore, SequenceScore, load_labels,
                                         score_frame, score_sequence)
from gassidy_core.eval.images import lpips_or_none, psnr, ssim, ssim_map
from gassidy_core.eval.motion_labels import (FURNITURE_CLASSES, LabelFrame, MotionLabel, MotionLabeller,
                                             motion_labels)
from gassidy_core.eval.motion_scores import motion_labels_summary, score_motion_labels
from gassidy_core.eval.trajectory import (AteResult, Trajectory, associate, ate_so_far, compute_ate,
                                          load_tum_trajectory, umeyama_rigid)

__all__ = [
    "AteResult", "Trajectory", "associate", "ate_so_far", "compute_ate", "load_tum_trajectory",
    "umeyama_rigid", "psnr", "ssim", "ssim_map", "lpips_or_none", "FrameLabels", "FrameScore",
    "SequenceScore", "load_labels", "score_frame", "score_sequence", "FURNITURE_CLASSES", "LabelFrame",
    "MotionLabel", "MotionLabeller", "motion_labels", "motion_labels_summary", "score_motion_labels",
]
