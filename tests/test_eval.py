"""Metrics: ATE against evo's own API, association against TUM's associate.py algorithm,
SSIM against scikit-image and closed forms, PSNR closed forms, decision precision/recall
on hand-made cases, and the `gassidy eval` command."""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest
from tum_reference import tum_associate
from scipy.spatial.transform import Rotation

from app.cli import main
from gassidy_core.errors import DatasetError
from gassidy_core.eval import images
from gassidy_core.eval.decisions import FrameLabels, load_labels, score_frame, score_sequence
from gassidy_core.eval.images import lpips_or_none, psnr, ssim
from gassidy_core.eval.trajectory import (Trajectory, associate, ate_so_far, compute_ate,
                                          load_tum_trajectory)

from shared_material import SHARED
WALK_XYZ = SHARED / "data" / "tum_fr3_walking_xyz"
DYNASLAM = WALK_XYZ / "reference_trajectories" / "dynaslam_CameraTrajectory.txt"


# ----------------------------------------------------------------------------- helpers


def _random_trajectory(n: int, seed: int, dt_s: float = 1 / 30) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    # a smooth hand-held path: random walk in position and orientation
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    poses[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)).as_matrix()
    return Trajectory(1000.0 + dt_s * np.arange(n), poses, f"random-{seed}")


def _write_tum(path: Path, traj: Trajectory) -> Path:
    q = Rotation.from_matrix(traj.poses_c2w[:, :3, :3]).as_quat()  # x y z w
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*p[:3, 3], *qq))
              for t, p, qq in zip(traj.timestamps, traj.poses_c2w, q)]
    path.write_text("\n".join(lines) + "\n")
    return path


