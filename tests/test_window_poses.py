"""Keyframe poses refined with the map (mapping.optimise_poses): the gradient on a
keyframe's pose and exposure against central finite differences, the gauge keyframe held
fixed, and a window fit that pulls a mis-tracked keyframe back towards its true pose."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gassidy_core.config import load_config
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_exp, se3_inverse, se3_log
from gassidy_core.render import RenderSettings, render_map
from gassidy_core.slam.losses import apply_exposure, masked_loss
from gassidy_core.slam.mapping import Keyframe, Mapper
from gassidy_core.slam.window_poses import WindowPoses

W, H = 80, 60


def _keyframe(frame, index: int, T_w2c: torch.Tensor) -> Keyframe:
    return Keyframe(index, frame.index, torch.as_tensor(frame.rgb, dtype=torch.float32) / 255,
                    torch.as_tensor(frame.depth_m), torch.zeros(H, W, dtype=torch.int64), T_w2c.float(), 0.9)


@pytest.fixture(scope="module")
def scene():
    seq = generate_sequence("static", n_frames=6, width=W, height=H, seed=2)
    # The means at ten times the default rate: a first map that lies on its frame's surface
    # (at 1e-4 it sits millimetres in front, docs/experiments.md), so that the keyframe's
    # own pixels, not the map's bias, decide where its pose goes.
    cfg = load_config("synthetic", ["mapping.optimise_poses=true", "mapping.threaded=false",
                                    "mapping.lr_means=1e-3"])
    truth = [se3_inverse(torch.as_tensor(f.gt_pose_c2w)) for f in seq.frames]
    mapper = Mapper(cfg.mapping, cfg.loss, seq.frames[0].intrinsics, RenderSettings())
    gmap = GaussianMap.empty()
    mapper.initialize(gmap, _keyframe(seq.frames[0], 0, truth[0]))
    return cfg, seq, truth, mapper, gmap


def _loss(gmap, poses: WindowPoses, kf: Keyframe, intrinsics) -> torch.Tensor:
    out = render_map(gmap, poses.pose(kf), intrinsics, RenderSettings())
    color = apply_exposure(out.color, *poses.exposure(kf))
    return masked_loss(color, out.depth, kf.rgb, kf.depth_m, kf.lam, kf.id_image, exclude_ids=set())


def test_pose_and_exposure_gradients_match_finite_differences(scene):
    cfg, seq, truth, _, gmap = scene
    intr = seq.frames[0].intrinsics
    off = se3_exp(torch.tensor([0.004, -0.003, 0.002, 0.003, 0.002, -0.004], dtype=torch.float64))
    kf0, kf1 = _keyframe(seq.frames[0], 0, truth[0]), _keyframe(seq.frames[3], 1, off @ truth[3])
    poses = WindowPoses([kf0, kf1], 1e-3, 1e-3)
    loss = _loss(gmap, poses, kf1, intr)
    loss.backward()
    analytic = torch.cat([poses.rho[1].grad, poses.phi[1].grad, poses.expo[1].grad.double()])
    assert poses.rho[1].grad.abs().max() > 1e-3   # the render's pose gradient reaches the update
    # Central differences on each coordinate (the render is float32, so h is not tiny; the
    # differences moved by about 1 % between h = 1e-3, 3e-4 and 1e-4 when this was written).
    h = 1e-3
    for k in range(8):
        values = []
        for sign in (1.0, -1.0):
            step = np.zeros(8)
            step[k] = sign * h
            with torch.no_grad():
                poses.rho[1].copy_(torch.as_tensor(step[:3]))
                poses.phi[1].copy_(torch.as_tensor(step[3:6]))
                poses.expo[1].copy_(torch.as_tensor(step[6:], dtype=torch.float32))
                values.append(float(_loss(gmap, poses, kf1, intr)))
        numeric = (values[0] - values[1]) / (2 * h)
        assert float(analytic[k]) == pytest.approx(numeric, rel=0.04, abs=1e-3), (k, float(analytic[k]), numeric)


def test_the_gauge_keyframe_stays_and_an_unrendered_one_is_not_reported(scene):
    _, seq, truth, _, _ = scene
    kf0, kf1 = _keyframe(seq.frames[0], 0, truth[0]), _keyframe(seq.frames[1], 1, truth[1])
    poses = WindowPoses([kf0, kf1], 1e-3, 1e-3)
    assert poses.pose(kf0) is kf0.T_w2c and poses.exposure(kf0) == kf0.exposure
    assert [t for t, _ in poses.groups()] == [poses.rho[1], poses.phi[1], poses.expo[1]]
    assert poses.write_back() == {}          # never stepped: nothing moved, nothing reported


def test_a_window_fit_pulls_a_mis_tracked_keyframe_towards_its_true_pose(scene):
    """The keyframe was tracked 1.2 cm / 0.6 deg off; its own pixels and the map fitted at
    the true first pose pull it back (the gauge keyframe is not moved)."""
    cfg, seq, truth, mapper, gmap = scene
    gmap = gmap.clone()
    mapper = Mapper(dataclasses.replace(cfg.mapping, iters=60), cfg.loss, seq.frames[0].intrinsics, RenderSettings())
    mapper.window = [_keyframe(seq.frames[0], 0, truth[0])]
    gauge = mapper.window[0].T_w2c.clone()
    off = se3_exp(torch.tensor([0.008, -0.006, 0.006, 0.006, -0.006, 0.005], dtype=torch.float64))
    kf = _keyframe(seq.frames[4], 1, off @ truth[4])
    before = se3_log(kf.T_w2c.double() @ se3_inverse(truth[4]))
    stats = mapper.add_keyframe(gmap, kf, set())
    after = se3_log(kf.T_w2c.double() @ se3_inverse(truth[4]))
    assert set(stats.refined_poses) == {seq.frames[4].index}
    assert torch.allclose(stats.refined_poses[seq.frames[4].index].float(), kf.T_w2c)
    assert torch.equal(mapper.window[0].T_w2c, gauge)
    assert float(after[:3].norm()) < 0.9 * float(before[:3].norm()), (before, after)
    assert float(after[3:].norm()) < 0.6 * float(before[3:].norm()), (before, after)


def test_a_run_writes_the_refined_keyframe_poses_and_scores_them(tmp_path):
    """With mapping.optimise_poses the keyframes' refined poses reach every consumer: the
    final trajectory.txt holds them (the lines written during the run were the tracked
    ones), metrics.json's ATE is evo's on that final file, and the viewer's history moves
    the frames' trajectory points."""
    from evo_reference import evo_ate_cm
    from fast_settings import FAST

    from app.viewer.history import RunHistory
    from gassidy_core.data.synthetic.dataset import SyntheticDataset
    from gassidy_core.slam.events import EventBus, FrameProcessed, KeyframePosesRefined
    from gassidy_core.slam.outputs import read_trajectory_lines
    from gassidy_core.slam.pipeline import run_sequence

    ds = SyntheticDataset("static", n_frames=14, width=64, height=48, seed=3)
    cfg = load_config("synthetic", [*FAST, "mapping.optimise_poses=true", "keyframes.max_gap=3"])
    bus, events = EventBus(), []
    bus.subscribe(events.append)
    out = tmp_path / "run"
    summary = run_sequence(ds, None, cfg, out, bus=bus, progress=False)
    refined = [e for e in events if isinstance(e, KeyframePosesRefined)]
    assert refined, "no keyframe pose was refined"
    last = {}
    for e in refined:
        last.update(zip(e.frames, e.poses_c2w))
    tracked = {e.frame: e.pose_c2w for e in events if isinstance(e, FrameProcessed)}
    assert any(not np.allclose(last[f], tracked[f], atol=1e-7) for f in last)   # they did move
    rows = read_trajectory_lines(out / "trajectory.txt").records
    stamps = [e.timestamp for e in events if isinstance(e, FrameProcessed)]
    frame_of = {round(e.timestamp, 6): e.frame for e in events if isinstance(e, FrameProcessed)}
    assert len(rows) == len(stamps)
    for row in rows:
        frame = frame_of[round(row[0], 6)]
        want = last.get(frame, tracked[frame])
        np.testing.assert_allclose(row[1:4], want[:3, 3], atol=2e-9)

    gt = tmp_path / "gt.txt"
    ref = generate_sequence("static", n_frames=14, width=64, height=48, seed=3)
    from gassidy_core.geometry import tum_from_pose_c2w
    with open(gt, "w") as f:
        for fr in ref.frames:
            t, q = tum_from_pose_c2w(fr.gt_pose_c2w)
            f.write(f"{fr.timestamp:.6f} " + " ".join(f"{v:.9f}" for v in [*t, *q]) + "\n")
    rmse, _, pairs = evo_ate_cm(gt, out / "trajectory.txt")
    assert pairs == 14 and summary.metrics["trajectory"]["ate_rmse_cm"] == pytest.approx(rmse, abs=1e-5)

    history = RunHistory()
    history.ingest([(0.0, e) for e in events])
    for rec in history.frames:
        np.testing.assert_allclose(rec.pose_c2w, last.get(rec.frame, tracked[rec.frame]), atol=1e-12)
