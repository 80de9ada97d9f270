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
from gassidy_core.slam.mapping import UNFITTED_KEYFRAME, Keyframe, MappingStats
from gassidy_core.slam.system import UNUSABLE_ID, SlamSystem
from gassidy_core.slam.threads import CpuShare, ThreadBudget

# Keyframes often (every 3rd frame at most), so the short run maps several.
SETTINGS = FAST + ["keyframes.max_gap=3", "slam.threads=1"]  # one thread: the sequential run is comparable bit for bit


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


def test_frames_between_keyframes_fill_the_map_alike_threaded_and_inline(walking):
    sets = ["mapping.fill_frames=true"]
    seq, ev_seq = run(walking, sets + ["mapping.threaded=false"])
    thr, _ = run(walking, sets + ["mapping.threaded=true", "mapping.join_frames=1"])
    (ps, ms), (pt, mt) = _state(seq), _state(thr)
    assert np.array_equal(ps, pt) and np.array_equal(ms, mt)
    # Inline, a frame that is no keyframe changes the map only by what it fills in.
    frames = [e for e in ev_seq if isinstance(e, FrameProcessed)]
    grown = [b.frame for a, b in zip(frames, frames[1:]) if not b.keyframe and b.n_gaussians > a.n_gaussians]
    assert grown, "no frame between keyframes filled anything in"
    assert all("fill" in e.timing_ms for e in frames if not e.keyframe and e.frame > 0)