def _evo_ate_m(gt_file: Path, est_file: Path, max_diff: float = 0.02):
    """Independent reference: evo's file reader, association, alignment and APE."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    gt = file_interface.read_tum_trajectory_file(str(gt_file))
    est = file_interface.read_tum_trajectory_file(str(est_file))
    gt, est = sync.associate_trajectories(gt, est, max_diff=max_diff)
    est.align(gt, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    return ape.get_all_statistics(), est.num_poses


# ----------------------------------------------------------------------------- ATE


@pytest.mark.skipif(not DYNASLAM.is_file(), reason=f"published DynaSLAM trajectory not found under {SHARED}")
def test_dynaslam_walking_xyz_ate_equals_evo():
    gt_file = WALK_XYZ / "groundtruth.txt"
    result = compute_ate(load_tum_trajectory(gt_file), load_tum_trajectory(DYNASLAM))
    stats, evo_pairs = _evo_ate_m(gt_file, DYNASLAM)
    assert result.pairs == evo_pairs
    assert abs(result.rmse_cm / 100 - stats["rmse"]) < 1e-4
    assert abs(result.std_cm / 100 - stats["std"]) < 1e-4
    assert abs(result.max_cm / 100 - stats["max"]) < 1e-4
    assert 1.0 < result.rmse_cm < 2.5  # DynaSLAM's paper reports 1.5 cm on fr3/walking_xyz


def test_random_trajectory_with_noise_equals_evo(tmp_path):
    gt = _random_trajectory(400, seed=1)
    rng = np.random.default_rng(2)
    est_poses = gt.poses_c2w.copy()
    est_poses[:, :3, 3] += rng.normal(0, 0.02, (len(gt), 3))
    # a time jitter inside the tolerance, so that association is exercised too
    est = Trajectory(gt.timestamps + rng.uniform(-0.004, 0.004, len(gt)), est_poses, "est")
    gt_file, est_file = _write_tum(tmp_path / "gt.txt", gt), _write_tum(tmp_path / "est.txt", est)
    result = compute_ate(load_tum_trajectory(gt_file), load_tum_trajectory(est_file))
    stats, evo_pairs = _evo_ate_m(gt_file, est_file)
    assert result.pairs == evo_pairs == len(gt)
    for ours, theirs in [(result.rmse_cm, "rmse"), (result.mean_cm, "mean"), (result.median_cm, "median"),
                         (result.std_cm, "std"), (result.max_cm, "max")]:
        assert abs(ours / 100 - stats[theirs]) < 1e-7, theirs


def test_rigidly_moved_estimate_has_zero_ate():
    gt = _random_trajectory(300, seed=3)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=4).as_matrix()
    T[:3, 3] = (3.0, -2.0, 5.0)
    est = Trajectory(gt.timestamps, T[None] @ gt.poses_c2w, "moved")
    result = compute_ate(gt, est)
    assert result.pairs == 300
    assert result.rmse_cm < 1e-8 and result.max_cm < 1e-8
    # the alignment undoes the motion, for the orientations too
    np.testing.assert_allclose(result.aligned_est.poses_c2w, gt.poses_c2w, atol=1e-9)


def test_noise_of_known_level_gives_that_rmse():
    n, sigma_m = 5000, 0.01
    gt = _random_trajectory(n, seed=5)
    rng = np.random.default_rng(6)
    est_poses = gt.poses_c2w.copy()
    est_poses[:, :3, 3] += rng.normal(0, sigma_m, (n, 3))
    result = compute_ate(gt, Trajectory(gt.timestamps, est_poses, "noisy"))
    expected_cm = 100 * sigma_m * np.sqrt(3)  # isotropic 3D noise: E|e|^2 = 3 sigma^2
    assert abs(result.rmse_cm - expected_cm) < 0.03 * expected_cm


def test_association_drops_pairs_beyond_tolerance_and_uses_each_gt_once():
    gt_t = np.arange(10) * 0.1
    # offsets 0.015 s (kept), 0.025 s (dropped); est 5 and 6 both nearest to gt 5
    est_t = np.array([0.0 + 0.015, 0.1 + 0.025, 0.2 - 0.019, 0.3 - 0.021, 0.5 + 0.001, 0.5 + 0.005])
    est_idx, gt_idx = associate(est_t, gt_t, max_dt=0.02)
    assert list(zip(est_idx.tolist(), gt_idx.tolist())) == [(0, 0), (2, 2), (4, 5)]


def test_association_matches_tum_associate_on_random_stamps():
    rng = np.random.default_rng(7)
    gt_t = np.sort(rng.uniform(0, 5, 300))
    est_t = rng.uniform(0, 5, 120)  # unsorted on purpose
    est_idx, gt_idx = associate(est_t, gt_t, max_dt=0.02)
    got = sorted((float(est_t[i]), float(gt_t[j])) for i, j in zip(est_idx, gt_idx))
    assert len(got) > 30 and got == tum_associate(est_t.tolist(), gt_t.tolist(), 0.0, 0.02)
    assert list(est_idx) == sorted(est_idx)  # sorted by estimate index


def test_fewer_than_three_pairs_names_both_files():
    gt = _random_trajectory(50, seed=8)
    est = Trajectory(gt.timestamps[:2] + 0.001, gt.poses_c2w[:2], "/tmp/my_estimate.txt")
    gt = Trajectory(gt.timestamps, gt.poses_c2w, "/tmp/my_groundtruth.txt")
    with pytest.raises(DatasetError, match="my_estimate.txt.*my_groundtruth.txt"):
        compute_ate(gt, est)


def test_malformed_line_names_file_and_line(tmp_path):
    f = tmp_path / "traj.txt"
    f.write_text("# header\n1.0 0 0 0 0 0 0 1\n\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"traj.txt:4: expected 8 numbers"):
        load_tum_trajectory(f)
    f.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 zero 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"traj.txt:2: not a number"):
        load_tum_trajectory(f)
    with pytest.raises(DatasetError, match="missing.txt: trajectory file not found"):
        load_tum_trajectory(tmp_path / "missing.txt")


def test_loaded_quaternions_are_scalar_last(tmp_path):
    f = tmp_path / "t.txt"
    s = np.sqrt(0.5)  # 90 degrees about z: qz = qw = sqrt(1/2)
    f.write_text(f"5.0 1 2 3 0 0 {s} {s}\n")
    traj = load_tum_trajectory(f)
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], dtype=float)
    np.testing.assert_allclose(traj.poses_c2w[0], expected, atol=1e-12)
    assert traj.timestamps[0] == 5.0


def test_ate_so_far_equals_full_ate_on_the_prefix():
    gt = _random_trajectory(200, seed=9, dt_s=0.01)
    rng = np.random.default_rng(10)
    est_poses = gt.poses_c2w[::3].copy()
    est_poses[:, :3, 3] += rng.normal(0, 0.02, (est_poses.shape[0], 3))
    est_t = gt.timestamps[::3] + 0.002
    assert ate_so_far(est_t[:2], est_poses[:2], gt) is None
    k = 40
    full = compute_ate(gt, Trajectory(est_t[:k], est_poses[:k], "prefix"))
    assert ate_so_far(est_t[:k], est_poses[:k], gt) == pytest.approx(full.rmse_cm, rel=1e-12)
    assert ate_so_far(est_t[:k], est_poses[:k, :3, 3], gt) == pytest.approx(full.rmse_cm, rel=1e-12)


# ----------------------------------------------------------------------------- CLI


def test_eval_command_text_and_json(tmp_path, capsys):
    gt = _random_trajectory(100, seed=11)
    est_poses = gt.poses_c2w.copy()
    est_poses[:, :3, 3] += np.random.default_rng(12).normal(0, 0.01, (100, 3))
    gt_file = _write_tum(tmp_path / "gt.txt", gt)
    est_file = _write_tum(tmp_path / "est.txt", Trajectory(gt.timestamps, est_poses))
    stats, _ = _evo_ate_m(gt_file, est_file)

    assert main(["eval", "--gt", str(gt_file), "--est", str(est_file)]) == 0
    out = capsys.readouterr().out
    assert "ATE RMSE" in out and f"{stats['rmse'] * 100:.3f} cm" in out and "100 pairs" in out

    assert main(["eval", "--gt", str(gt_file), "--est", str(est_file), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"ate_rmse_cm", "ate_std_cm", "ate_mean_cm", "ate_median_cm", "ate_max_cm", "pairs"} <= set(report)
    assert report["pairs"] == 100
    assert report["ate_rmse_cm"] == pytest.approx(stats["rmse"] * 100, abs=1e-6)
    assert report["ate_std_cm"] == pytest.approx(stats["std"] * 100, abs=1e-6)


def test_eval_command_missing_file_exits_2_naming_it(tmp_path, capsys):
    gt_file = _write_tum(tmp_path / "gt.txt", _random_trajectory(10, seed=13))
    assert main(["eval", "--gt", str(gt_file), "--est", str(tmp_path / "nope.txt")]) == 2
    err = capsys.readouterr().err
    assert "nope.txt" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- images


def _test_images(seed: int, shape=(48, 64, 3)) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    base = 0.5 + 0.3 * np.sin(xx / 5.0)[..., None] * np.cos(yy / 7.0)[..., None] * np.ones(shape[2])
    a = np.clip(base + rng.normal(0, 0.05, shape), 0, 1)
    b = np.clip(0.9 * base + 0.05 + rng.normal(0, 0.08, shape), 0, 1)
    return a, b


def test_ssim_matches_scikit_image():
    skm = pytest.importorskip("skimage.metrics", reason="scikit-image not installed (pip install scikit-image)")
    a, b = _test_images(0)
    kwargs = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1.0)
    ref = skm.structural_similarity(a, b, channel_axis=-1, **kwargs)
    assert ssim(a, b) == pytest.approx(ref, abs=1e-10)
    ref_grey = skm.structural_similarity(a[..., 0], b[..., 0], **kwargs)
    assert ssim(a[..., 0], b[..., 0]) == pytest.approx(ref_grey, abs=1e-10)
    # masked: scikit-image's full SSIM map, averaged over the masked pixels it defines
    _, full = skm.structural_similarity(a, b, channel_axis=-1, full=True, **kwargs)
    mask = np.zeros(a.shape[:2], dtype=bool)
    mask[10:40, 3:30] = True
    inner = np.zeros_like(mask)
    inner[5:-5, 5:-5] = True
    ref_masked = full.mean(axis=2)[mask & inner].mean()
    assert ssim(a, b, mask) == pytest.approx(ref_masked, abs=1e-10)


def test_ssim_closed_forms():
    a, _ = _test_images(1)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    # constant images: no variance, SSIM = luminance term (2 mu_a mu_b + C1) / (mu_a^2 + mu_b^2 + C1)
    x, y, c1 = 0.3, 0.7, 0.01 ** 2
    const_a, const_b = np.full((20, 20, 3), x), np.full((20, 20, 3), y)
    assert ssim(const_a, const_b) == pytest.approx((2 * x * y + c1) / (x * x + y * y + c1), abs=1e-12)
    mask = np.zeros((20, 20), dtype=bool)
    mask[:4] = True  # only the border, where the SSIM map is not defined
    assert ssim(const_a, const_b, mask) is None


def test_psnr_closed_forms_and_mask():
    a, _ = _test_images(2)
    a = np.clip(a, 0, 0.8)
    assert psnr(a, a) == float("inf")
    assert psnr(a, a + 0.1) == pytest.approx(20.0, abs=1e-9)    # 10 log10(1 / 0.1^2)
    b = a.copy()
    mask = np.zeros(a.shape[:2], dtype=bool)
    mask[:, :20] = True
    b[~mask] += 0.2                                             # error only outside the mask
    assert psnr(a, b, mask) == float("inf")
    assert psnr(a, b, ~mask) == pytest.approx(10 * np.log10(1 / 0.04), abs=1e-9)
    assert psnr(a, b, np.zeros_like(mask)) is None


def test_image_inputs_uint8_torch_and_errors():
    torch = pytest.importorskip("torch")
    a, b = _test_images(3)
    a8, b8 = (a * 255).round().astype(np.uint8), (b * 255).round().astype(np.uint8)
    assert psnr(a8, b8) == pytest.approx(psnr(a8 / 255.0, b8 / 255.0), abs=1e-12)
    assert ssim(torch.from_numpy(a), torch.from_numpy(b)) == pytest.approx(ssim(a, b), abs=1e-12)
    with pytest.raises(ValueError, match="differ in shape"):
        psnr(a, b[:10])
    with pytest.raises(ValueError, match="mask must be boolean"):
        psnr(a, b, np.ones(a.shape[:2]))


def test_lpips_is_none_with_one_log_line_when_unavailable(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "lpips", None)  # makes `import lpips` raise ImportError
    monkeypatch.setattr(images, "_lpips_state", {})
    a, b = _test_images(4)
    with caplog.at_level(logging.INFO, logger="gassidy.eval"):
        assert lpips_or_none(a, b) is None
        assert lpips_or_none(a, b) is None
    assert len([r for r in caplog.records if "LPIPS" in r.getMessage()]) == 1


# ----------------------------------------------------------------------------- decisions


def _labels(present, moving) -> FrameLabels:
    return FrameLabels(frozenset(present), frozenset(moving))


def test_frame_precision_recall_conventions():
    s = score_frame("f", [2, 3], _labels([1, 2, 3], [2, 1]))
    assert (s.true_positives, s.false_positives, s.false_negatives) == (1, 1, 1)
    assert s.precision == 0.5 and s.recall == 0.5
    s = score_frame("f", [], _labels([1, 2], []))           # nothing predicted, nothing moving
    assert s.precision is None and s.recall is None
    s = score_frame("f", [1], _labels([1, 2], []))          # a static object excluded
    assert s.precision == 0.0 and s.recall is None
    s = score_frame("f", [], _labels([1, 2], [2]))          # a mover missed
    assert s.precision is None and s.recall == 0.0
    # ids out of view are not scored: excluded 9 (left the view), moving 7 (not in view)
    s = score_frame("f", [2, 9], _labels([1, 2], [2, 7]))
    assert (s.true_positives, s.false_positives, s.false_negatives) == (1, 0, 0)
    assert s.precision == 1.0 and s.recall == 1.0


def test_sequence_is_micro_averaged(tmp_path):
    f = tmp_path / "labels.json"
    f.write_text(json.dumps({"a": {"present": [1, 2, 3], "moving": [1]},
                             "b": {"present": [1, 2], "moving": [1, 2]},
                             "c": {"present": [1], "moving": []},
                             "d": {"present": [1], "moving": [1]}}))
    labels = load_labels(f)
    seq = score_sequence({"a": [1, 2], "b": [1], "c": []}, labels)  # "d" not processed
    # a: tp1 fp1 fn0; b: tp1 fp0 fn1; c: none
    assert (seq.true_positives, seq.false_positives, seq.false_negatives) == (2, 1, 1)
    assert seq.precision == pytest.approx(2 / 3) and seq.recall == pytest.approx(2 / 3)
    # micro, not the mean of per-frame values (which would be (0.5 + 1) / 2 = 0.75)
    assert [s.precision for s in seq.frames] == [0.5, 1.0, None]
    empty = score_sequence({"c": []}, labels)
    assert empty.precision is None and empty.recall is None
    with pytest.raises(DatasetError, match="'zz'"):
        score_sequence({"zz": [1]}, labels)


def test_labels_file_errors(tmp_path):
    f = tmp_path / "labels.json"
    f.write_text(json.dumps({"a": {"present": [1]}}))
    with pytest.raises(DatasetError, match="labels.json: frame 'a' needs keys"):
        load_labels(f)
    f.write_text(json.dumps({"a": {"present": [1], "moving": ["x"]}}))
    with pytest.raises(DatasetError, match="'moving'"):
        load_labels(f)
    with pytest.raises(DatasetError, match="not found"):
        load_labels(tmp_path / "none.json")
