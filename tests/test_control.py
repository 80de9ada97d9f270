"""Steering a run from another thread (RunControl) and the viewer-facing event payloads:
live config changes land between frames and are logged, bad values are refused in the
caller, pause / step / stop, a live stride, thumbnails and map snapshots."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from fast_settings import FAST, H, W

from gassidy_core.config import load_config
from gassidy_core.data.synthetic.dataset import SyntheticDataset
from gassidy_core.errors import ConfigError
from gassidy_core.segmentation import GroundTruthSegmenter
from gassidy_core.slam.control import RunControl, config_changes
from gassidy_core.slam.events import (
    EventBus,
    FrameProcessed,
    KeyframeAdded,
    MapSnapshot,
    RunStarted,
)
from gassidy_core.slam.outputs import read_decisions
from gassidy_core.slam.pipeline import run_sequence


def fast_cfg(*extra: str):
    return load_config("synthetic", FAST + list(extra))


def test_set_overrides_validates_in_the_caller_and_only_live_keys():
    control = RunControl(fast_cfg())
    with pytest.raises(ConfigError, match="dynamics.theta"):
        control.set_overrides(["dynamics.theta=1.5"])
    with pytest.raises(ConfigError, match="lambda_lo"):
        control.set_overrides(["loss.lambda_lo=0.99"])          # > lambda_up = 0.95
    with pytest.raises(ConfigError, match="cannot change during a run"):
        control.set_overrides(["data.width=320"])
    assert control.take_config() is None                        # nothing was queued
    new = control.set_overrides(["dynamics.theta=0.9", "loss.lambda_up=0.97"])
    assert config_changes(fast_cfg(), new) == ["loss.lambda_up=0.97", "dynamics.theta=0.9"]
    assert control.take_config() is new and control.take_config() is None


def test_pause_step_resume_stop_from_another_thread():
    control = RunControl(fast_cfg())
    control.pause()
    passed = []

    def loop():
        while control.wait_for_frame(poll_s=0.01):
            passed.append(time.monotonic())

    t = threading.Thread(target=loop)
    t.start()
    time.sleep(0.1)
    assert passed == []                 # paused: nothing goes through
    control.step(2)
    time.sleep(0.1)
    assert len(passed) == 2             # exactly the granted steps
    control.resume()
    time.sleep(0.05)
    assert len(passed) > 2
    control.stop()
    t.join(2)
    assert not t.is_alive()


def test_live_changes_apply_from_the_next_frame_and_are_in_the_decision_log(tmp_path):
    ds = SyntheticDataset("walking", n_frames=8, width=W, height=H)
    control = RunControl()
    bus = EventBus()
    events: list = []
    bus.subscribe(events.append)

    def on_event(ev):
        if isinstance(ev, FrameProcessed) and ev.frame == 1:
            control.set_overrides(["dynamics.theta=0.95", "loss.lambda_lo=0.5", "data.stride=2"])

    bus.subscribe(on_event)
    summary = run_sequence(ds, GroundTruthSegmenter(), fast_cfg(), tmp_path, bus=bus, progress=False,
                           control=control, thumbnail_width=32, map_snapshots=True)
    frames = [e for e in events if isinstance(e, FrameProcessed)]
    # frames 0, 1 at stride 1; from frame 2 on every second frame: 2, 4, 6
    assert [f.frame for f in frames] == [0, 1, 2, 4, 6]
    assert summary.n_frames == 5
    decisions = read_decisions(tmp_path / "decisions.jsonl").records
    assert [d["theta"] for d in decisions] == [0.999, 0.999, 0.95, 0.95, 0.95]
    assert decisions[2]["params_changed"] == ["loss.lambda_lo=0.5", "dynamics.theta=0.95", "data.stride=2"]
    assert all(d["params_changed"] == [] for i, d in enumerate(decisions) if i != 2)

    started = next(e for e in events if isinstance(e, RunStarted))
    assert started.intrinsics["width"] == W and started.gt_poses_c2w.shape[1:] == (4, 4)
    assert len(started.gt_timestamps) == len(started.gt_poses_c2w) > 0

    for f in frames:   # thumbnails at most 32 px wide, same aspect, ids only from the frame's objects
        im = f.images
        assert im.rgb.shape == (24, 32, 3) and im.rgb.dtype == np.uint8
        assert im.rendered.shape == (24, 32, 3) and im.depth.shape == (24, 32) and im.mask_ids.shape == (24, 32)
        assert set(np.unique(im.mask_ids)) <= {0} | {o.id for o in f.objects}

    keyframes = [e for e in events if isinstance(e, KeyframeAdded)]
    snapshots = [e for e in events if isinstance(e, MapSnapshot)]
    assert len(snapshots) == len(keyframes) >= 1
    last = snapshots[-1]
    n = len(last.means)
    assert last.covariances.shape == (n, 3, 3) and last.colors.shape == (n, 3) and last.opacities.shape == (n,)
    eig = np.linalg.eigvalsh(last.covariances.astype(np.float64))
    assert (eig > 0).all()                                   # symmetric positive definite
    assert ((last.opacities > 0) & (last.opacities < 1)).all()


def test_headless_runs_carry_no_images_or_snapshots(tmp_path):
    ds = SyntheticDataset("walking", n_frames=2, width=W, height=H)
    bus = EventBus()
    events: list = []
    bus.subscribe(events.append)
    run_sequence(ds, GroundTruthSegmenter(), fast_cfg(), tmp_path, bus=bus, progress=False)
    assert all(e.images is None for e in events if isinstance(e, FrameProcessed))
    assert not any(isinstance(e, MapSnapshot) for e in events)


def test_control_stop_ends_the_run_as_interrupted(tmp_path):
    ds = SyntheticDataset("walking", n_frames=6, width=W, height=H)
    control = RunControl()
    bus = EventBus()
    bus.subscribe(lambda ev: control.stop() if isinstance(ev, FrameProcessed) and ev.frame == 1 else None)
    summary = run_sequence(ds, GroundTruthSegmenter(), fast_cfg(), tmp_path, bus=bus, progress=False, control=control)
    assert summary.interrupted and summary.n_frames == 2
    assert len(read_decisions(tmp_path / "decisions.jsonl").records) == 2
