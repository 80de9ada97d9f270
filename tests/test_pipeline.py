"""The headless run: the synthetic dataset adapter, `gassidy run` and its output folder,
metrics.json against independent references (evo, closed-form PSNR, scikit-image SSIM,
brute-force precision / recall), and the faults of docs/design.md §9 (a throwing segmenter, a corrupt
PNG mid-sequence, Ctrl-C, bad --set keys, an unwritable output folder)."""
from __future__ import annotations

import json
import logging
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml
from evo_reference import evo_ate_cm
from fast_settings import FAST, FAST_ARGS, H, W
from scipy.spatial.transform import Rotation

from app.cli import main
from gassidy_core.config import load_config
from gassidy_core.data import open_dataset
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.data.synthetic.dataset import SyntheticDataset
from gassidy_core.errors import DatasetError, GassidyError
from gassidy_core.gaussians import GaussianMap
from gassidy_core.ply import load_ply
from gassidy_core.segmentation import GroundTruthSegmenter
from gassidy_core.slam import pipeline
from gassidy_core.slam.control import RunControl
from gassidy_core.slam.events import (
    EventBus,
    FrameProcessed,
    ObjectDecision,
    RunFinished,
    RunStarted,
)
from gassidy_core.slam.outputs import (
    DECISION_KEYS,
    OBJECT_KEYS,
    read_decisions,
    read_trajectory_lines,
)
from gassidy_core.slam.pipeline import run_sequence

# ----------------------------------------------------------------------------- helpers


def write_tum(path: Path, stamps, poses) -> Path:
    lines = []
    for t, T in zip(stamps, poses):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    path.write_text("\n".join(lines) + "\n")
    return path


def brute_force_precision_recall(decisions, labels: dict[str, dict]):
    """TP / FP / FN straight from the decision lines and labels.json (ids in view only)."""
    tp = fp = fn = 0
    for rec in decisions:
        lab = labels[f"{rec['timestamp']:.6f}"]
        present, moving = set(lab["present"]), set(lab["moving"]) & set(lab["present"])
        excluded = {o["id"] for o in rec["objects"] if o["excluded"]} & present
        tp += len(excluded & moving)
        fp += len(excluded - moving)
        fn += len(moving - excluded)
    return tp, fp, fn


class FakeSystem:
    """The SlamSystem interface with known outputs: the ground-truth pose plus seeded noise,
    object ``i`` excluded by ``exclude(frame, id)``, a constant grey render, the tracked
    exposure ``exposure(frame)`` and ``timing_ms["coarse"] = frame index``. ``on_frame(k)`` runs before frame k is processed."""

    GREY = 0.5

    def __init__(self, cfg, intrinsics, bus=None, gt_trajectory=None, *, exclude=lambda k, i: False,
                 on_frame=None, exposure=lambda k: (0.0, 0.0)):
        self.exposure = exposure
        self.bus = bus or EventBus()
        self.intrinsics = intrinsics
        self.gaussians = GaussianMap.empty()
        self.poses_c2w: list[np.ndarray] = []
        self.exclude, self.on_frame = exclude, on_frame
        self.seen_instances: list = []

    def process(self, frame, instances, *, flags=(), timing_ms=None, params_changed=()):
        if self.on_frame is not None:
            self.on_frame(frame.index)
        self.seen_instances.append(instances)
        pose = frame.gt_pose_c2w.copy()
        pose[:3, 3] += np.random.default_rng(frame.index).normal(0.0, 0.01, 3)
        objects = [ObjectDecision(i.id, i.class_name, 0.5, self.exclude(frame.index, i.id),
                                  self.exclude(frame.index, i.id), 0, 0, [0.0]) for i in instances or []]
        timing = {**(timing_ms or {}), "coarse": float(frame.index)}
        event = FrameProcessed(frame.index, frame.timestamp, pose, frame.index == 0, 0.9, 0.999, objects, [],
                               (5, 5), timing, list(flags), params_changed=list(params_changed),
                               exposure=self.exposure(frame.index))
        self.poses_c2w.append(pose)
        self.bus.publish(event)
        return event

    def render_view(self, pose_c2w):
        k = self.intrinsics
        return SimpleNamespace(color=torch.full((k.height, k.width, 3), self.GREY))


def fake_factory(**kw):
    return lambda cfg, intrinsics, bus, gt: FakeSystem(cfg, intrinsics, bus, gt, **kw)


def fast_cfg(*extra: str):
    return load_config("synthetic", [*FAST, *extra])


