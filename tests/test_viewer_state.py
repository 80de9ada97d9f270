"""The viewer without a browser: the event inbox (never blocks the SLAM thread), the
bounded per-frame history, ground-truth alignment, panel content, scene helpers, export,
the session's restart and refused parameters, and the CLI (built-in defaults, bad input,
Ctrl-C). One module-scoped real run (64x48, 5 frames) drives the viser-side code with no
client connected."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from fast_settings import FAST, FAST_ARGS, H, W
from scipy.spatial.transform import Rotation

from app.viewer.cli import SYNTHETIC_SETS, build_parser, main, viewer_config
from app.viewer.export import export_file, snapshot_to_map
from app.viewer.history import EventInbox, RunHistory, align_ground_truth, decode_image
from app.viewer.scene import (
    HIGHLIGHT_RGB,
    Throttle,
    frustum_segments,
    map_display_arrays,
    polyline_segments,
)
from app.viewer.session import SlamSession
from app.viewer.views import (
    decision_rgb,
    decisions_markdown,
    loss_flow_plot,
    mask_overlay,
    status_markdown,
)
from gassidy_core.config import load_config
from gassidy_core.errors import ConfigError
from gassidy_core.slam.events import (
    EventBus,
    FrameImages,
    FrameProcessed,
    KeyframeAdded,
    MapSnapshot,
    ObjectDecision,
    RunFinished,
    RunStarted,
)
from gassidy_core.slam.outputs import read_decisions

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- fake events


def random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


def frame_event(i: int, *, images: bool = True, rng: np.random.Generator | None = None,
                objects: list[ObjectDecision] | None = None, K: int = 4) -> FrameProcessed:
    rng = rng or np.random.default_rng(i)
    if objects is None:
        objects = [ObjectDecision(1, "person", 0.9995, True, True, 2, 3, list(rng.normal(size=K))),
                   ObjectDecision(2, "chair", 0.1, False, False, 0, 0, list(rng.normal(size=K)))]
    imgs = None
    if images:
        rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        ids = np.zeros((48, 64), np.uint8)
        ids[10:20, 5:15], ids[30:40, 40:60] = 1, 2
        imgs = FrameImages(rgb=rgb, rendered=rgb[::-1].copy(), depth=rgb[..., 0].copy(), mask_ids=ids)
    return FrameProcessed(frame=i, timestamp=100.0 + i / 30, pose_c2w=random_pose(rng), keyframe=i % 3 == 0,
                          lambda_a=0.9, theta=0.999, objects=objects, background_loss_flow=list(rng.normal(size=K)),
                          iterations=(K + 1, 3), timing_ms={"total": 500.0}, ate_cm_so_far=1.5, n_gaussians=100 + i,
                          n_keyframes=1 + i // 3, images=imgs)


def run_started(n: int = 10, gt: tuple[np.ndarray, np.ndarray] | None = None) -> RunStarted:
    return RunStarted({"dynamics": {"theta": 0.999}}, "fake", n, gt is not None,
                      intrinsics={"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5, "width": 64, "height": 48},
                      gt_timestamps=None if gt is None else gt[0], gt_poses_c2w=None if gt is None else gt[1])


def snapshot(n: int = 6, excluded=(1,)) -> MapSnapshot:
    rng = np.random.default_rng(3)
    R = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    s = np.exp(rng.normal(size=(n, 3)) * 0.3 - 3)
    cov = R @ (s[:, :, None] ** 2 * np.eye(3)) @ R.transpose(0, 2, 1)
    return MapSnapshot(frame=0, means=rng.normal(size=(n, 3)).astype(np.float32), covariances=cov.astype(np.float32),
                       colors=rng.random((n, 3)).astype(np.float32), opacities=rng.random(n).astype(np.float32),
                       object_ids=np.array([0, 1, 1, 2, 0, 1][:n], np.int32), excluded_ids=list(excluded))


# ----------------------------------------------------------------------------- the inbox


def test_inbox_returns_at_once_and_keeps_only_the_newest_snapshot():
    inbox = EventInbox()
    events = [frame_event(i) for i in range(50)]
    t0 = time.perf_counter()
    for ev in events:
        inbox(ev)
    per_event_ms = (time.perf_counter() - t0) * 1e3 / len(events)
    assert per_event_ms < 1.0, f"the SLAM-side callback took {per_event_ms:.3f} ms per event"
    inbox(snapshot())
    newest = snapshot(4)
    inbox(newest)
    drained, snap = inbox.drain()
    assert [e.frame for _, e in drained] == list(range(50))
    assert snap is newest                        # only the last of the two map copies is kept
    assert inbox.drain() == ([], None)


def test_a_new_runs_first_map_is_kept_and_an_earlier_runs_is_not():
    """The first frame's map can arrive before that frame's event: a drain that finds
    RunStarted and a snapshot but no frame yet keeps the snapshot; one held from the run
    before a RunStarted is dropped."""
    inbox, history = EventInbox(), RunHistory()
    inbox(run_started())
    first_map = snapshot(4)
    inbox(first_map)
    history.ingest(*inbox.drain())
    assert history.snapshot is first_map
    inbox(snapshot(5))        # the old run's last map, then a new run before the next drain
    inbox(run_started())
    inbox(frame_event(0))
    events, snap = inbox.drain()
    assert snap is None
    history.ingest(events, snap)
    assert history.generation == 2 and history.snapshot is None


def test_inbox_does_not_wait_for_a_busy_viewer():
    """The update thread holding the history (drawing) must not hold up the SLAM thread."""
    inbox, history = EventInbox(), RunHistory()
    hold = threading.Event()

    def busy_viewer():
        with history.lock:
            hold.wait(5)

    t = threading.Thread(target=busy_viewer)
    t.start()
    try:
        t0 = time.perf_counter()
        for i in range(20):
            inbox(frame_event(i))
        assert time.perf_counter() - t0 < 0.5
    finally:
        hold.set()
        t.join()
    assert history.ingest(*inbox.drain()) == {"frames"} and history.n_processed == 20


def test_bus_subscriber_through_the_real_event_bus():
    bus, inbox = EventBus(), EventInbox()
    bus.subscribe(inbox)
    bus.publish(run_started())
    bus.publish(frame_event(0))
    assert bus.failures == []
    assert [type(e).__name__ for _, e in inbox.drain()[0]] == ["RunStarted", "FrameProcessed"]


# ----------------------------------------------------------------------------- the history


def test_history_keeps_every_decision_but_bounded_pictures():
    history = RunHistory(image_frames=3, mask_frames=5)
    history.ingest([(0.0, run_started(10))])
    events = [frame_event(i) for i in range(10)]
    history.ingest([(float(i), e) for i, e in enumerate(events)])
    assert history.n_processed == 10
    for i, rec in enumerate(history.frames):
        ev = events[i]
        assert rec.frame == i and rec.position == i
        assert [o.id for o in rec.objects] == [1, 2]
        np.testing.assert_allclose(rec.objects[0].loss_flow, ev.objects[0].loss_flow, rtol=1e-6)
        np.testing.assert_allclose(rec.background_loss_flow, ev.background_loss_flow, rtol=1e-6)
        np.testing.assert_array_equal(rec.pose_c2w, ev.pose_c2w)
        assert (rec.rgb_jpeg is not None) == (i >= 7), f"frame {i}: RGB kept outside the 3-frame window"
        assert (rec.rendered_jpeg is not None) == (i >= 7) and (rec.depth_jpeg is not None) == (i >= 7)
        assert (rec.mask_png is not None) == (i >= 5), f"frame {i}: mask kept outside the 5-frame window"
    # Masks are lossless (the colours by decision depend on exact ids); JPEG is close.
    last = history.frames[-1]
    np.testing.assert_array_equal(decode_image(last.mask_png), events[-1].images.mask_ids)
    rgb = decode_image(last.rgb_jpeg)
    assert rgb.shape == (48, 64, 3)
    # Memory: what is kept is the windows' worth of encoded thumbnails, not 10 frames of them.
    per_frame = max(f.image_bytes() for f in history.frames)
    assert history.image_memory_bytes() <= 5 * per_frame
    assert history.fps() == pytest.approx(2.0)   # 500 ms per frame


def test_history_memory_stays_flat_over_a_long_run():
    history = RunHistory(image_frames=20, mask_frames=50)
    history.ingest([(0.0, run_started(400))])
    sizes = []
    for i in range(400):
        history.ingest([(float(i), frame_event(i))])
        if i in (99, 399):
            sizes.append(history.image_memory_bytes())
    assert history.n_processed == 400
    # Past the windows the image memory no longer grows (only the mask window's content varies).
    assert sizes[1] <= sizes[0] * 1.1, sizes


def test_run_started_resets_the_history():
    history = RunHistory()
    history.ingest([(0.0, run_started()), (0.1, frame_event(0)),
                    (0.2, KeyframeAdded(0, 0, np.eye(4), 10, 0))], snapshot())
    assert history.generation == 1 and history.n_processed == 1 and history.snapshot is not None
    changed = history.ingest([(1.0, run_started()), (1.1, frame_event(0))])
    assert "run" in changed and history.generation == 2
    assert history.n_processed == 1 and history.keyframe_poses == [] and history.snapshot is None
    history.ingest([(2.0, RunFinished(1, {}, interrupted=True))])
    assert history.finished.interrupted


def test_ground_truth_alignment_maps_the_gt_onto_the_estimate_world():
    rng = np.random.default_rng(7)
    gt = np.stack([random_pose(rng) for _ in range(20)])
    ts = 100.0 + np.arange(20) * 0.05
    # Independent construction: a perfect estimate lives in the first camera's world.
    est = np.linalg.inv(gt[4])[None] @ gt
    aligned = align_ground_truth(gt, ts, first_timestamp=ts[4] + 0.01, first_pose_c2w=est[4])
    np.testing.assert_allclose(aligned, est, atol=1e-9)
    # The nearest ground-truth pose in time is used (ts[5] is 0.04 s away, ts[4] 0.01 s).
    np.testing.assert_allclose(aligned[4], np.eye(4), atol=1e-9)
    with pytest.raises(ValueError, match="ground truth"):
        align_ground_truth(gt[:, :3], ts, 0.0, np.eye(4))


def test_history_aligns_ground_truth_on_the_first_frame_and_cuts_it_by_time():
    rng = np.random.default_rng(8)
    gt = np.stack([random_pose(rng) for _ in range(30)])
    ts = 100.0 + np.arange(30) / 30
    history = RunHistory()
    first = frame_event(0)
    first.pose_c2w = np.eye(4)
    history.ingest([(0.0, run_started(10, (ts, gt))), (0.1, first), (0.2, frame_event(1)), (0.3, frame_event(2))])
    expected = (np.linalg.inv(gt[0])[None] @ gt)[:, :3, 3]
    np.testing.assert_allclose(history.gt_positions(), expected, atol=1e-9)
    np.testing.assert_allclose(history.gt_positions(until_timestamp=ts[2]), expected[:3], atol=1e-9)
    assert history.estimated_positions().shape == (3, 3)


# ----------------------------------------------------------------------------- panel content


def test_mask_overlay_colours_objects_by_decision():
    history = RunHistory()
    history.ingest([(0.0, run_started()), (0.1, frame_event(0))])
    rec = history.frames[0]
    rgb = np.full((48, 64, 3), 100, np.uint8)
    ids = decode_image(rec.mask_png)
    out = mask_overlay(rgb, ids, rec.objects, alpha=0.5)
    excluded, static = rec.objects
    assert decision_rgb(excluded) == (220, 40, 40) and decision_rgb(static) == (40, 185, 80)
    np.testing.assert_array_equal(out[15, 10], np.floor((np.array([100] * 3) + np.array([220, 40, 40])) / 2 + 0.5))
    np.testing.assert_array_equal(out[35, 50], np.floor((np.array([100] * 3) + np.array([40, 185, 80])) / 2 + 0.5))
    np.testing.assert_array_equal(out[0, 0], [100, 100, 100])   # background untouched
    grey = mask_overlay(None, ids, rec.objects)                   # picture dropped: grey backdrop
    assert grey.shape == (48, 64, 3) and tuple(grey[0, 0]) == (96, 96, 96)


def test_decisions_table_plot_and_status_content():
    nan = float("nan")
    objs = [ObjectDecision(1, "person", 0.99951, True, True, 2, 3, [0.1, -0.2, 0.05, 0.0], 0.62, "flows+depth"),
            ObjectDecision(2, "chair", 0.25, False, False, 0, 0, [0.01, 0.0, 0.0, 0.0], 0.031),
            ObjectDecision(3, "box", nan, False, False, 0, 0, []),
            ObjectDecision(4, "person", 0.1, True, True, 0, 3, [0.0, 0.0, 0.0, 0.0], 0.9, "depth")]
    history = RunHistory()
    history.ingest([(0.0, run_started(10)), (0.1, frame_event(0, objects=objs))])
    rec = history.frames[0]
    table = decisions_markdown(rec)
    assert "| 1 | person | 0.9995 | 62 % | — | dynamic (flows+depth) | — / — | — | excluded (dynamic) | 3 |" in table
    assert "| 2 | chair | 0.2500 | 3 % | — | static | — / — | — | in use | — |" in table
    assert "| 3 | box | — | — | — | unknown | — / — | — | in use | — |" in table
    # dynamic from the depth evidence alone, whatever the GMM said
    assert "| 4 | person | 0.1000 | 90 % | — | dynamic (depth) | — / — | — | excluded (dynamic) | 3 |" in table
    # The accumulated evidence: this frame's votes, P(moving) so far and the state it gives.
    accumulated = [ObjectDecision(5, "person", 0.2, False, True, 0, 2, [0.0] * 4, 0.05, "", state="undecided",
                                  p_moving=0.3775, llr_depth=-0.8333, llr_flows=float("nan"), evidence_frames=1),
                   ObjectDecision(6, "chair", 0.9, True, False, 0, 0, [0.0] * 4, 0.0, "flows", state="static",
                                  p_moving=0.0912, llr_depth=-1.0, llr_flows=0.4, evidence_frames=9)]
    later = RunHistory()
    later.ingest([(0.0, run_started(10)), (0.1, frame_event(0, objects=objs + accumulated))])
    table = decisions_markdown(later.frames[0])
    assert "| 5 | person | 0.2000 | 5 % | — | static | -0.83 / — | 0.3775 | excluded (undecided) | 2 |" in table
    assert "| 6 | chair | 0.9000 | 0 % | — | dynamic (flows) | -1.00 / +0.40 | 0.0912 | in use | — |" in table
    assert decision_rgb(later.frames[0].objects[4]) == decision_rgb(later.frames[0].objects[2])  # undecided
    # The lifecycle table's rows as the SLAM core writes them: excluded ones carry state "dynamic";
    # the share in the free space of the frame free_space_gap back beside the map's.
    lifecycle = [ObjectDecision(7, "person", 0.97, True, True, 0, 3, [0.0] * 4, 0.04, "depth", state="dynamic",
                                free_space=0.85),
                 ObjectDecision(8, "chair", 0.02, False, False, 4, 0, [0.0] * 4, 0.0, "", state="static")]
    third = RunHistory()
    third.ingest([(0.0, run_started(10)), (0.1, frame_event(0, objects=lifecycle))])
    table = decisions_markdown(third.frames[0])
    assert "| 7 | person | 0.9700 | 4 % | 85 % | dynamic (depth) | — / — | — | excluded (dynamic) | 3 |" in table
    assert "| 8 | chair | 0.0200 | 0 % | — | static | — / — | — | in use | — |" in table
    data, series = loss_flow_plot(rec)
    assert len(data) == len(series) == 5       # x, background, person, chair, person 4 (the box has no flow)
    np.testing.assert_array_equal(data[0], [1, 2, 3, 4])
    np.testing.assert_allclose(data[2], objs[0].loss_flow, rtol=1e-6)
    assert "P=0.9995" in series[2]["label"] and "dynamic" in series[2]["label"]
    assert all(len(d) == len(data[0]) for d in data)
    status = status_markdown(history, shown=rec, state="running")
    for part in ("**running**", "frame 1 / 10", "2.00 fps", "100 Gaussians", "1 keyframes", "ATE 1.50 cm"):
        assert part in status, (part, status)
    assert "⚠ boom" in status_markdown(history, shown=rec, state="failed", error="boom")


# ----------------------------------------------------------------------------- scene helpers


def test_map_display_hides_or_highlights_excluded_objects():
    snap = snapshot(6, excluded=(1,))
    args = (snap.means, snap.covariances, snap.colors, snap.opacities, snap.object_ids, snap.excluded_ids)
    m, c, rgb, op = map_display_arrays(*args, "hide")
    keep = snap.object_ids != 1
    np.testing.assert_array_equal(m, snap.means[keep])
    assert c.shape == (keep.sum(), 3, 3) and op.shape == (keep.sum(), 1)
    m, c, rgb, op = map_display_arrays(*args, "highlight")
    assert len(m) == 6
    np.testing.assert_array_equal(rgb[snap.object_ids == 1], np.tile(HIGHLIGHT_RGB, (3, 1)))
    np.testing.assert_array_equal(rgb[keep], snap.colors[keep])
    assert (op[snap.object_ids == 1] >= 0.8).all()
    _, _, rgb, _ = map_display_arrays(*args, "show")
    np.testing.assert_array_equal(rgb, snap.colors)
    with pytest.raises(ValueError, match="excluded-object mode"):
        map_display_arrays(*args, "blink")


def test_frustum_and_polyline_segments():
    K = {"fx": 100.0, "fy": 100.0, "cx": 49.5, "cy": 29.5, "width": 100, "height": 60}
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    seg = frustum_segments(np.stack([np.eye(4), T]), K, depth_m=2.0)
    assert seg.shape == (16, 2, 3)
    np.testing.assert_allclose(seg[0, 0], [0, 0, 0])
    # The first corner is pixel (-0.5, -0.5): x = (-0.5 - 49.5) / 100 * 2 = -1, y = -0.6.
    np.testing.assert_allclose(seg[0, 1], [-1.0, -0.6, 2.0], atol=1e-6)
    np.testing.assert_allclose(seg[8, 0], [1, 2, 3])
    np.testing.assert_allclose(seg[8, 1], [0.0, 1.4, 5.0], atol=1e-6)
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    ps = polyline_segments(pts)
    np.testing.assert_array_equal(ps[:, 0], pts[:-1])
    np.testing.assert_array_equal(ps[:, 1], pts[1:])
    assert polyline_segments(pts[:1]).shape == (0, 2, 3)


def test_throttle():
    now = [0.0]
    th = Throttle(2.0, clock=lambda: now[0])
    assert th.due()
    th.done()
    now[0] = 1.9
    assert not th.due()
    now[0] = 2.0
    assert th.due()
    th.done()
    th.reset()
    assert th.due()


# ----------------------------------------------------------------------------- export


def test_the_shown_map_hides_objects_excluded_since_its_snapshot():
    """Snapshots come with keyframes; the exclusions of the newest frame decide what the
    shown map hides (an object seeded in the first map and excluded one frame later must
    not stand in the map until the next keyframe)."""
    from types import SimpleNamespace as NS

    from app.viewer.live import excluded_now

    snap = NS(excluded_ids=[1, 5])
    last = NS(objects=[NS(id=1, excluded=False), NS(id=3, excluded=True), NS(id=4, excluded=False)])
    assert excluded_now(snap, last) == {3, 5}        # 1 is back in use, 3 newly out, 5 out of view: still out
    assert excluded_now(snap, None) == {1, 5}
    assert excluded_now(None, last) == frozenset()


def test_export_writes_copies_and_a_map_from_the_snapshot(tmp_path):
    from gassidy_core.geometry import quat_to_rotmat
    from gassidy_core.ply import load_ply

    (tmp_path / "trajectory.txt").write_text("# header\n1.0 0 0 0 0 0 0 1\n")
    (tmp_path / "decisions.jsonl").write_text('{"frame": 0}\n')
    assert export_file(tmp_path, "trajectory").read_text() == "# header\n1.0 0 0 0 0 0 0 1\n"
    assert export_file(tmp_path, "decisions") == tmp_path / "export" / "decisions.jsonl"
    snap = snapshot(6)
    path = export_file(tmp_path, "map", snapshot=snap)
    g = load_ply(path)
    # Independent check: rebuild each covariance from the PLY's scales and rotation.
    R = quat_to_rotmat(torch.nn.functional.normalize(g.quats, dim=-1)).numpy().astype(np.float64)
    S = np.exp(g.log_scales.numpy().astype(np.float64))
    cov = R @ (S[:, :, None] ** 2 * np.eye(3)) @ R.transpose(0, 2, 1)
    np.testing.assert_allclose(cov, snap.covariances, rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(torch.sigmoid(g.opacity_logits).numpy(), snap.opacities, atol=1e-5)
    np.testing.assert_array_equal(g.object_ids.numpy(), snap.object_ids)
    with pytest.raises(Exception, match="no map yet"):
        export_file(tmp_path / "empty", "map")
    with pytest.raises(Exception, match="does not exist yet"):
        export_file(tmp_path / "empty", "trajectory")
    assert len(snapshot_to_map(snap)) == 6


# ----------------------------------------------------------------------------- the session


class FakeRun:
    """run_sequence's contract with a RunControl, minus the SLAM: each frame waits for
    the control, takes config changes and publishes a FrameProcessed with the θ in force."""

    def __init__(self, n_frames: int = 1000, frame_s: float = 0.01):
        self.n_frames, self.frame_s = n_frames, frame_s
        self.configs = []

    def __call__(self, dataset, segmenter, cfg, out_dir, *, bus, control, **kw):
        self.configs.append(cfg)
        control.start(cfg)
        bus.publish(run_started(self.n_frames))
        n = 0
        interrupted = False
        while n < self.n_frames:
            if not control.wait_for_frame(0.01):
                interrupted = True
                break
            new = control.take_config()
            if new is not None:
                cfg = new
            ev = frame_event(n, images=False)
            ev.theta = cfg.dynamics.theta
            bus.publish(ev)
            n += 1
            time.sleep(self.frame_s)
        bus.publish(RunFinished(n, {}, interrupted))
        return SimpleNamespace(n_frames=n, interrupted=interrupted)


def fake_session(tmp_path, run: FakeRun, **kw) -> tuple[SlamSession, EventInbox, list]:
    opened = []

    def open_source(cfg):
        opened.append(cfg)
        return SimpleNamespace(name="fake"), None

    inbox = EventInbox()
    return SlamSession(load_config("synthetic", FAST), open_source, tmp_path, inbox, run_fn=run, **kw), inbox, opened


def test_session_restart_uses_the_current_parameters(tmp_path):
    run = FakeRun()
    session, inbox, opened = fake_session(tmp_path, run)
    session.start()
    try:
        time.sleep(0.05)
        session.set_overrides(["dynamics.theta=0.9"])
        cfg = session.restart()
        assert cfg.dynamics.theta == 0.9
        time.sleep(0.05)
        assert session.running and session.runs_started == 2
        assert [c.dynamics.theta for c in opened] == [0.999, 0.9]       # the input is opened per run
        assert [c.dynamics.theta for c in run.configs] == [0.999, 0.9]
    finally:
        assert session.stop(5)
    events = [e for _, e in inbox.drain()[0]]
    finished = [e for e in events if isinstance(e, RunFinished)]
    assert len(finished) == 2 and all(f.interrupted for f in finished)
    starts = [i for i, e in enumerate(events) if isinstance(e, RunStarted)]
    assert len(starts) == 2
    # The second run (from frame 0) uses θ = 0.9 from its first frame.
    second = [e for e in events[starts[1]:] if isinstance(e, FrameProcessed)]
    assert second[0].frame == 0 and all(e.theta == 0.9 for e in second)


def test_session_refuses_bad_parameters_and_keeps_the_old_ones(tmp_path):
    session, _, _ = fake_session(tmp_path, FakeRun())
    session.start()
    try:
        with pytest.raises(ConfigError, match="lambda_lo"):
            session.set_overrides(["loss.lambda_lo=0.99"])          # above lambda_up = 0.95
        with pytest.raises(ConfigError, match="theta"):
            session.set_overrides(["dynamics.theta=1.5"])
        with pytest.raises(ConfigError, match="cannot change during a run"):
            session.set_overrides(["data.width=10"])
        cfg = session.current_config()
        assert (cfg.loss.lambda_lo, cfg.dynamics.theta, cfg.data.width) == (0.88, 0.999, W)
    finally:
        session.stop(5)


def test_session_pause_and_step(tmp_path):
    run = FakeRun(frame_s=0.0)
    session, inbox, _ = fake_session(tmp_path, run, start_paused=True)
    session.start()
    try:
        time.sleep(0.2)
        assert not [e for _, e in inbox.drain()[0] if isinstance(e, FrameProcessed)]
        session.step(2)
        time.sleep(0.2)
        assert len([e for _, e in inbox.drain()[0] if isinstance(e, FrameProcessed)]) == 2
    finally:
        session.stop(5)


def test_session_reports_a_failing_run(tmp_path):
    def broken(*a, **kw):
        raise ConfigError("frame 3: depth PNG unreadable")

    session, _, _ = fake_session(tmp_path, broken)
    session.start()
    session.join(5)
    assert not session.running and "depth PNG unreadable" in session.error


# ----------------------------------------------------------------------------- the CLI


def test_cli_defaults_to_the_small_builtin_scene_and_set_wins():
    cfg, source, is_path = viewer_config(build_parser().parse_args([]))
    assert source == "synthetic/walking" and not is_path
    assert (cfg.data.width, cfg.data.height, cfg.keyframes.max_gap) == (160, 120, 5)
    cfg, _, _ = viewer_config(build_parser().parse_args(["--set", "data.width=80", "--frames", "7"]))
    assert (cfg.data.width, cfg.data.height, cfg.data.max_frames) == (80, 120, 7)
    assert all(s.split("=")[0] for s in SYNTHETIC_SETS)
    # A named dataset does not get the built-in scene's size.
    cfg, _, _ = viewer_config(build_parser().parse_args(["--dataset", "synthetic/static"]))
    assert cfg.data.width == 0


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert main(["--set", "dynamics.theta=3", "--out", str(tmp_path / "o")]) == 2
    assert "theta" in capsys.readouterr().err
    assert main(["--path", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), "--port", "0"]) == 2
    assert "missing" in capsys.readouterr().err


def test_ctrl_c_stops_cleanly_and_keeps_the_outputs(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.viewer", "--frames", "200", "--out", str(out), "--port", "0", *FAST_ARGS],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "decisions.jsonl").is_file() and len((out / "decisions.jsonl").read_text().splitlines()) >= 2:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stdout.read()
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, text
    assert "open http://localhost:" in text and "stopped; outputs in" in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True
    n = metrics["n_frames"]
    assert 2 <= n < 200
    assert len(read_decisions(out / "decisions.jsonl").records) == n
    assert (out / "map.ply").is_file()


# ----------------------------------------------------------------------------- a real run, no browser


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """The real viewer (viser server, no client) over a 5-frame sequence folder (written
    by `gassidy synth`, read with its masks/ folder like any TUM-layout dataset)."""
    from app.cli import main as gassidy_main
    from app.viewer.cli import build_viewer

    seq = tmp_path_factory.mktemp("viewer_seq") / "walking"
    assert gassidy_main(["synth", str(seq), "--frames", "5", "--width", str(W), "--height", str(H), "--quiet"]) == 0
    out = tmp_path_factory.mktemp("viewer_live")
    args = build_parser().parse_args(["--path", str(seq), "--out", str(out), "--port", "0", *FAST_ARGS])

    viewer = build_viewer(args)
    viewer.start()
    viewer.session.join(180)
    assert not viewer.session.running, "the 5-frame run did not end within 180 s"
    viewer.flush()
    yield viewer, out
    viewer.close()


def test_live_viewer_draws_a_real_run_without_clients(live_run):
    viewer, out = live_run
    h = viewer.history
    assert not viewer.session.running and viewer.session.error is None
    assert h.n_processed == 5 and h.finished is not None and not h.finished.interrupted
    assert h.snapshot is not None and len(h.snapshot.means) > 0
    assert viewer.map_uploads >= 1 and viewer.scene.n_drawn > 0
    assert len(h.keyframe_poses) >= 1
    assert h.gt_poses_c2w is not None                    # the synthetic scene has ground truth
    # Its first aligned ground-truth pose is the first estimate (the same instant).
    np.testing.assert_allclose(h.gt_poses_c2w[0], h.frames[0].pose_c2w, atol=1e-6)
    rec = h.frames[-1]
    assert rec.rgb_jpeg and rec.mask_png and rec.rendered_jpeg and rec.depth_jpeg
    assert decode_image(rec.rgb_jpeg).shape == (H, W, 3)
    assert viewer.panels.table.content == decisions_markdown(rec)
    assert "**finished**" in viewer.panels.status.content and "frame 5 / 5" in viewer.panels.status.content
    assert len(viewer.panels.plot.series) == len(viewer.panels.plot.data) >= 2
    decisions = read_decisions(out / "decisions.jsonl").records
    assert [d["frame"] for d in decisions] == [r.frame for r in h.frames]
    assert {o.class_name for r in h.frames for o in r.objects} >= {"person"}   # from the masks/ folder


def test_gui_refuses_out_of_range_values_visibly(live_run):
    viewer, _ = live_run
    panels = viewer.panels
    notes = []
    client = SimpleNamespace(add_notification=lambda title, body, **kw: notes.append((title, body)))
    before = viewer.session.current_config()
    panels.lambda_lo.value = 0.99                  # server-side assignment: ignored (client None)
    panels._live_change(SimpleNamespace(client=client), "loss.lambda_lo", panels.lambda_lo)
    assert notes and notes[0][0] == "Not applied" and "lambda_lo" in notes[0][1]
    assert "refused" in panels.message.content and "lambda_lo" in panels.message.content
    assert panels.lambda_lo.value == pytest.approx(before.loss.lambda_lo)   # reverted to what is in force
    assert viewer.session.current_config() == before
    # An accepted value after the run: kept for the next restart, and said so.
    panels.theta.value = 0.95
    panels._live_change(SimpleNamespace(client=client), "dynamics.theta", panels.theta)
    assert viewer.session.current_config().dynamics.theta == 0.95
    assert "next restart" in panels.message.content


def test_export_buttons_on_a_finished_run(live_run):
    viewer, out = live_run
    for what, name in (("map", "map.ply"), ("trajectory", "trajectory.txt"), ("decisions", "decisions.jsonl")):
        path = viewer.export(what)
        assert path == out / "export" / name
        assert path.read_bytes() == (out / name).read_bytes()   # finished: the core's own files


def test_export_mesh_button_writes_the_mesh_and_shows_it(live_run):
    import trimesh

    viewer, out = live_run
    assert "mesh" in viewer.panels.export_buttons
    viewer.panels._export(SimpleNamespace(client=None), "mesh")   # what a click runs
    path = out / "export" / "background.glb"
    assert viewer.panels.export_message.content == f"wrote `{path}`"
    mesh = trimesh.load(path, force="mesh")
    assert len(mesh.faces) > 0
    assert {"trajectory.glb", "background.ply", "scene.glb"} <= {p.name for p in (out / "export").iterdir()}
    viewer.flush()                                                 # the update thread draws it
    assert viewer.scene.mesh_faces == len(mesh.faces)



def test_export_mesh_while_running_uses_the_snapshot(live_run, tmp_path):
    import shutil

    from app.viewer.export import ExportError, export_mesh

    viewer, out = live_run
    going = tmp_path / "going"                                     # a run folder before map.ply
    shutil.copytree(out, going, ignore=lambda _d, names: [n for n in names if n in ("map.ply", "export")])
    path, mesh = export_mesh(going, snapshot=viewer.history.snapshot, run_finished=False)
    assert path == going / "export" / "background.glb" and len(mesh.faces) > 0
    with pytest.raises(ExportError, match="no map yet"):
        export_mesh(going)


def test_restart_runs_again_from_frame_0_with_the_parameters_in_force(live_run):
    viewer, out = live_run
    generation = viewer.history.generation
    viewer.session.set_overrides(["dynamics.theta=0.97"])
    viewer.restart()
    viewer.session.join(180)
    viewer.flush()
    h = viewer.history
    assert h.generation == generation + 1 and viewer.session.runs_started == 2
    assert h.n_processed == 5 and h.frames[0].frame == 0
    assert viewer.panels.theta.value == pytest.approx(0.97)            # the controls show what is in force
    records = read_decisions(out / "decisions.jsonl").records          # the new run replaced the files
    assert [r["frame"] for r in records] == [r.frame for r in h.frames]
    assert all(r["theta"] == 0.97 for r in records)
    assert "**finished**" in viewer.panels.status.content


def test_a_frame_position_out_of_range_shows_the_nearest_processed_frame(live_run):
    """A number typed into the frame box can merge with the live updates (14 then 2 -> 142):
    the viewer shows the last processed frame and says so, instead of a frame that is not."""
    viewer, _ = live_run
    n = viewer.history.n_processed
    assert viewer.show_position(142) == n - 1 and viewer.show_position(-3) == 0
    viewer.flush()
    assert f"**frame {viewer.history.frame_at(0).frame}**" in viewer.panels.table.content
    assert viewer.show_position(2) == 2
    viewer.set_follow(True)


def test_status_shows_tracking_and_mapping_rates():
    history = RunHistory()
    pose = np.eye(4)
    # The first keyframe (the map's initialisation) does not count; then one every 2 s
    # of arrival time, 1.5 s of mapping each.
    events = [(0.0, run_started(40)), (0.0, KeyframeAdded(0, 0, pose, 100, 0, mapping_ms=9000.0))]
    events += [(1.0 + 2.0 * k, KeyframeAdded(3 * k + 3, k + 1, pose, 10, 0, mapping_ms=1500.0)) for k in range(4)]
    events += [(0.5 * i, frame_event(i, images=False)) for i in range(3)]
    history.ingest(events)
    rate, ms = history.mapping_rate()
    assert rate == pytest.approx(0.5) and ms == pytest.approx(1500.0)
    status = status_markdown(history, shown=None, state="running")
    assert "tracking 2.00 fps" in status and "mapping 0.50 keyframes/s (1.5 s each)" in status
    # One keyframe after the first is not a rate yet.
    fresh = RunHistory()
    fresh.ingest(events[:3])
    assert fresh.mapping_rate() is None and "mapping" not in status_markdown(fresh, shown=None, state="running")


def test_status_counts_frames_lost_and_recovered():
    history = RunHistory()
    events = [(0.0, run_started(6))] + [(0.1 * i, frame_event(i, images=False)) for i in range(6)]
    history.ingest(events)
    assert "lost" not in status_markdown(history, shown=None, state="running")   # said only when it happens
    flagged = RunHistory()
    for _, ev in events[1:]:
        ev.flags = {2: ["tracking_rejected"], 3: ["tracking_rejected"], 4: ["recovered"]}.get(ev.frame, [])
    flagged.ingest(events)
    assert "tracking lost on 2 frame(s), recovered 1 time(s)" in status_markdown(flagged, shown=None, state="running")
    flagged.ingest([(1.0, run_started(6))])                                     # a new run starts the count over
    assert "lost" not in status_markdown(flagged, shown=None, state="running")
