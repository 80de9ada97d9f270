"""Evaluation metrics: trajectory ATE (as TUM / evo compute it), rendered-image quality
(PSNR, SSIM, LPIPS when available) and precision / recall of the dynamic decisions."""
from gassidy_core.eval.decisions import (FrameLabels, FrameScore, SequenceScore, load_labels,
                                         score_frame, score_sequence)
from gassidy_core.eval.images import lpips_or_none, psnr, ssim, ssim_map
from gassidy_core.eval.trajectory import (AteResult, Trajectory, associate, ate_so_far, compute_ate,
                                          load_tum_trajectory, umeyama_rigid)

__all__ = [
    "AteResult", "Trajectory", "associate", "ate_so_far", "compute_ate", "load_tum_trajectory",
    "umeyama_rigid", "psnr", "ssim", "ssim_map", "lpips_or_none", "FrameLabels", "FrameScore",
    "SequenceScore", "load_labels", "score_frame", "score_sequence",
]