@pytest.fixture(scope="module")
def synth_folder(tmp_path_factory) -> Path:
    """A 6-frame walking sequence written by `gassidy synth` at W x H."""
    root = tmp_path_factory.mktemp("synth") / "walking"
    assert main(["synth", str(root), "--frames", "6", "--width", str(W), "--height", str(H), "--quiet"]) == 0
    return root


# ----------------------------------------------------------------------------- the dataset


def test_synthetic_dataset_frames_equal_generate_sequence():
    seq = generate_sequence("moved_box", n_frames=7, width=W, height=H, seed=2)
    ds = SyntheticDataset("moved_box", n_frames=7, width=W, height=H, seed=2, start=1, stride=2)
    assert ds.name == "synthetic/moved_box" and ds.root is None and ds.has_ground_truth
    assert len(ds) == 3 and ds.intrinsics == seq.frames[0].intrinsics
    want = seq.frames[1::2]
    for i, (got, ref) in enumerate(zip(ds, want)):
        assert got.index == i and got.timestamp == ref.timestamp and got.stem == ref.stem
        np.testing.assert_array_equal(got.rgb, ref.rgb)
        np.testing.assert_array_equal(got.depth_m, ref.depth_m)
        np.testing.assert_array_equal(got.gt_pose_c2w, ref.gt_pose_c2w)
        assert [(a.id, a.class_name) for a in got.extras["instances"]] == \
               [(b.id, b.class_name) for b in ref.extras["instances"]]
        for a, b in zip(got.extras["instances"], ref.extras["instances"]):
            np.testing.assert_array_equal(a.mask, b.mask)
        assert got.extras["label"] == seq.labels[ref.stem]
    assert ds.labels == {f.stem: seq.labels[f.stem] for f in want}
    gt = ds.gt_trajectory()
    np.testing.assert_array_equal(gt.timestamps, [f.timestamp for f in seq.frames])
    np.testing.assert_array_equal(gt.poses_c2w, np.stack([f.gt_pose_c2w for f in seq.frames]))
    # the registered short name is the same sequence, and the ground-truth segmenter reads it
    named = open_dataset("synthetic/moved_box", n_frames=7, width=W, height=H, seed=2, start=1, stride=2)
    np.testing.assert_array_equal(named[2].rgb, want[2].rgb)
    assert isinstance(pipeline.default_segmenter(named), GroundTruthSegmenter)


def test_synthetic_short_name_options_and_errors():
    # max_frames alone: the sequence is as long as the selection, like `gassidy synth --frames 4`
    ds = open_dataset("synthetic/walking", max_frames=4, width=W, height=H)
    assert len(ds) == 4 and ds.generator.n_frames == 4
    ref = generate_sequence("walking", n_frames=4, width=W, height=H)
    np.testing.assert_array_equal(ds[3].rgb, ref.frames[3].rgb)
    # rendered at a larger sensor and resized: the masks follow the frame
    big = open_dataset("synthetic/walking", max_frames=2, width=W, height=H, source_width=2 * W)
    f = big[0]
    assert f.rgb.shape == (H, W, 3) and all(i.mask.shape == (H, W) for i in f.extras["instances"])
    assert f.extras["instance_ids"].shape == (H, W)
    with pytest.raises(DatasetError, match="synthetic/walking, synthetic/moved_box"):
        open_dataset("synthetic/jogging")
    with pytest.raises(DatasetError, match="unknown dataset option.*depth_scale"):
        open_dataset("synthetic/walking", depth_scale=5000.0)


# ----------------------------------------------------------------------------- gassidy run


