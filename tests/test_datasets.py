"""Datasets: TUM/BONN/generic loaders, association, GT lookup, registry, prefetching."""
from __future__ import annotations

import json
import logging
import math
import shutil
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from tum_reference import tum_associate

from gassidy_core.camera import Intrinsics
from gassidy_core.data.bonn import BONN_INTRINSICS, T_M, T_ROS, BonnDataset, marker_to_camera
from gassidy_core.data.prefetch import Prefetcher
from gassidy_core.data.registry import SEQUENCES, open_dataset, resolve
from gassidy_core.data.tum import (TUM_INTRINSICS, PoseLookup, TUMDataset, associate,
                                   read_groundtruth)
from gassidy_core.errors import DatasetError

from shared_material import SHARED_DATA
W, H = 32, 24
K_SMALL = dict(fx=30.0, fy=31.0, cx=15.5, cy=11.5, width=W, height=H)


# ---------------------------------------------------------------------------------------
# helpers: small sequences in TUM layout
# ---------------------------------------------------------------------------------------
def _rgb_image(k: int, w: int, h: int) -> np.ndarray:
    """BGR test pattern that differs per frame."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 7 + k) % 256, (yy * 11 + 2 * k) % 256, np.full_like(xx, (k * 37) % 256)], -1)
    return img.astype(np.uint8)


def _depth_image(k: int, w: int, h: int) -> np.ndarray:
    d = np.full((h, w), 5000 + 100 * k, np.uint16)   # (1 + 0.02 k) m at scale 5000
    d[: h // 4, : w // 4] = 0                           # a hole
    return d


def make_seq(root: Path, rgb_ts, depth_ts, *, gt: list | None = None, size=(W, H),
             intrinsics: dict | None = K_SMALL, intrinsics_name: str = "intrinsics.json",
             rgb_img=None, depth_img=None) -> Path:
    root.mkdir(parents=True)
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    w, h = size
    with open(root / "rgb.txt", "w") as f:
        f.write("# color images\n# file: 'test.bag'\n# timestamp filename\n")
        for k, t in enumerate(rgb_ts):
            cv2.imwrite(str(root / f"rgb/{t:.6f}.png"), _rgb_image(k, w, h) if rgb_img is None else rgb_img)
            f.write(f"{t:.6f} rgb/{t:.6f}.png\n")
    with open(root / "depth.txt", "w") as f:
        f.write("# depth maps\n# timestamp filename\n")
        for k, t in enumerate(depth_ts):
            cv2.imwrite(str(root / f"depth/{t:.6f}.png"), _depth_image(k, w, h) if depth_img is None else depth_img)
            f.write(f"{t:.6f} depth/{t:.6f}.png\n")
    if gt is not None:
        with open(root / "groundtruth.txt", "w") as f:
            f.write("# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n")
            for row in gt:
                f.write(" ".join(f"{v:.6f}" for v in row) + "\n")
    if intrinsics is not None:
        if intrinsics_name.endswith(".json"):
            (root / intrinsics_name).write_text(json.dumps(intrinsics))
        else:
            (root / intrinsics_name).write_text("".join(f"{k}: {v}\n" for k, v in intrinsics.items()))
    return root


def stamps(n, t0=100.0, dt=1 / 30, jitter=0.0):
    return [t0 + k * dt + jitter for k in range(n)]


# ---------------------------------------------------------------------------------------
# association
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_associate_matches_tum_reference_with_contention(seed):
    rng = np.random.default_rng(seed)
    a = sorted(set(np.round(rng.uniform(0, 5, 150), 4).tolist()))
    b = sorted(set(np.round(rng.uniform(0, 5, 140), 4).tolist()))
    ref = tum_associate(a, b, 0.0, 0.02)
    got = [(a[i], b[j]) for i, j in associate(a, b, 0.02)]
    assert len(ref) > 30
    assert got == ref


def test_associate_gap_larger_than_tolerance_and_strict_bound():
    rgb = [0.0, 0.1, 0.2, 0.3, 0.4]
    depth = [0.005, 0.105, 0.3 + 0.019, 0.4 + 0.02]      # nothing near 0.2; 0.42 is exactly 0.02 off
    pairs = associate(rgb, depth, 0.02)
    assert [(rgb[i], depth[j]) for i, j in pairs] == [(0.0, 0.005), (0.1, 0.105), (0.3, 0.319)]
    assert associate([], depth) == [] and associate(rgb, []) == []


def test_associate_each_timestamp_used_once():
    # two rgb stamps compete for one depth stamp: the closer wins, the other is unmatched
    assert associate([1.000, 1.012], [1.010], 0.02) == [(1, 0)]


def test_dataset_gap_drops_unmatched_with_warning(tmp_path, caplog):
    rgb = stamps(10)
    depth = [t + 0.004 for t in rgb if not 100.1 < t < 100.25]     # depth missing for 0.15 s
    root = make_seq(tmp_path / "seq", rgb, depth)
    with caplog.at_level(logging.WARNING, logger="gassidy.data"):
        ds = TUMDataset(root)
    assert len(ds) == len(depth) == 6
    assert [f.timestamp for f in ds] == pytest.approx([t for t in rgb if not 100.1 < t < 100.25])
    assert "4 rgb and 0 depth entries have no partner" in caplog.text
    assert ds[0].extras["depth_timestamp"] == pytest.approx(rgb[0] + 0.004)


def test_no_association_at_all_names_both_files(tmp_path):
    root = make_seq(tmp_path / "seq", stamps(3), stamps(3, t0=200.0))
    with pytest.raises(DatasetError) as e:
        TUMDataset(root)
    msg = str(e.value)
    assert "do not associate" in msg and "rgb.txt" in msg and "depth.txt" in msg


def test_reads_associations_txt_when_no_rgb_depth_lists(tmp_path):
    root = make_seq(tmp_path / "seq", stamps(4), stamps(4, jitter=0.003))
    lines = [f"{t:.6f} rgb/{t:.6f}.png {t + 0.003:.6f} depth/{t + 0.003:.6f}.png" for t in stamps(4)[1:]]
    (root / "associations.txt").write_text("\n".join(lines) + "\n")
    (root / "rgb.txt").unlink()
    (root / "depth.txt").unlink()
    ds = TUMDataset(root)
    assert len(ds) == 3 and ds[0].timestamp == pytest.approx(stamps(4)[1])


# ---------------------------------------------------------------------------------------
# selection, resolution, depth
# ---------------------------------------------------------------------------------------
def test_start_stride_max_frames(tmp_path):
    ts = stamps(12)
    root = make_seq(tmp_path / "seq", ts, [t + 0.002 for t in ts])
    assert len(TUMDataset(root)) == 12
    ds = TUMDataset(root, start=2, stride=3)
    assert len(ds) == 4
    assert [f.timestamp for f in ds] == pytest.approx([ts[2], ts[5], ts[8], ts[11]])
    ds = TUMDataset(root, start=1, stride=2, max_frames=3)
    frames = list(ds)
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.timestamp for f in frames] == pytest.approx([ts[1], ts[3], ts[5]])
    assert frames[1].stem == f"{ts[3]:.6f}" and ds[-1].timestamp == pytest.approx(ts[5])
    with pytest.raises(IndexError):
        ds[3]
    with pytest.raises(DatasetError, match="stride"):
        TUMDataset(root, stride=0)


def test_frame_contents_depth_scale_and_colour_order(tmp_path):
    ts = stamps(2)
    root = make_seq(tmp_path / "seq", ts, ts)
    f = TUMDataset(root)[1]
    assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
    np.testing.assert_array_equal(f.rgb, _rgb_image(1, W, H)[..., ::-1])    # BGR on disk -> RGB
    assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (H, W)
    assert f.depth_m[H - 1, W - 1] == pytest.approx(5100 / 5000)
    assert f.depth_m[0, 0] == 0.0
    assert f.gt_pose_c2w is None and not TUMDataset(root).has_ground_truth
    assert TUMDataset(root, depth_scale=1000.0)[1].depth_m[H - 1, W - 1] == pytest.approx(5.1)
    assert f.rgb_path == root / f"rgb/{ts[1]:.6f}.png"


def test_depth_scale_from_intrinsics_file_and_yaml(tmp_path):
    ts = stamps(2)
    root = make_seq(tmp_path / "seq", ts, ts, intrinsics={**K_SMALL, "depth_scale": 1000},
                    intrinsics_name="intrinsics.yaml")
    ds = TUMDataset(root)
    assert ds.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, W, H)
    assert ds[0].depth_m[H - 1, W - 1] == pytest.approx(5.0)


def test_resize_with_intrinsics(tmp_path):
    ts = stamps(2)
    root = make_seq(tmp_path / "seq", ts, ts)
    ds = TUMDataset(root, width=16, height=12)
    f = ds[0]
    assert f.rgb.shape == (12, 16, 3) and f.depth_m.shape == (12, 16)
    expected = Intrinsics(**K_SMALL).scaled(16, 12)
    assert ds.intrinsics == expected == f.intrinsics
    assert expected.cx == pytest.approx((15.5 + 0.5) * 0.5 - 0.5)
    assert set(np.unique(f.depth_m)) <= {0.0, np.float32(1.0)}        # nearest: no blended depths
    # area-averaged colour: each output pixel is the mean of a 2x2 block
    src = _rgb_image(0, W, H)[..., ::-1].astype(np.float64)
    np.testing.assert_allclose(f.rgb[3, 5], src[6:8, 10:12].mean(axis=(0, 1)), atol=1)
    assert TUMDataset(root, width=16).intrinsics.height == 12          # aspect kept
    # The sensor's images travel beside the resized ones (tracking's feature guess reads them).
    source = f.extras["source"]
    assert source.rgb.shape == (H, W, 3) and source.depth_m.shape == (H, W)
    assert source.intrinsics == Intrinsics(**K_SMALL)
    np.testing.assert_allclose(source.rgb.astype(np.float64), src, atol=0)
    assert "source" not in TUMDataset(root)[0].extras                    # no resize, nothing kept twice


# ---------------------------------------------------------------------------------------
# ground truth
# ---------------------------------------------------------------------------------------
def _quat_z(deg):
    return [0.0, 0.0, math.sin(math.radians(deg) / 2), math.cos(math.radians(deg) / 2)]


def test_gt_interpolation_matches_hand_computed_value(tmp_path):
    gt = [[100.000, 0.0, 0.0, 0.0, *_quat_z(0)],
          [100.010, 1.0, 2.0, -1.0, *_quat_z(90)],
          [100.200, 5.0, 5.0, 5.0, *_quat_z(0)]]      # 0.19 s gap after the second pose
    rgb = [100.004, 100.025, 100.100, 100.190]
    root = make_seq(tmp_path / "seq", rgb, rgb, gt=gt)
    ds = TUMDataset(root)
    assert ds.has_ground_truth
    # 100.004: between 100.000 and 100.010, alpha 0.4 -> t = 0.4 * (1, 2, -1), 36 deg about z
    T = ds[0].gt_pose_c2w
    c, s = math.cos(math.radians(36)), math.sin(math.radians(36))
    np.testing.assert_allclose(T[:3, 3], [0.4, 0.8, -0.4], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-9)
    # 100.025: bracket 100.010/100.200 is too wide -> nearest (100.010, 15 ms away)
    np.testing.assert_allclose(ds[1].gt_pose_c2w[:3, 3], [1.0, 2.0, -1.0])
    # 100.100: nothing within 20 ms -> None; 100.190: nearest is 100.200 (10 ms)
    assert ds[2].gt_pose_c2w is None
    np.testing.assert_allclose(ds[3].gt_pose_c2w[:3, 3], [5.0, 5.0, 5.0])
    traj = ds.gt_trajectory()
    assert len(traj) == 3 and traj.poses_c2w.shape == (3, 4, 4)
    np.testing.assert_allclose(traj.poses_c2w[1][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)


def test_gt_quaternion_sign_flip_takes_short_arc():
    from gassidy_core.data.base import Trajectory
    from gassidy_core.data.tum import tum_pose_to_matrix
    q1 = -np.array(_quat_z(20))                        # same rotation, opposite sign
    traj = Trajectory(np.array([0.0, 0.01]),
                      np.stack([tum_pose_to_matrix([0, 0, 0], _quat_z(0)), tum_pose_to_matrix([0, 0, 0], q1)]))
    R = PoseLookup(traj)(0.005)[:3, :3]
    assert math.degrees(math.atan2(R[1, 0], R[0, 0])) == pytest.approx(10.0)


# ---------------------------------------------------------------------------------------
# intrinsics by folder name, undistortion
# ---------------------------------------------------------------------------------------
def test_fr1_undistorts_rgb_and_depth(tmp_path):
    k = TUM_INTRINSICS["freiburg1"]
    # a small square seen at its distorted position must land at its pinhole position
    und_xy = np.array([[[80.0, 70.0]]])
    ray = np.array([[(und_xy[0, 0, 0] - k.cx) / k.fx, (und_xy[0, 0, 1] - k.cy) / k.fy, 1.0]])
    dist_xy, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), k.K, np.array(k.distortion))
    u, v = np.round(dist_xy[0, 0]).astype(int)
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[v - 3:v + 4, u - 3:u + 4] = 255
    depth = np.full((480, 640), 10000, np.uint16)
    depth[v - 3:v + 4, u - 3:u + 4] = 7000
    ts = stamps(1)
    root = make_seq(tmp_path / "rgbd_dataset_freiburg1_desk", ts, ts, size=(640, 480),
                    intrinsics=None, rgb_img=rgb, depth_img=depth)
    ds = TUMDataset(root)
    assert ds.raw_intrinsics == k and ds.intrinsics == k.undistorted()
    f = ds[0]
    assert not f.intrinsics.has_distortion
    assert (u, v) != (80, 70)                           # the lens really moves it here
    ys, xs = np.nonzero(f.rgb[..., 0] > 128)
    assert xs.mean() == pytest.approx(80.0, abs=1.0) and ys.mean() == pytest.approx(70.0, abs=1.0)
    assert set(np.unique(f.depth_m)) <= {0.0, np.float32(1.4), np.float32(2.0)}   # nearest only
    ys, xs = np.nonzero(f.depth_m == np.float32(1.4))
    assert xs.mean() == pytest.approx(80.0, abs=1.0) and ys.mean() == pytest.approx(70.0, abs=1.0)


@pytest.mark.parametrize("size", [None, (320, 240)])
def test_fr1_mask_of_the_raw_image_is_undistorted_with_the_frame(tmp_path, size):
    """A mask folder holds masks of the raw (distorted) images; on a distorted camera the
    mask must move with the pixels, or objects near the border are off by pixels."""
    from gassidy_core.segmentation.mask_folder import MaskFolderSegmenter, MaskFolderWriter
    from gassidy_core.segmentation.base import Instance

    k = TUM_INTRINSICS["freiburg1"]
    und_xy = (60.0, 50.0)                               # near a corner: the lens moves it most
    ray = np.array([[(und_xy[0] - k.cx) / k.fx, (und_xy[1] - k.cy) / k.fy, 1.0]])
    dist_xy, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), k.K, np.array(k.distortion))
    u, v = np.round(dist_xy[0, 0]).astype(int)
    assert abs(u - und_xy[0]) + abs(v - und_xy[1]) > 5     # the lens really moves it here
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[v - 6:v + 7, u - 6:u + 7] = 255
    ts = stamps(1)
    root = make_seq(tmp_path / "rgbd_dataset_freiburg1_desk", ts, ts, size=(640, 480),
                    intrinsics=None, rgb_img=rgb)
    raw_mask = np.zeros((480, 640), bool)
    raw_mask[v - 6:v + 7, u - 6:u + 7] = True            # the square where the raw image has it
    with MaskFolderWriter(root / "masks") as w:
        w.write(f"{ts[0]:.6f}", [Instance(id=1, class_name="person", score=1.0, mask=raw_mask)], shape=(480, 640))
    opts = {} if size is None else {"width": size[0], "height": size[1]}
    f = TUMDataset(root, **opts)[0]
    (inst,) = MaskFolderSegmenter(root / "masks", resize_to_frame=size is not None).segment(f)
    scale = 1.0 if size is None else size[0] / 640
    ys, xs = np.nonzero(inst.mask)
    # the mask's centre is where the pinhole model puts the square (cv2.projectPoints above)
    assert xs.mean() == pytest.approx((und_xy[0] + 0.5) * scale - 0.5, abs=1.0)
    assert ys.mean() == pytest.approx((und_xy[1] + 0.5) * scale - 0.5, abs=1.0)
    bright = f.rgb[..., 0] > 128
    iou = (bright & inst.mask).sum() / (bright | inst.mask).sum()
    assert iou > 0.6, iou                               # and it covers the square in the frame (the raw mask: 0.12)


def test_intrinsics_by_folder_name():
    from gassidy_core.data.tum import tum_intrinsics_for
    assert tum_intrinsics_for("rgbd_dataset_freiburg2_xyz").fx == 520.9
    assert tum_intrinsics_for("rgbd_dataset_freiburg3_walking_static") == Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480)
    assert tum_intrinsics_for("my_synthetic_room") is None


# ---------------------------------------------------------------------------------------
# BONN
# ---------------------------------------------------------------------------------------
def test_bonn_marker_to_camera_correction():
    rng = np.random.default_rng(3)
    from gassidy_core.data.tum import quat_to_matrix
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rng.normal(size=4))
    T[:3, 3] = rng.normal(size=3)
    C = marker_to_camera(T[None])[0]
    np.testing.assert_allclose(C[:3, :3] @ C[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(C[:3, :3]) == pytest.approx(1.0)
    # the published product, with its (scaled) rotation block normalised afterwards
    P = T_ROS @ T @ T_ROS @ T_M
    u, _, vt = np.linalg.svd(P[:3, :3])
    np.testing.assert_allclose(C[:3, :3], u @ vt, atol=1e-12)
    np.testing.assert_allclose(C[:3, 3], P[:3, 3], atol=1e-12)


def test_bonn_folder_uses_bonn_camera_and_corrected_gt(tmp_path):
    ts = stamps(2)
    gt = [[ts[0], 1.0, 2.0, 3.0, 0, 0, 0, 1], [ts[1], 1.0, 2.0, 3.0, 0, 0, 0, 1]]
    root = make_seq(tmp_path / "rgbd_bonn_balloon", ts, ts, gt=gt, size=(640, 480), intrinsics=None)
    ds = open_dataset(root)
    assert isinstance(ds, BonnDataset)
    assert ds.raw_intrinsics == BONN_INTRINSICS and not ds.intrinsics.has_distortion
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(ds[0].gt_pose_c2w, marker_to_camera(T[None])[0], atol=1e-9)
    np.testing.assert_allclose(ds.gt_trajectory().poses_c2w[0], ds[0].gt_pose_c2w, atol=1e-9)


@pytest.mark.parametrize("name", ["my_bonn_recording", "rgbd_dataset_freiburg1_mine"])
def test_calibration_file_wins_over_the_folder_name(tmp_path, name):
    # An own recording whose name happens to contain "bonn" or "freiburg1" must use its
    # own calibration and get no BONN marker-to-camera pose correction.
    ts = stamps(2)
    gt = [[ts[0], 1.0, 2.0, 3.0, 0, 0, 0, 1], [ts[1], 1.0, 2.0, 3.0, 0, 0, 0, 1]]
    root = make_seq(tmp_path / name, ts, ts, gt=gt)
    ds = open_dataset(root)
    assert not isinstance(ds, BonnDataset)
    assert (ds.intrinsics.fx, ds.intrinsics.cx) == (K_SMALL["fx"], K_SMALL["cx"])
    assert not ds.intrinsics.has_distortion
    np.testing.assert_allclose(ds[0].gt_pose_c2w[:3, 3], [1.0, 2.0, 3.0], atol=1e-9)


# ---------------------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------------------
def test_registry_names_and_roots(tmp_path, monkeypatch):
    assert SEQUENCES["tum/walk_half"] == "rgbd_dataset_freiburg3_walking_halfsphere"
    assert SEQUENCES["tum/fr3_office"] == "rgbd_dataset_freiburg3_long_office_household"
    assert SEQUENCES["bonn/ps_track"] == "rgbd_bonn_person_tracking"
    assert SEQUENCES["bonn/mv_box2"] == "rgbd_bonn_moving_nonobstructing_box2"
    ts = stamps(2)
    make_seq(tmp_path / "tum" / "rgbd_dataset_freiburg3_walking_xyz", ts, ts, size=(640, 480), intrinsics=None)
    ds = open_dataset("tum/walk_xyz", data_root=tmp_path, max_frames=1)
    assert isinstance(ds, TUMDataset) and len(ds) == 1
    assert ds.name == "rgbd_dataset_freiburg3_walking_xyz" and ds.intrinsics == TUM_INTRINSICS["freiburg3"]
    monkeypatch.setenv("GASSIDY_DATA", str(tmp_path / "tum"))
    assert resolve("tum/walk_xyz") == tmp_path / "tum" / "rgbd_dataset_freiburg3_walking_xyz"
    assert len(open_dataset("rgbd_dataset_freiburg3_walking_xyz")) == 2     # official name under the root


def test_registry_missing_folder_and_unknown_name(tmp_path):
    with pytest.raises(DatasetError) as e:
        open_dataset("tum/walk_static", data_root=tmp_path)
    msg = str(e.value)
    assert str(tmp_path / "rgbd_dataset_freiburg3_walking_static") in msg
    assert "rgb.txt" in msg and "depth.txt" in msg and "groundtruth.txt" in msg
    assert "https://cvg.cit.tum.de/data/datasets/rgbd-dataset/download" in msg
    with pytest.raises(DatasetError, match=r"ipb\.uni-bonn\.de/data/rgbd-dynamic-dataset"):
        open_dataset("bonn/balloon", data_root=tmp_path)
    with pytest.raises(DatasetError) as e:
        open_dataset("tum/walking_nowhere", data_root=tmp_path)
    assert "unknown dataset name" in str(e.value) and "tum/walk_xyz" in str(e.value)
    with pytest.raises(DatasetError, match="dataset folder not found"):
        TUMDataset(tmp_path / "absent")
    ts = stamps(1)
    make_seq(tmp_path / "rgbd_dataset_freiburg3_sitting_xyz", ts, ts, size=(640, 480), intrinsics=None)
    with pytest.raises(DatasetError, match="unknown dataset option.*strid"):
        open_dataset("tum/sit_xyz", data_root=tmp_path, strid=2)


# ---------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------
def test_empty_and_malformed_index_files(tmp_path):
    root = make_seq(tmp_path / "a", stamps(3), stamps(3))
    (root / "rgb.txt").write_text("# only a comment\n\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt: no entries"):
        TUMDataset(root)
    root = make_seq(tmp_path / "b", stamps(3), stamps(3))
    lines = (root / "depth.txt").read_text().splitlines()
    lines[3] = "100.0333 "                       # file line 4: filename missing
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"depth\.txt line 4: expected 'timestamp filename'"):
        TUMDataset(root)
    root = make_seq(tmp_path / "c", stamps(3), stamps(3))
    (root / "rgb.txt").write_text("# x\nabc rgb/a.png\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt line 2: timestamp 'abc' is not a number"):
        TUMDataset(root)
    root = make_seq(tmp_path / "d", stamps(2), stamps(2), gt=[[100.0, 0, 0, 0, 0, 0, 0, 1]])
    with open(root / "groundtruth.txt", "a") as f:
        f.write("100.01 1 2 3 0 0 0\n")
    with pytest.raises(DatasetError, match=r"groundtruth\.txt line 4: expected"):
        TUMDataset(root)
    root = make_seq(tmp_path / "e", stamps(2), stamps(2))
    (root / "depth.txt").unlink()
    with pytest.raises(DatasetError, match=r"depth\.txt not found and no associations\.txt"):
        TUMDataset(root)


def test_corrupt_png_and_missing_file(tmp_path, caplog):
    ts = stamps(3)
    root = make_seq(tmp_path / "seq", ts, ts)
    bad = root / f"rgb/{ts[1]:.6f}.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    (root / f"depth/{ts[2]:.6f}.png").unlink()
    with caplog.at_level(logging.WARNING, logger="gassidy.data"):
        ds = TUMDataset(root)
    assert len(ds) == 2 and "1 of 3 frames dropped: image file missing" in caplog.text
    ds[0]
    with pytest.raises(DatasetError) as e:
        ds[1]
    assert str(bad) in str(e.value) and "cannot be decoded" in str(e.value)
    with pytest.raises(DatasetError):
        list(ds)
    skipping = TUMDataset(root, skip_bad_frames=True)
    with caplog.at_level(logging.WARNING, logger="gassidy.data"):
        assert [f.timestamp for f in skipping] == pytest.approx([ts[0]])
    assert "frame 1 of seq skipped" in caplog.text


def test_depth_not_16bit_names_file_and_dtype(tmp_path):
    ts = stamps(1)
    root = make_seq(tmp_path / "seq", ts, ts, depth_img=np.full((H, W), 40, np.uint8))
    with pytest.raises(DatasetError) as e:
        TUMDataset(root)[0]
    assert f"depth/{ts[0]:.6f}.png" in str(e.value) and "uint8" in str(e.value)


def test_rgb_depth_size_mismatch(tmp_path):
    ts = stamps(1)
    root = make_seq(tmp_path / "seq", ts, ts, depth_img=np.zeros((H, W + 2), np.uint16))
    with pytest.raises(DatasetError) as e:
        TUMDataset(root)[0]
    msg = str(e.value)
    assert "size mismatch" in msg and f"{W}x{H}" in msg and f"{W + 2}x{H}" in msg and "rgb/" in msg


def test_generic_folder_without_intrinsics(tmp_path):
    root = make_seq(tmp_path / "my_room", stamps(1), stamps(1), intrinsics=None)
    with pytest.raises(DatasetError) as e:
        TUMDataset(root)
    msg = str(e.value)
    assert str(root / "intrinsics.json") in msg and "fx, fy, cx, cy, width, height" in msg
    (root / "intrinsics.json").write_text(json.dumps({"fx": 1, "fy": 1}))
    with pytest.raises(DatasetError, match="missing key"):
        TUMDataset(root)


# ---------------------------------------------------------------------------------------
# real TUM data (fr3 walking_xyz material in ../shared/data)
# ---------------------------------------------------------------------------------------
REAL = SHARED_DATA / "tum_fr3_walking_xyz"


def _need_real():
    if not (REAL / "groundtruth.txt").is_file() or not (REAL / "frames").is_dir():
        pytest.skip(f"real TUM reference data not found at {REAL}")


@pytest.fixture
def real_seq(tmp_path):
    _need_real()
    root = tmp_path / "rgbd_dataset_freiburg3_walking_xyz"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for t in ("1341846313.592026", "1341846325.417931"):
        shutil.copyfile(REAL / f"frames/rgb/{t}.png", root / f"rgb/{t}.png")
    shutil.copyfile(REAL / "frames/depth/1341846313.592088.png", root / "depth/1341846313.592088.png")
    # the later rgb frame gets its real partner's timestamp (associations.txt line 340) and,
    # since only one real depth frame exists here, a copy of that frame: used for its pose only
    shutil.copyfile(REAL / "frames/depth/1341846313.592088.png", root / "depth/1341846325.417990.png")
    (root / "rgb.txt").write_text("# color images\n1341846313.592026 rgb/1341846313.592026.png\n"
                                  "1341846325.417931 rgb/1341846325.417931.png\n")
    (root / "depth.txt").write_text("# depth maps\n1341846313.592088 depth/1341846313.592088.png\n"
                                    "1341846325.417990 depth/1341846325.417990.png\n")
    shutil.copyfile(REAL / "groundtruth.txt", root / "groundtruth.txt")
    return root


def _independent_gt(ts_query):
    """GT interpolated with scipy's Slerp + np.interp, bracketing poses each < 20 ms away."""
    from scipy.spatial.transform import Rotation, Slerp
    g = np.loadtxt(REAL / "groundtruth.txt")
    t, p, q = g[:, 0], g[:, 1:4], g[:, 4:8]
    slerp = Slerp(t, Rotation.from_quat(q))
    out = []
    for tq in ts_query:
        k = np.searchsorted(t, tq)
        if 0 < k < len(t) and tq - t[k - 1] < 0.02 and t[k] - tq < 0.02:
            T = np.eye(4)
            T[:3, :3] = slerp([tq]).as_matrix()[0]
            T[:3, 3] = [np.interp(tq, t, p[:, i]) for i in range(3)]
            out.append(T)
        else:
            out.append(None)
    return out


