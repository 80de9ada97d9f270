"""Tracking's feature guess on its own: the frame-to-frame motions of
``gassidy_core.slam.feature_guess`` chained into a trajectory, no map, no photometric phase.

    GASSIDY_DATA=../shared/data python benchmarks/feature_odometry.py --dataset bonn/crowd_420 \\
        --masks ~/.cache/gassidy/masks/rgbd_bonn_crowd_420-<hash> [--frames 30] [--size processing]

How far the features alone get tells whether a start pose from them (``tracking.feature_guess``)
can help, and where: keypoints on the pixels of no object (``--masks``: the mask folder the
default segmenter wrote, its path printed by ``gassidy run``; without it, every pixel takes
part), on the sensor's images (``--size source``, what the tracker uses) or on the 320x240
processing frames. Prints the ATE (rigid alignment on the run's frames), the mean error over
all frames and over the first 30, RANSAC inliers, frames without a guess (the last motion
is then repeated) and the milliseconds per frame.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True, help="short name or folder (GASSIDY_DATA is the data root)")
    parser.add_argument("--masks", help="mask folder (<stem>.png ids + instances.json); none = every pixel")
    parser.add_argument("--frames", type=int, default=0, help="0 = all")
    parser.add_argument("--size", choices=("source", "processing"), default="source")
    args = parser.parse_args(argv)

    from gassidy_core.data.registry import open_dataset
    from gassidy_core.eval.trajectory import Trajectory, compute_ate
    from gassidy_core.segmentation.mask_folder import MaskFolderSegmenter
    from gassidy_core.slam.feature_guess import FeatureGuess
    from gassidy_core.slam.system import id_image_from_instances

    ds = open_dataset(args.dataset, max_frames=args.frames, width=320, height=240)
    segmenter = MaskFolderSegmenter(args.masks, resize_to_frame=True) if args.masks else None
    guess = FeatureGuess()
    T_w2c, stamps, poses, truth, inliers, missed, ms = np.eye(4), [], [], [], [], 0, []
    step = np.eye(4)
    for i in range(len(ds)):
        frame = ds[i]
        usable = np.ones(frame.depth_m.shape, bool)
        if segmenter is not None:
            usable = id_image_from_instances(segmenter.segment(frame), frame.depth_m.shape) == 0
        src = frame.extras.get("source") if args.size == "source" else None
        rgb, depth, K = (src.rgb, src.depth_m, src.intrinsics) if src else (frame.rgb, frame.depth_m, frame.intrinsics)
        t0 = time.perf_counter()
        found = guess.step(rgb, depth, usable, K)
        ms.append((time.perf_counter() - t0) * 1e3)
        guess.keep()
        if i:
            if found is None:
                missed += 1
            else:
                step = found
                inliers.append(guess.inliers)
            T_w2c = step @ T_w2c
        stamps.append(frame.timestamp)
        poses.append(np.linalg.inv(T_w2c))
        truth.append(frame.gt_pose_c2w)
    ate = compute_ate(Trajectory(np.array(stamps), np.array(truth), "ground truth"),
                      Trajectory(np.array(stamps), np.array(poses), "features"))
    err = ate.errors_cm
    print(f"{args.dataset} ({len(ds)} frames, {args.size} size, {'no object' if args.masks else 'every pixel'}): "
          f"ATE {ate.rmse_cm:.2f} cm, mean {ate.mean_cm:.2f}, first 30 mean {err[:30].mean():.2f}; "
          f"inliers median {statistics.median(inliers) if inliers else 0:.0f}, min {min(inliers, default=0)}; "
          f"frames without a guess {missed}; {statistics.median(ms[1:] or ms):.0f} ms per frame (median)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