def test_cli_run_writes_every_output_with_its_schema(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--dataset", "synthetic/walking", "--frames", "6", *FAST_ARGS, "--quiet",
                 "--out", str(out)]) == 0
    assert "6 frames" in capsys.readouterr().out
    ds = open_dataset("synthetic/walking", max_frames=6, width=W, height=H)
    # trajectory.txt: one line per processed frame, at the frames' timestamps
    rows = read_trajectory_lines(out / "trajectory.txt").records
    assert [round(r[0], 6) for r in rows] == [round(t, 6) for t in ds.gt_trajectory().timestamps]
    # decisions.jsonl: the documented keys, both objects of the walking scene
    decisions = read_decisions(out / "decisions.jsonl").records
    assert [d["frame"] for d in decisions] == list(range(6))
    for d in decisions:
        assert tuple(d) == DECISION_KEYS
        assert sorted(o["id"] for o in d["objects"]) == [1, 2]
        assert all(tuple(o) == OBJECT_KEYS for o in d["objects"])
        assert "segmentation" in d["timing_ms"]
    # config.yaml is the resolved config: the synthetic default plus the overrides
    assert load_config(out / "config.yaml") == fast_cfg("data.max_frames=6")
    assert len(load_ply(out / "map.ply")) > 0
    payload = json.loads((out / "metrics.json").read_text())
    assert (payload["n_frames"], payload["interrupted"], payload["error"]) == (6, False, None)
    m = payload["metrics"]
    assert m["sequence"] == "synthetic/walking" and m["mode"] == "gassidy"
    # ATE over all frames, as evo computes it from the written files
    gt_file = write_tum(tmp_path / "gt.txt", ds.gt_trajectory().timestamps, ds.gt_trajectory().poses_c2w)
    rmse, std, pairs = evo_ate_cm(gt_file, out / "trajectory.txt")
    assert m["trajectory"]["pairs"] == pairs == 6
    assert m["trajectory"]["ate_rmse_cm"] == pytest.approx(rmse, abs=1e-4)
    assert m["trajectory"]["ate_std_cm"] == pytest.approx(std, abs=1e-4)
    # images every 5 frames: frames 0 and 5; LPIPS absent here -> null with a reason
    img = m["images"]
    assert [r["frame"] for r in img["per_frame"]] == [0, 5] and img["psnr_db"] is not None
    if img["lpips"] is None:
        assert img["lpips_note"]
    # precision / recall against labels.json, by brute force from the decision lines
    labels = {f.stem: f.extras["label"] for f in ds}
    tp, fp, fn = brute_force_precision_recall(decisions, labels)
    dec = m["decisions"]
    assert (dec["true_positives"], dec["false_positives"], dec["false_negatives"]) == (tp, fp, fn)
    assert dec["recall"] == pytest.approx(tp / (tp + fn))
    assert m["speed"]["fps"] > 0 and {"coarse", "fine", "segmentation"} <= set(m["speed"]["stages_ms"])


def test_baseline_has_no_objects_in_its_decisions(tmp_path):
    out = tmp_path / "base"
    assert main(["run", "--dataset", "synthetic/walking", "--frames", "4", "--baseline", *FAST_ARGS, "--quiet",
                 "--out", str(out)]) == 0
    decisions = read_decisions(out / "decisions.jsonl").records
    assert len(decisions) == 4 and all(d["objects"] == [] for d in decisions)
    assert yaml.safe_load((out / "config.yaml").read_text())["slam"]["dynamic"] is False
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["mode"] == "baseline"
    # nothing excluded while the walker moves: precision undefined, recall 0
    assert m["decisions"]["precision"] is None and m["decisions"]["recall"] == 0.0
    # static pixels come from the labels, as for Gassidy, so the two compare
    assert m["images"]["per_frame"][0]["static_from"] == "labels"
    assert m["images"]["per_frame"][0]["static_fraction"] < 1.0