def test_real_fr3_frame(real_seq):
    ds = open_dataset(real_seq)
    assert isinstance(ds, TUMDataset) and ds.intrinsics == TUM_INTRINSICS["freiburg3"]
    assert len(ds) == 2
    f = ds[0]
    assert f.timestamp == pytest.approx(1341846313.592026, abs=1e-6)
    assert f.extras["depth_timestamp"] == pytest.approx(1341846313.592088, abs=1e-6)
    assert f.rgb.shape == (480, 640, 3) and f.depth_m.shape == (480, 640)
    valid = f.depth_m > 0
    assert valid.mean() == pytest.approx(0.70, abs=0.05)
    assert float(np.median(f.depth_m[valid])) == pytest.approx(2.62, abs=0.05)
    # the first frames precede the ground truth (it starts at .6378, 46 ms later): no pose
    assert f.gt_pose_c2w is None
    ref = _independent_gt([1341846325.417931])[0]
    assert ref is not None
    np.testing.assert_allclose(ds[1].gt_pose_c2w, ref, atol=1e-6)
    assert len(ds.gt_trajectory()) == 2884


def test_real_gt_lookup_over_all_frames():
    _need_real()
    ts_rgb = np.loadtxt(REAL / "associations.txt", usecols=0)
    lookup = PoseLookup(read_groundtruth(REAL / "groundtruth.txt"))
    refs = _independent_gt(ts_rgb)
    n_interp = 0
    for t, ref in zip(ts_rgb, refs):
        got = lookup(t)
        if ref is None:
            continue        # the nearest-pose fallback is covered by the synthetic test
        n_interp += 1
        np.testing.assert_allclose(got, ref, atol=1e-6)
    assert n_interp > 800


