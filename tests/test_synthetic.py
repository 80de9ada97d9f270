"""The synthetic dynamic-scene generator: determinism, geometric consistency of poses /
depth / intrinsics, masks and motion labels, the sensor model, the TUM folder layout
and replaying a recorded camera path. Small images and few frames keep each test fast."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from gassidy_core.data.synthetic import SyntheticGenerator, generate_sequence
from gassidy_core.data.synthetic.sensor import DEPTH_SCALE, apply_depth_model, depth_noise_std
from gassidy_core.errors import ConfigError, DatasetError

from shared_material import SHARED
WALKING_XYZ_GT = SHARED / "data" / "tum_fr3_walking_xyz" / "groundtruth.txt"


def _runs(flags) -> list[tuple[bool, int]]:
    """Run-length encoding of a boolean sequence: [(value, length), ...]."""
    out: list[tuple[bool, int]] = []
    for f in flags:
        if out and out[-1][0] == f:
            out[-1] = (f, out[-1][1] + 1)
        else:
            out.append((bool(f), 1))
    return out


def test_same_seed_same_arrays_other_seed_other_texture_and_noise():
    a = generate_sequence("walking", n_frames=2, width=96, height=72, seed=3)
    b = generate_sequence("walking", n_frames=2, width=96, height=72, seed=3)
    c = generate_sequence("walking", n_frames=2, width=96, height=72, seed=4)
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth_m, fb.depth_m)
        np.testing.assert_array_equal(fa.gt_pose_c2w, fb.gt_pose_c2w)
        np.testing.assert_array_equal(fa.extras["instance_ids"], fb.extras["instance_ids"])
    assert a.labels == b.labels
    fa, fc = a.frames[0], c.frames[0]
    assert np.abs(fa.rgb.astype(int) - fc.rgb.astype(int)).mean() > 3.0
    both = (fa.depth_m > 0) & (fc.depth_m > 0)
    assert not np.array_equal(fa.depth_m[both], fc.depth_m[both])


def _warp_error(f0, f1, T0=None, T1=None) -> tuple[float, float]:
    """Back-project frame f0's noiseless depth with pose T0 (camera-to-world), project
    into f1 with T1, and compare colours on static background visible in both.
    Returns (mean abs colour difference, fraction of pixels compared)."""
    K = f0.intrinsics
    T0 = f0.gt_pose_c2w if T0 is None else T0
    T1 = f1.gt_pose_c2w if T1 is None else T1
    z = f0.extras["depth_true_m"].astype(np.float64)
    H, W = z.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)  # pixel centres at integer coordinates
    P = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z, np.ones_like(z)], -1).reshape(-1, 4)
    Q = (np.linalg.inv(T1) @ T0 @ P.T).T
    u1 = K.fx * Q[:, 0] / Q[:, 2] + K.cx
    v1 = K.fy * Q[:, 1] / Q[:, 2] + K.cy
    ui = np.clip(np.round(u1).astype(int), 0, W - 1)
    vi = np.clip(np.round(v1).astype(int), 0, H - 1)
    ok = (f0.extras["instance_ids"].ravel() == 0) & (z.ravel() > 0)
    ok &= (u1 > 1) & (u1 < W - 2) & (v1 > 1) & (v1 < H - 2)
    z1 = f1.extras["depth_true_m"][vi, ui]
    ok &= (np.abs(z1 - Q[:, 2]) < 0.01 * Q[:, 2]) & (f1.extras["instance_ids"][vi, ui] == 0)  # not occluded
    sampled = cv2.remap(f1.rgb.astype(np.float32), u1.reshape(H, W).astype(np.float32),
                        v1.reshape(H, W).astype(np.float32), cv2.INTER_LINEAR).reshape(-1, 3)
    return float(np.abs(sampled[ok] - f0.rgb.reshape(-1, 3)[ok]).mean()), float(ok.mean())


def test_depth_poses_and_intrinsics_are_consistent_between_frames():
    seq = generate_sequence("walking", n_frames=3, width=160, height=120, seed=0, fps=10)
    f = seq.frames
    assert np.linalg.norm(f[0].gt_pose_c2w[:3, 3] - f[1].gt_pose_c2w[:3, 3]) > 0.01  # the camera did move
    for k in range(2):
        err, frac = _warp_error(f[k], f[k + 1])
        assert frac > 0.5
        assert err < 4.5, f"static background colours disagree after warping {k}->{k + 1}: {err:.2f}"
        # the same check with no motion compensation, or with the target pose off by
        # one degree, is much worse: the test is sensitive to the conventions
        assert err < 0.6 * _warp_error(f[k], f[k + 1], T1=f[k].gt_pose_c2w)[0]
        off = np.eye(4)
        off[:3, :3] = Rotation.from_euler("y", 1.0, degrees=True).as_matrix()
        assert err < 0.6 * _warp_error(f[k], f[k + 1], T1=f[k + 1].gt_pose_c2w @ off)[0]


def test_walking_person_moves_pauses_and_the_chair_never_moves():
    seq = generate_sequence("walking", n_frames=100, width=64, height=48, seed=0, fps=10)
    assert seq.instances_classes == {1: "person", 2: "chair"}
    labels = [seq.labels[f.stem] for f in seq.frames]
    assert all(2 not in lab["moving"] for lab in labels)
    person_moving = [1 in lab["moving"] for lab in labels]
    assert np.mean(person_moving) > 0.5
    # a pause: a run of >= 1 s where the person stands still, between walking
    runs = _runs(person_moving)
    assert any(not v and n >= 10 for v, n in runs[1:-1]), runs
    for f, lab in zip(seq.frames, labels):
        inst = f.extras["instances"]
        assert [i.id for i in inst] == lab["present"]
        for i in inst:
            assert i.class_name == seq.instances_classes[i.id]
            np.testing.assert_array_equal(i.mask, f.extras["instance_ids"] == i.id)
            assert i.mask.any()


def test_moved_box_is_still_then_moving_then_still():
    seq = generate_sequence("moved_box", n_frames=30, width=48, height=36, seed=1)
    assert seq.instances_classes[1] == "box"
    labels = [seq.labels[f.stem] for f in seq.frames]
    runs = _runs([1 in lab["moving"] for lab in labels])
    assert [v for v, _ in runs] == [False, True, False], runs
    assert min(n for _, n in runs) >= 3
    assert all(2 not in lab["moving"] for lab in labels)


def test_static_variant_has_a_segmented_chair_and_nothing_moves():
    seq = generate_sequence("static", n_frames=4, width=64, height=48, seed=0)
    assert seq.instances_classes == {1: "chair"}
    for f in seq.frames:
        assert seq.labels[f.stem]["moving"] == []
        assert seq.labels[f.stem]["present"] == [1]


def test_crowd_is_as_hard_as_tum_walking():
    """The hard scene of the bench (`gassidy bench --suite synthetic`): two or more people
    close to the camera covering 20-40 % of the image, the camera at TUM walking speed
    (0.2-0.4 m/s)."""
    seq = generate_sequence("crowd", n_frames=30, width=64, height=48, seed=0)
    people = [i for i, c in seq.instances_classes.items() if c == "person"]
    assert len(people) >= 2
    coverage = [np.isin(f.extras["instance_ids"], people).mean() for f in seq.frames]
    assert 0.2 <= min(coverage) and max(coverage) <= 0.4, (min(coverage), max(coverage))
    positions = np.stack([f.gt_pose_c2w[:3, 3] for f in seq.frames])
    times = np.array([f.timestamp for f in seq.frames])
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) / np.diff(times)
    assert 0.2 <= speed.mean() <= 0.4, speed.mean()
    moving = [set(seq.labels[f.stem]["moving"]) for f in seq.frames]
    assert sum(len(m & set(people)) >= 2 for m in moving) >= len(moving) // 2  # people walk, not stand


def test_sensor_holes_range_and_noise_growing_with_depth():
    f = generate_sequence("walking", n_frames=1, width=160, height=120, seed=0).frames[0]
    invalid = (f.depth_m == 0).mean()
    assert 0.0 < invalid < 0.5
    assert f.depth_m.max() <= 4.5
    q = f.depth_m * DEPTH_SCALE
    np.testing.assert_allclose(q, np.round(q), atol=2e-3)  # representable in the 16-bit PNG
    # measured on frontal walls at two distances
    rng = np.random.default_rng(0)
    cos = np.ones((120, 160), np.float32)
    stds = []
    for z in (1.0, 3.5):
        d = apply_depth_model(np.full((120, 160), z, np.float32), cos, 160, rng)
        assert (d > 0).mean() > 0.9
        stds.append(d[d > 0].std())
    assert stds[1] > 3 * stds[0]
    assert stds[0] < 3 * depth_noise_std(np.array(1.0)) + 0.01
    far = apply_depth_model(np.full((120, 160), 4.8, np.float32), cos, 160, rng)
    assert not far.any()  # beyond the range: no depth
    grazing = apply_depth_model(np.full((120, 160), 2.0, np.float32), cos * 0.05, 160, rng)
    assert not grazing.any()


def _read_index(path: Path) -> list[list[str]]:
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def test_written_folder_has_the_tum_layout_and_reads_back(tmp_path):
    seq = generate_sequence("walking", n_frames=3, width=64, height=48, seed=2)
    out = seq.write(tmp_path / "seq")
    rgb_idx, depth_idx, gt_idx = (_read_index(out / n) for n in ("rgb.txt", "depth.txt", "groundtruth.txt"))
    assert len(rgb_idx) == len(depth_idx) == len(gt_idx) == 3
    assert (out / "rgb.txt").read_text().startswith("#")
    assert (out / "groundtruth.txt").read_text().splitlines()[2] == "# timestamp tx ty tz qx qy qz qw"
    K = json.loads((out / "intrinsics.json").read_text())
    assert set(K) == {"fx", "fy", "cx", "cy", "width", "height", "distortion", "depth_scale"}
    assert K["depth_scale"] == 5000 and K["distortion"] == [0.0] * 5 and (K["width"], K["height"]) == (64, 48)
    instances = json.loads((out / "masks" / "instances.json").read_text())
    labels = json.loads((out / "labels.json").read_text())
    meta = json.loads((out / "sequence.json").read_text())
    assert meta["variant"] == "walking" and meta["seed"] == 2 and meta["frames"] == 3 and meta["generator"]
    mask_ids = set()
    for f, (ts, rel), (dts, drel), gt in zip(seq.frames, rgb_idx, depth_idx, gt_idx):
        assert rel == f"rgb/{ts}.png" and ts == f"{f.timestamp:.6f}"
        assert abs(float(dts) - float(ts) - 0.0005) < 1e-6 and drel == f"depth/{dts}.png"
        bgr = cv2.imread(str(out / rel), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(bgr[..., ::-1], f.rgb)
        depth = cv2.imread(str(out / drel), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        np.testing.assert_allclose(depth / 5000.0, f.depth_m, atol=1e-6)
        mask = cv2.imread(str(out / "masks" / f"{ts}.png"), cv2.IMREAD_UNCHANGED)
        assert mask.dtype == np.uint16
        np.testing.assert_array_equal(mask, f.extras["instance_ids"])
        mask_ids |= set(np.unique(mask).tolist()) - {0}
        assert sorted(labels[ts]["present"]) == sorted(set(np.unique(mask).tolist()) - {0})
        assert gt[0] == ts
        vals = np.array(gt[1:], float)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(vals[3:]).as_matrix()
        T[:3, 3] = vals[:3]
        np.testing.assert_allclose(T, f.gt_pose_c2w, atol=2e-5)
    assert {int(k) for k in instances} == mask_ids
    assert set(labels) == {ts for ts, _ in rgb_idx}


def test_synth_command_writes_a_sequence(tmp_path):
    from app.commands import synth

    parser = argparse.ArgumentParser()
    synth.register(parser.add_subparsers())
    args = parser.parse_args(["synth", str(tmp_path / "s"), "--frames", "2", "--variant", "static",
                              "--width", "48", "--height", "36", "--quiet"])
    assert args.func(args) == 0
    assert len(list((tmp_path / "s" / "rgb").glob("*.png"))) == 2
    bad = parser.parse_args(["synth", str(tmp_path / "t"), "--camera-path", str(tmp_path / "missing.txt")])
    assert bad.func(bad) == 2


def test_unknown_variant_is_rejected():
    with pytest.raises(ConfigError, match="variant"):
        SyntheticGenerator("dancing")


@pytest.mark.skipif(not WALKING_XYZ_GT.is_file(), reason=f"needs the shared TUM ground truth at {WALKING_XYZ_GT}")
def test_camera_path_replays_the_relative_motion_of_a_real_trajectory():
    fps = 30.0
    rows = np.array([[float(x) for x in ln.split()] for ln in WALKING_XYZ_GT.read_text().splitlines()
                     if ln.strip() and not ln.startswith("#")])
    times = rows[:, 0]
    query = times[0] + np.arange(60) / fps
    src = np.tile(np.eye(4), (60, 1, 1))
    src[:, :3, :3] = Slerp(times, Rotation.from_quat(rows[:, 4:8]))(query).as_matrix()
    for a in range(3):
        src[:, a, 3] = np.interp(query, times, rows[:, 1 + a])

    gen = SyntheticGenerator("walking", n_frames=60, width=32, height=24, camera_path=WALKING_XYZ_GT, fps=fps)
    for k in range(59):
        rel_syn = np.linalg.inv(gen.cameras[k]) @ gen.cameras[k + 1]
        rel_src = np.linalg.inv(src[k]) @ src[k + 1]
        np.testing.assert_allclose(rel_syn, rel_src, atol=1e-9)
    # the rendered frames carry those poses
    seq = generate_sequence("walking", n_frames=3, width=32, height=24, camera_path=WALKING_XYZ_GT)
    np.testing.assert_allclose(seq.frames[2].gt_pose_c2w, gen.cameras[2], atol=1e-12)
    # the whole file by default; more frames than it covers is an error naming the file
    full = SyntheticGenerator("walking", n_frames=None, width=32, height=24, camera_path=WALKING_XYZ_GT)
    assert abs(len(full) - (times[-1] - times[0]) * fps) <= 1.5
    with pytest.raises(DatasetError, match="too short"):
        SyntheticGenerator("walking", n_frames=len(full) + 10, width=32, height=24, camera_path=WALKING_XYZ_GT)