def test_path_folder_uses_its_masks_and_a_corrupt_png_stops_with_the_file_named(synth_folder, tmp_path, capsys):
    root = tmp_path / "seq"
    import shutil

    shutil.copytree(synth_folder, root)
    rgb_files = [line.split()[1] for line in (root / "rgb.txt").read_text().splitlines() if not line.startswith("#")]
    bad = root / rgb_files[3]
    bad.write_bytes(b"this is not a png")
    out = tmp_path / "run"
    code = main(["run", "--path", str(root), *FAST_ARGS, "--set", "data.prefetch=2", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and str(bad) in err and "Traceback" not in err
    # every frame before the corrupt one is kept, the objects from root/masks included
    rows = read_trajectory_lines(out / "trajectory.txt").records
    decisions = read_decisions(out / "decisions.jsonl").records
    stamps = [float(Path(f).stem) for f in rgb_files[:3]]
    assert [r[0] for r in rows] == pytest.approx(stamps, abs=1e-6)
    assert [d["frame"] for d in decisions] == [0, 1, 2]
    assert all(sorted(o["id"] for o in d["objects"]) == [1, 2] for d in decisions)
    payload = json.loads((out / "metrics.json").read_text())
    assert payload["n_frames"] == 3 and str(bad) in payload["error"]
    assert (out / "map.ply").is_file()


def test_bad_set_key_or_value_is_rejected_before_any_output(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["run", "--dataset", "synthetic/walking", "--set", "tracking.coarse_iter=3", "--out", str(out)]) == 2
    assert "coarse_iters" in capsys.readouterr().err
    assert main(["run", "--dataset", "synthetic/walking", "--frames", "-1", "--out", str(out)]) == 2
    assert "data.max_frames" in capsys.readouterr().err
    assert not out.exists()


def test_unwritable_output_fails_before_the_first_frame(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    built = []

    def factory(*a):
        built.append(1)
        return FakeSystem(*a)

    ds = SyntheticDataset("walking", n_frames=2, width=W, height=H)
    with pytest.raises(GassidyError, match=str(blocker / "out")):
        run_sequence(ds, None, fast_cfg(), blocker / "out", progress=False, system_factory=factory)
    assert built == []
    assert main(["run", "--dataset", "synthetic/walking", "--frames", "2", "--out", str(blocker / "out")]) == 2
    assert str(blocker) in capsys.readouterr().err


# ----------------------------------------------------------------------------- faults in the loop


class FailingSegmenter(GroundTruthSegmenter):
    def segment(self, frame):
        if frame.index == 2:
            raise RuntimeError("model exploded")
        return super().segment(frame)


def test_a_segmenter_that_throws_costs_that_frame_its_objects_only(tmp_path, caplog):
    ds = SyntheticDataset("walking", n_frames=5, width=W, height=H)
    out = tmp_path / "run"
    with caplog.at_level(logging.WARNING, logger="gassidy.pipeline"):
        summary = run_sequence(ds, FailingSegmenter(), fast_cfg(), out, progress=False)
    assert summary.n_frames == 5 and summary.error is None
    decisions = read_decisions(out / "decisions.jsonl").records
    assert [d["flags"].count("segmenter_failed") for d in decisions] == [0, 0, 1, 0, 0]
    assert [len(d["objects"]) for d in decisions] == [2, 2, 0, 2, 2]
    lines = [r.getMessage() for r in caplog.records if "segmenter failed" in r.getMessage()]
    assert len(lines) == 1 and "frame 2" in lines[0] and "model exploded" in lines[0]
    assert summary.metrics["flags"]["segmenter_failed"] == 1


def test_a_stop_request_and_ctrl_c_end_the_run_cleanly(tmp_path, monkeypatch, capsys):
    ds = SyntheticDataset("walking", n_frames=8, width=W, height=H)
    control = RunControl()
    events = []
    bus = EventBus()
    bus.subscribe(events.append)

    def stop_after_3(k):
        if k == 3:
            control.stop()   # the viewer's stop button while frame 3 runs

    out = tmp_path / "stopped"
    summary = run_sequence(ds, None, fast_cfg(), out, bus=bus, progress=False, control=control,
                           system_factory=fake_factory(on_frame=stop_after_3))
    assert summary.interrupted and summary.n_frames == 4
    assert len(read_trajectory_lines(out / "trajectory.txt").records) == 4
    assert isinstance(events[0], RunStarted) and isinstance(events[-1], RunFinished) and events[-1].interrupted
    assert json.loads((out / "metrics.json").read_text())["interrupted"] is True

    def ctrl_c_at_2(k):
        if k == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "_default_system", fake_factory(on_frame=ctrl_c_at_2))
    out2 = tmp_path / "ctrl_c"
    assert main(["run", "--dataset", "synthetic/walking", "--frames", "6", *FAST_ARGS, "--quiet",
                 "--out", str(out2)]) == 130
    assert "interrupted" in capsys.readouterr().out
    assert len(read_decisions(out2 / "decisions.jsonl").records) == 2
    payload = json.loads((out2 / "metrics.json").read_text())
    assert payload["interrupted"] is True and payload["n_frames"] == 2


# ----------------------------------------------------------------------------- metrics numerics


def test_metrics_json_matches_independent_references(tmp_path):
    """Fake system with known outputs: ATE vs evo, PSNR in closed form for a constant grey
    render shown with each frame's tracked exposure (the map's colours are one reference
    brightness; an auto-exposure camera's frame is exp(a) * that + b, clipped) and on
    static pixels with depth also without it, SSIM vs scikit-image, precision / recall by
    brute force, stage means exactly."""
    skimage_metrics = pytest.importorskip("skimage.metrics")
    n = 11
    ds = SyntheticDataset("walking", n_frames=n, width=W, height=H, seed=1)
    ref = generate_sequence("walking", n_frames=n, width=W, height=H, seed=1)

    def exclude(k, obj_id):
        return (obj_id == 1 and k % 2 == 1) or (obj_id == 2 and k % 3 == 0)

    def exposure(k):
        return (0.0, 0.0) if k == 0 else (float(np.log(1.5)) if k == 5 else -0.4, 0.05 * (k == 10))

    out = tmp_path / "run"
    summary = run_sequence(ds, GroundTruthSegmenter(), fast_cfg(), out, progress=False,
                           system_factory=fake_factory(exclude=exclude, exposure=exposure))
    m = summary.metrics
    assert json.loads((out / "metrics.json").read_text())["metrics"]["trajectory"] == \
        pytest.approx(m["trajectory"])

    gt_file = write_tum(tmp_path / "gt.txt", [f.timestamp for f in ref.frames], [f.gt_pose_c2w for f in ref.frames])
    rmse, std, pairs = evo_ate_cm(gt_file, out / "trajectory.txt")
    assert m["trajectory"]["pairs"] == pairs == n
    assert m["trajectory"]["ate_rmse_cm"] == pytest.approx(rmse, abs=1e-5)
    assert m["trajectory"]["ate_std_cm"] == pytest.approx(std, abs=1e-5)

    rows = m["images"]["per_frame"]
    assert [r["frame"] for r in rows] == [0, 5, 10]
    grey = np.full((H, W, 3), FakeSystem.GREY)
    for r in rows:
        f = ref.frames[r["frame"]]
        x = f.rgb / 255.0
        walker = f.extras["instance_ids"] == 1  # the walker moves in every frame (labels)
        assert set(ref.labels[f.stem]["moving"]) == {1}
        a, b = exposure(r["frame"])
        shown = np.clip(np.exp(a) * grey + b, 0.0, 1.0)
        static_depth = ~walker & (np.nan_to_num(f.depth_m) > 0)
        assert r["exposure"] == pytest.approx([a, b])
        assert r["psnr_db"] == pytest.approx(-10 * np.log10(np.mean((x - shown) ** 2)), abs=1e-9)
        assert r["psnr_static_db"] == pytest.approx(-10 * np.log10(np.mean((x - shown)[~walker] ** 2)), abs=1e-9)
        assert r["psnr_static_depth_db"] == pytest.approx(
            -10 * np.log10(np.mean((x - shown)[static_depth] ** 2)), abs=1e-9)
        assert r["psnr_static_depth_without_exposure_db"] == pytest.approx(
            -10 * np.log10(np.mean((x - grey)[static_depth] ** 2)), abs=1e-9)
        sk = skimage_metrics.structural_similarity(x, shown, data_range=1.0, channel_axis=2, gaussian_weights=True,
                                                   sigma=1.5, use_sample_covariance=False)
        assert r["ssim"] == pytest.approx(sk, abs=1e-6)
        assert r["static_from"] == "labels" and r["static_fraction"] == pytest.approx(1 - walker.mean())
    assert m["images"]["psnr_db"] == pytest.approx(np.mean([r["psnr_db"] for r in rows]))
    # only frame 0 is a keyframe here: the split means are its score and the mean of the others'
    assert [r["keyframe"] for r in rows] == [True, False, False]
    assert m["images"]["psnr_static_depth_db_keyframes"] == pytest.approx(rows[0]["psnr_static_depth_db"])
    assert m["images"]["psnr_static_depth_db_other_frames"] == pytest.approx(
        (rows[1]["psnr_static_depth_db"] + rows[2]["psnr_static_depth_db"]) / 2)

    # a gain of 1.5 shows grey as 0.75: another image than the map's own colour
    assert rows[1]["psnr_static_depth_db"] != pytest.approx(rows[1]["psnr_static_depth_without_exposure_db"], abs=0.1)

    decisions = read_decisions(out / "decisions.jsonl").records
    assert [rec["exposure"] for rec in decisions] == [pytest.approx(list(exposure(k))) for k in range(n)]
    tp, fp, fn = brute_force_precision_recall(decisions, ref.labels)
    assert tp > 0 and fp > 0 and fn > 0  # the rule above exercises every case
    dec = m["decisions"]
    assert (dec["true_positives"], dec["false_positives"], dec["false_negatives"]) == (tp, fp, fn)
    assert dec["precision"] == pytest.approx(tp / (tp + fp)) and dec["recall"] == pytest.approx(tp / (tp + fn))
    assert dec["objects"]["2"]["frames_excluded"] == sum(1 for k in range(n) if k % 3 == 0)

    coarse = m["speed"]["stages_ms"]["coarse"]
    assert coarse["total_ms"] == sum(range(n)) and coarse["mean_ms"] == pytest.approx((n - 1) / 2)
    assert m["speed"]["fps"] == pytest.approx(n / m["speed"]["wall_s"])



def test_a_viewer_subscribed_before_the_run_sees_each_frame_after_it_is_on_disk(tmp_path):
    """The viewer subscribes to the bus before run_sequence attaches its writer; the writer
    must still go first, so every frame a viewer (or the soak's sampler) counts is already in
    trajectory.txt and decisions.jsonl."""
    out = tmp_path / "run"
    seen: list[tuple[int, int, int]] = []

    def viewer(event):
        if isinstance(event, FrameProcessed):
            n_traj = (out / "trajectory.txt").read_text().count("\n") - 1   # the header line
            n_dec = (out / "decisions.jsonl").read_text().count("\n")
            seen.append((event.frame, n_traj, n_dec))

    bus = EventBus()
    bus.subscribe(viewer)
    ds = SyntheticDataset("walking", n_frames=4, width=W, height=H)
    run_sequence(ds, GroundTruthSegmenter(), fast_cfg(), out, bus=bus, progress=False, system_factory=fake_factory())
    assert seen == [(k, k + 1, k + 1) for k in range(4)]


def test_event_bus_subscribe_first_goes_before_earlier_subscribers():
    bus, calls = EventBus(), []
    bus.subscribe(lambda e: calls.append(("a", e)))
    unsubscribe = bus.subscribe(lambda e: calls.append(("b", e)), first=True)
    bus.publish(1)
    unsubscribe()
    bus.publish(2)
    assert calls == [("b", 1), ("a", 1), ("a", 2)]


def test_baseline_never_hands_instances_to_the_system_and_skips_segmentation_without_labels(tmp_path):
    calls = []

    class CountingSegmenter(GroundTruthSegmenter):
        def segment(self, frame):
            calls.append(frame.index)
            return super().segment(frame)

    ds = SyntheticDataset("walking", n_frames=3, width=W, height=H)
    systems = []

    def factory(*a):
        systems.append(FakeSystem(*a))
        return systems[-1]

    cfg = fast_cfg("slam.dynamic=false")
    run_sequence(ds, CountingSegmenter(), cfg, tmp_path / "a", progress=False, system_factory=factory)
    assert systems[0].seen_instances == [None, None, None] and calls == [0, 1, 2]  # labels: segmented for metrics
    calls.clear()
    no_labels = {}  # labels given as "none for any frame"
    run_sequence(ds, CountingSegmenter(), cfg, tmp_path / "b", progress=False, system_factory=factory,
                 labels=no_labels)
    assert calls == []


class _DimmedAfterFirst(SyntheticDataset):
    """The synthetic static room as a camera with auto exposure films it: every frame
    after the first at 0.7 of the first frame's brightness."""

    GAIN = 0.7

    def _load_raw(self, raw_index: int):
        frame = super()._load_raw(raw_index)
        if raw_index > 0:
            frame.rgb = np.clip(frame.rgb.astype(np.float64) * self.GAIN + 0.5, 0, 255).astype(np.uint8)
        return frame


def test_a_camera_that_dims_its_frames_gets_its_exposure_tracked_and_shown(tmp_path):
    """The real system: tracking estimates the dimming (a = log 0.7 at frame 5), the event
    and decisions.jsonl carry it, and the render scored with it explains the dimmed frame
    better than the map's own colour does."""
    ds = _DimmedAfterFirst("static", n_frames=6, width=W, height=H, seed=3)
    cfg = load_config("synthetic", ["tracking.coarse_iters=40", "mapping.init_iters=60", "mapping.iters=5"])
    out = tmp_path / "run"
    m = run_sequence(ds, GroundTruthSegmenter(), cfg, out, progress=False).metrics
    row = {r["frame"]: r for r in m["images"]["per_frame"]}[5]
    a, b = row["exposure"]
    assert np.exp(a) + b / FakeSystem.GREY == pytest.approx(_DimmedAfterFirst.GAIN, abs=0.08), (a, b)
    assert read_decisions(out / "decisions.jsonl").records[5]["exposure"] == pytest.approx([a, b])
    assert row["psnr_static_depth_db"] > row["psnr_static_depth_without_exposure_db"] + 3.0, row