@pytest.mark.parametrize("seq", ["walking_xyz", "walking_static", "walking_halfsphere", "walking_rpy",
                                 "sitting_static", "sitting_xyz", "sitting_halfsphere", "sitting_rpy"])
def test_association_lists_reproduced(seq):
    path = SHARED_DATA / "tum_fr3_associations" / f"fr3_{seq}.txt"
    if not path.is_file():
        pytest.skip(f"association list not found at {path}")
    cols = np.loadtxt(path, usecols=(0, 2))
    a, b = cols[:, 0].tolist(), cols[:, 1].tolist()
    perm = np.random.default_rng(0).permutation(len(a))     # input order must not matter
    pa = [a[i] for i in perm]
    got = sorted((pa[i], b[j]) for i, j in associate(pa, b))
    assert got == sorted(zip(a, b))
    if seq == "walking_xyz":
        assert len(got) == 827


# ---------------------------------------------------------------------------------------
# prefetcher
# ---------------------------------------------------------------------------------------
def test_prefetch_order_and_dataset(tmp_path):
    ts = stamps(6)
    root = make_seq(tmp_path / "seq", ts, ts)
    ds = TUMDataset(root)
    with Prefetcher(ds, depth=2) as pf:
        got = [f.timestamp for f in pf]
    assert got == pytest.approx(ts)
    assert list(Prefetcher(range(50), depth=3)) == list(range(50))
    assert list(Prefetcher(range(5), depth=0)) == list(range(5))


