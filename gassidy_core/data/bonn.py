"""BONN RGB-D Dynamic dataset (Palazzolo et al., "ReFusion", IROS 2019): TUM layout, its
own Kinect calibration, and ground truth given for the motion-capture marker body rather
than the camera. http://www.ipb.uni-bonn.de/data/rgbd-dynamic-dataset/
"""
from __future__ import annotations

import numpy as np
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.data.base import Trajectory
from gassidy_core.data.tum import TUMDataset
from gassidy_core.geometry import nearest_rigid

BONN_DOWNLOAD_URL = "http://www.ipb.uni-bonn.de/data/rgbd-dynamic-dataset/"

# Calibration published on the dataset page (OpenCV k1 k2 p1 p2 k3). Depth is registered to
# the colour image and scaled by 5000 as in TUM.
BONN_INTRINSICS = Intrinsics(542.822841, 542.576870, 315.593520, 237.756098, 640, 480,
                             (0.039903, -0.099343, -0.000730, -0.000144, 0.0))

# Marker -> camera correction, as the dataset page gives it (the page's words, as quoted
# by the loaders that copy it: "to convert a model from the reference frame of the sensor
# to the one of the groundtruth"):
#     T_cam(t) = T_ros @ T_gt(t) @ inv(T_ros) @ T_m          (inv(T_ros) == T_ros)
# T_gt(t) is the groundtruth.txt pose (TUM format), T_ros swaps ROS/optical axes, T_m is the
# marker-to-sensor calibration. Formula and matrices were checked against several public
# implementations that reproduce the page (identical T_ros, T_m and product order), not
# against the page itself, which could not be reached from here.
T_ROS = np.array([[-1.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 1.0, 0.0],
                  [0.0, 1.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0]])
T_M = np.array([[1.0157, 0.1828, -0.2389, 0.0113],
                [0.0009, -0.8431, -0.6413, -0.0098],
                [-0.3009, 0.6147, -0.8085, 0.0111],
                [0.0, 0.0, 0.0, 1.0]])


# The published T_m's 3x3 block is a rotation times ~1.0593 (singular values 1.05935,
# 1.05929, 1.05924): the original code multiplies it in as it stands, which is fine for
# mapping a model but does not give a rigid pose. Since T_ros and T_gt are orthogonal,
# projecting T_m first equals projecting the original product's rotation block, and the
# translation column is unchanged either way.
T_M_RIGID = nearest_rigid(torch.as_tensor(T_M)).numpy()


def marker_to_camera(poses_gt: np.ndarray) -> np.ndarray:
    """Camera-to-world poses [N, 4, 4] from BONN ground-truth (marker) poses [N, 4, 4]."""
    return T_ROS @ poses_gt @ np.linalg.inv(T_ROS) @ T_M_RIGID


class BonnDataset(TUMDataset):
    """A BONN RGB-D Dynamic sequence (folders ``rgbd_bonn_*``).

    As :class:`TUMDataset` (same options, association, bad-input handling), with the BONN
    calibration (undistorted, rgb bilinear / depth nearest) and ground truth converted from
    the marker frame to the camera by :func:`marker_to_camera` before interpolation, so
    ``gt_pose_c2w`` and :meth:`gt_trajectory` are camera poses.
    """

    kind = "BONN RGB-D Dynamic"
    download_url = BONN_DOWNLOAD_URL

    def _named_intrinsics(self) -> Intrinsics:
        return BONN_INTRINSICS

    def _transform_gt(self, traj: Trajectory) -> Trajectory:
        return Trajectory(traj.timestamps, marker_to_camera(traj.poses_c2w))
