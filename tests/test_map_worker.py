"""Mapping on its own thread (gassidy_core/slam/map_worker.py) and the tracker's thread
budget (gassidy_core/slam/threads.py).

The deterministic mode is what the other tests use: a keyframe's map is taken at a fixed
frame, so a threaded run is the same on every run, and with ``mapping.join_frames=1`` and
one thread everywhere it is the sequential pipeline, bit for bit.
"""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from fast_settings import FAST, H, W
from gassidy_core.config import load_config
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.slam.events import EventBus, FrameProcessed, KeyframeAdded
from gassidy_core.slam.map_worker import MapWorker
from gassidy_core.slam.mapping import Keyframe, MappingStats
from gassidy_core.slam.system import SlamSystem
from gassidy_core.slam.threads import CpuShare, ThreadBudget

# Keyframes often (every 3rd frame at most), so the short run maps several.
SETTINGS = FAST + ["keyframes.max_gap=3", "slam.threads=1"]


@pytest.fixture(scope="module")
def walking():
    return generate_sequence("walking", n_frames=14, width=W, height=H, seed=0).frames


def run(frames, sets):
    cfg = load_config("synthetic", SETTINGS + list(sets))
    bus = EventBus()
    events: list = []
    bus.subscribe(events.append)
    system = SlamSystem(cfg, frames[0].intrinsics, bus)
    for f in frames:
        system.process(f, f.extras["instances"])
    system.finish()
    return system, events


def _state(system: SlamSystem):
    g = system.gaussians
    return np.stack(system.poses_c2w), torch.cat([g.means, g.colors, g.opacity_logits[:, None]], 1).numpy()


def test_threaded_deterministic_runs_are_identical(walking):
    a, ev_a = run(walking, ["mapping.threaded=true", "mapping.join_frames=2"])
    b, ev_b = run(walking, ["mapping.threaded=true", "mapping.join_frames=2"])
    (pa, ma), (pb, mb) = _state(a), _state(b)
    assert np.array_equal(pa, pb) and np.array_equal(ma, mb)
    kf_a = [e.frame for e in ev_a if isinstance(e, KeyframeAdded)]
    assert kf_a == [e.frame for e in ev_b if isinstance(e, KeyframeAdded)] and len(kf_a) >= 3
    # While a keyframe is being mapped no other is taken: at least join_frames apart.
    assert all(b - a >= 2 for a, b in zip(kf_a[1:], kf_a[2:]))


def test_threaded_with_join_after_one_frame_is_the_sequential_pipeline(walking):
    seq, ev_seq = run(walking, ["mapping.threaded=false"])
    thr, ev_thr = run(walking, ["mapping.threaded=true", "mapping.join_frames=1"])
    (ps, ms), (pt, mt) = _state(seq), _state(thr)
    assert np.array_equal(ps, pt) and np.array_equal(ms, mt)
    kf = lambda evs: [(e.frame, e.n_new_gaussians, e.n_pruned) for e in evs if isinstance(e, KeyframeAdded)]
    assert kf(ev_seq) == kf(ev_thr) and len(kf(ev_seq)) >= 3
    # Threaded, the keyframe's frame hands the job over and the next frame waits for it.
    frames = [e for e in ev_thr if isinstance(e, FrameProcessed)]
    handed = [e.frame for e in frames if "mapping_handoff" in e.timing_ms]
    assert handed == [f for f, _, _ in kf(ev_thr)[1:]]
    assert all("mapping" not in e.timing_ms for e in frames[1:])


def test_the_last_keyframe_is_in_the_final_map(walking):
    # The last frame is a keyframe (max_gap=1): finish() must wait for its job.
    system, events = run(walking[:4], ["mapping.threaded=true", "slam.deterministic=false", "keyframes.max_gap=1"])
    added = [e for e in events if isinstance(e, KeyframeAdded)]
    assert len(added) == system.n_keyframes
    assert int(system.gaussians.keyframe_ids.max()) == system.n_keyframes - 1


def _kf(index: int, frame: int) -> Keyframe:
    return Keyframe(index, frame, torch.zeros(2, 2, 3), torch.ones(2, 2), torch.zeros(2, 2, dtype=torch.int64),
                    torch.eye(4), 0.9)


class _RecordingMapper:
    """Stands in for the mapper: records the object ids of the map each job starts from
    and adds one Gaussian of object 7."""

    def __init__(self, fail: bool = False):
        self.seen: list[list[int]] = []
        self.fail = fail
        self.cfg = self.loss_cfg = None

    def add_keyframe(self, gmap, kf, excluded):
        self.seen.append(sorted(gmap.object_ids.tolist()))
        if self.fail:
            raise ValueError("broken keyframe")
        gmap.add(GaussianMap.from_points(torch.zeros(1, 3), torch.zeros(1, 3), torch.full((1,), 0.01),
                                         torch.tensor([7]), keyframe_id=kf.index))
        return MappingStats(n_new=1)


def _map_of(ids: list[int]) -> GaussianMap:
    n = len(ids)
    return GaussianMap.from_points(torch.zeros(n, 3), torch.zeros(n, 3), torch.full((n,), 0.01), torch.tensor(ids),
                                 keyframe_id=0)


def test_edits_reach_the_master_before_the_next_job_and_the_copy_taken():
    mapper = _RecordingMapper()
    worker = MapWorker(mapper, _map_of([0, 5, 5]), threaded=True)
    try:
        worker.submit(_kf(0, 1), set(), None, None)
        worker.edit_prune_objects({7})          # issued after job 0: applies to its result
        result = worker.take(wait=True)
        assert sorted(result.gmap.object_ids.tolist()) == [0, 5, 5]   # job 0's Gaussian of 7 is gone
        worker.edit_prune_objects({5})
        worker.submit(_kf(1, 4), set(), None, None)
        result = worker.take(wait=True)
        assert mapper.seen == [[0, 5, 5], [0]]   # job 1 started without 7 (edit 1) and 5 (edit 2)
        assert sorted(result.gmap.object_ids.tolist()) == [0, 7]
    finally:
        worker.close()


def test_a_failing_mapping_job_is_raised_in_the_tracking_thread():
    worker = MapWorker(_RecordingMapper(fail=True), _map_of([0]), threaded=True)
    try:
        worker.submit(_kf(0, 1), set(), None, None)
        with pytest.raises(RuntimeError, match="mapping thread failed: ValueError: broken keyframe"):
            worker.take(wait=True)
    finally:
        worker.close()


class _FixedShare:
    def __init__(self, others: float):
        self.others = others

    def others_busy(self) -> float:
        return self.others


@pytest.mark.parametrize("others, busy, expected", [
    (0.0, False, 4), (0.3, False, 4), (0.9, False, 3), (1.8, False, 2), (0.0, True, 3), (3.9, True, 1),
])
def test_thread_budget_leaves_the_cores_others_use(others, busy, expected):
    budget = ThreadBudget(cores=4, share=_FixedShare(others))
    assert budget.tracker_threads(mapping_busy=busy) == expected
    assert ThreadBudget(fixed=3, cores=4, share=_FixedShare(others)).tracker_threads(busy) == 3


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="CpuShare reads /proc (Linux only)")
def test_cpu_share_sees_another_busy_process():
    share = CpuShare()
    share.others_busy()
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(1.5)
        seen = share.others_busy()
    finally:
        busy.kill()
        busy.wait()
    assert share.available and seen >= 0.5