class Boom(RuntimeError):
    pass


def _failing(n_ok):
    for i in range(n_ok):
        yield i
    raise Boom(f"frame {n_ok} is broken")


def test_prefetch_exception_at_the_right_frame():
    got = []
    with pytest.raises(Boom, match="frame 4 is broken"):
        for x in Prefetcher(_failing(4), depth=2):
            got.append(x)
    assert got == [0, 1, 2, 3]
    got = []
    with pytest.raises(Boom):
        for x in Prefetcher(_failing(3), depth=0):
            got.append(x)
    assert got == [0, 1, 2]


def test_prefetch_dataset_error_propagates(tmp_path):
    ts = stamps(3)
    root = make_seq(tmp_path / "seq", ts, ts)
    (root / f"rgb/{ts[2]:.6f}.png").write_bytes(b"not a png")
    got = []
    with pytest.raises(DatasetError, match="cannot be decoded"):
        for f in Prefetcher(TUMDataset(root), depth=4):
            got.append(f.index)
    assert got == [0, 1]


def test_prefetch_close_with_slow_consumer_ends_thread():
    produced = []

    def endless():
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    pf = Prefetcher(endless(), depth=3, poll_s=0.01)
    it = iter(pf)
    assert next(it) == 0
    time.sleep(0.1)                                   # slow consumer: the worker fills the queue
    assert pf.alive and len(produced) <= 3 + 2       # bounded: it waits, it does not run ahead
    t0 = time.monotonic()
    pf.close()
    assert not pf.alive and time.monotonic() - t0 < 1.0
    # leaving a for-loop early closes it too
    pf2 = Prefetcher(endless(), depth=2, poll_s=0.01)
    for x in pf2:
        if x >= 1:
            break
    deadline = time.monotonic() + 2
    while pf2.alive and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not pf2.alive
    assert all(t.name != "gassidy-prefetch" or not t.is_alive() for t in threading.enumerate())