def test_unfitted_fill_is_kept_out_of_tracking_until_a_keyframe_job_fits_it(walking):
    cfg = load_config("synthetic", SETTINGS + ["mapping.threaded=false", "mapping.fill_frames=true"])
    system = SlamSystem(cfg, walking[0].intrinsics)
    system.process(walking[0], walking[0].extras["instances"])
    T = torch.linalg.inv(torch.as_tensor(system.poses_c2w[0]))
    # A screen of Gaussians 0.5 m in front of the camera over the image's left half.
    k = walking[0].intrinsics
    u, v = torch.meshgrid(torch.arange(0, W // 2, 2.0), torch.arange(0, H, 2.0), indexing="xy")
    z = torch.full_like(u, 0.5)
    cam = torch.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], -1).reshape(-1, 3)
    c2w = torch.as_tensor(system.poses_c2w[0], dtype=torch.float32)
    screen = GaussianMap.from_points(cam @ c2w[:3, :3].T + c2w[:3, 3], torch.full((len(cam), 3), 0.5),
                                     torch.full((len(cam),), 0.01), 0, keyframe_id=UNFITTED_KEYFRAME)
    ids = np.zeros((H, W), dtype=np.int32)
    before, _ = system._mask_unusable(ids, set(), T)
    system.gaussians.add(screen)
    masked, _ = system._mask_unusable(ids, set(), T)
    assert (masked[:, 2:W // 2 - 2] == UNUSABLE_ID).mean() > 0.9 > (before[:, 2:W // 2 - 2] == UNUSABLE_ID).mean()
    assert np.array_equal(masked[:, W // 2 + 2:], before[:, W // 2 + 2:])   # the map's own pixels: as before
    # the next keyframe's job takes the unfitted Gaussians as its own: tracking uses them from then on
    frame = walking[1]
    kf = Keyframe(1, frame.index, torch.as_tensor(frame.rgb, dtype=torch.float32) / 255,
                  torch.as_tensor(frame.depth_m), torch.zeros(H, W, dtype=torch.int64), T.to(torch.float32), 0.9)
    system.mapper.add_keyframe(system.gaussians, kf, set())
    assert not bool((system.gaussians.keyframe_ids == UNFITTED_KEYFRAME).any())
    masked, _ = system._mask_unusable(ids, set(), T)
    assert (masked[:, 2:W // 2 - 2] == UNUSABLE_ID).mean() < 0.1   # the opaque screen covers the left half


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


def test_edits_prune_what_the_tracker_saw_in_the_master_and_in_the_copy_taken():
    mapper = _RecordingMapper()
    tracker_copy = _map_of([0, 5, 5])
    worker = MapWorker(mapper, tracker_copy.clone(), threaded=True)
    try:
        worker.submit(_kf(0, 1), set(), None, None)
        # Issued while job 0 runs, naming the tracker's Gaussians of object 5 by uid: gone
        # from job 0's copy when it is taken; the Gaussian of 7 job 0 added is untouched
        # (an edit by object id would have removed a fresh probation copy nobody judged).
        worker.edit_prune(tracker_copy.uids[tracker_copy.select_objects({5})])
        worker.edit_prune(tracker_copy.uids[tracker_copy.select_objects({7})])   # none in the copy
        result = worker.take(wait=True)
        assert sorted(result.gmap.object_ids.tolist()) == [0, 7]
        worker.submit(_kf(1, 4), set(), None, None)
        result = worker.take(wait=True)
        assert mapper.seen == [[0, 5, 5], [0, 7]]   # job 1 started from the master without object 5
        assert sorted(result.gmap.object_ids.tolist()) == [0, 7, 7]
    finally:
        worker.close()


class _UidRecordingMapper(_RecordingMapper):
    def add_keyframe(self, gmap, kf, excluded):
        self.uids_seen = dict(zip(gmap.uids.tolist(), gmap.object_ids.tolist()))
        return super().add_keyframe(gmap, kf, excluded)


def test_gaussians_the_tracker_seeds_reach_the_master_and_the_copy_taken_with_the_same_uids():
    mapper = _UidRecordingMapper()
    tracker = _map_of([0, 0])
    worker = MapWorker(mapper, tracker.clone(), threaded=True)
    try:
        worker.submit(_kf(0, 1), set(), None, None)
        fill = _map_of([3])            # seeded between keyframes while job 0 runs
        tracker.add(fill)
        worker.edit_add(fill)
        worker.edit_add(GaussianMap.empty())   # nothing to add: no edit
        result = worker.take(wait=True)
        tracker = result.gmap
        assert sorted(tracker.object_ids.tolist()) == [0, 0, 3, 7]   # kept on the copy job 0 made
        fill = _map_of([4])            # seeded while no job runs
        tracker.add(fill)
        worker.edit_add(fill)
        worker.submit(_kf(1, 4), set(), None, None)
        # Issued while job 1 runs: removes the first filled Gaussian by the uid the tracker knows.
        worker.edit_prune(tracker.uids[tracker.select_objects({3})])
        result = worker.take(wait=True)
        assert mapper.seen == [[0, 0], [0, 0, 3, 4, 7]]   # job 1 started from a master holding both
        # the master gave each the uid the tracker's copy had given it, so uid edits name the same Gaussian
        tracker_uids = dict(zip(tracker.uids.tolist(), tracker.object_ids.tolist()))
        assert {u: o for u, o in mapper.uids_seen.items()} == tracker_uids
        assert sorted(result.gmap.object_ids.tolist()) == [0, 0, 4, 7, 7]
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


@pytest.mark.parametrize("others, reserved, expected", [
    (0.0, 0, 4), (0.3, 0, 4), (0.9, 0, 3), (1.8, 0, 2), (0.0, 2, 2), (3.9, 2, 1),
])
def test_thread_budget_leaves_the_cores_others_use(others, reserved, expected):
    budget = ThreadBudget(cores=4, share=_FixedShare(others))
    assert budget.tracker_threads(reserved) == expected
    assert ThreadBudget(fixed=3, cores=4, share=_FixedShare(others)).tracker_threads(reserved) == 3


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


def test_tracking_gives_the_same_result_on_any_thread_count(walking):
    """The tracker's team follows the machine's load, so its result must not depend on it;
    per-thread partial sums of the pose gradient made 1 and 2 threads differ by 9 mm after
    8 frames of BONN crowd."""
    runs = []
    for n in (1, 2):
        cfg = load_config("synthetic", FAST + ["keyframes.max_gap=3", "mapping.threaded=false"])
        system = SlamSystem(cfg, walking[0].intrinsics)
        system.threads = ThreadBudget(fixed=n)       # the tracker's team only; mapping's stays fixed
        for f in walking[:8]:
            assert system.process(f, f.extras["instances"]).threads == n
        system.finish()
        runs.append(_state(system))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_mapping_gives_the_same_result_on_any_thread_count(walking):
    """The mapping thread's team grows while the tracker waits for it, so mapping's result
    must not depend on the team either (its map gradients are per Gaussian, reduced in a
    fixed order; the loss's sums feed only the reported loss value)."""
    runs = []
    for n in (1, 2):
        cfg = load_config("synthetic", FAST + ["keyframes.max_gap=3", "mapping.threaded=false", f"slam.threads={n}"])
        system = SlamSystem(cfg, walking[0].intrinsics)
        for f in walking[:10]:
            system.process(f, f.extras["instances"])
        system.finish()
        assert system.n_keyframes >= 3
        runs.append(_state(system))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_image_scores_wait_for_their_keyframes_map(tmp_path, monkeypatch):
    """With threaded mapping a due frame is scored once the map holds every keyframe up to
    it (not on the tracker's older copy), and the last due frames are scored at the end."""
    import json

    from gassidy_core.data.synthetic.dataset import SyntheticDataset
    from gassidy_core.segmentation.ground_truth import GroundTruthSegmenter
    from gassidy_core.slam import pipeline

    scored: list[tuple[int, int, int]] = []   # (frame, keyframes decided by then, keyframes in the map)
    real = pipeline.RunMetrics.add_images

    def spy(self, frame, event, instances, labels, render_view):
        scored.append((event.frame, event.n_keyframes, system_ref[0].n_keyframes_mapped))
        return real(self, frame, event, instances, labels, render_view)

    system_ref: list = []

    def factory(cfg, intrinsics, bus, gt):
        system_ref.append(SlamSystem(cfg, intrinsics, bus, gt_trajectory=gt))
        return system_ref[0]

    monkeypatch.setattr(pipeline.RunMetrics, "add_images", spy)
    ds = SyntheticDataset("walking", n_frames=11, width=W, height=H)
    cfg = load_config("synthetic", SETTINGS + ["mapping.threaded=true", "keyframes.max_gap=1"])
    pipeline.run_sequence(ds, GroundTruthSegmenter(), cfg, tmp_path, progress=False, system_factory=factory)
    assert [f for f, _, _ in scored] == [0, 5, 10]
    assert all(mapped >= decided for _, decided, mapped in scored)
    images = json.loads((tmp_path / "metrics.json").read_text())["metrics"]["images"]
    assert images["frames"] == 3


def test_long_run_interleaved_systems_give_the_result_of_a_run_alone(walking):
    """benchmarks/long_run.py --interleaved times two systems in turn (early frames and the
    last ones, waiting for the other's mapping thread before each frame): each must track
    and map exactly as it would alone, or the timing compares other runs."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "long_run.py"
    spec = importlib.util.spec_from_file_location("long_run_bench", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    # Five iterations a phase (the fast settings) do not follow this camera's translation
    # from a start that holds its centre (frames 10-13 lost, so no keyframe there); this
    # test is about interleaving, so the start carries the whole last motion.
    sets = ["mapping.threaded=true", "mapping.join_frames=2", "keyframes.max_gap=2",
            "tracking.motion_model=constant_velocity"]
    alone, ev_alone = run(walking, sets)
    rec, systems = bench.interleaved(walking, load_config("synthetic", SETTINGS + sets), window=4)
    late, early = systems["late"], systems["early"]
    assert np.array_equal(np.stack(late.poses_c2w), np.stack(alone.poses_c2w))
    assert np.array_equal(_state(late)[1], _state(alone)[1])
    assert np.array_equal(np.stack(early.poses_c2w), np.stack(alone.poses_c2w)[:5])
    assert rec["early_frames"] == [1, 4] and rec["late_frames"] == [10, 13]
    # Keyframes fall inside both windows here (max_gap 2), so the mapping thread's time counts.
    assert rec["early_keyframes"] >= 1 and rec["late_keyframes"] >= 1
    assert rec["early_mapping_thread_ms"] > 0 and rec["late_mapping_thread_ms"] > 0
