"""Moving / still labels from the ground truth (gassidy_core/eval/motion_labels.py), the
decisions scored against them (gassidy_core/eval/motion_scores.py), metrics.json's
``motion_labels`` and the labels of a finished run (app/bench/truth.py).

- A ray-cast toy sequence with a known answer: a static back wall, a moving camera and a
  box face whose world position moves at a chosen speed.
- The scorer on hand-written decisions.
- The real crowd_420 slice (skipped with the reason when ../shared is absent): people
  walk across its first frames, chairs never move.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from gassidy_core.camera import Intrinsics
from gassidy_core.eval.motion_labels import (
    FURNITURE_CLASSES,
    LabelFrame,
    MotionLabel,
    MotionLabeller,
    erode_mask,
    motion_labels,
)
from gassidy_core.eval.motion_scores import score_motion_labels

from shared_material import SHARED
DATA = Path(os.environ["GASSIDY_DATA"]) if os.environ.get("GASSIDY_DATA") else SHARED / "data"
CROWD_420 = DATA / "rgbd_bonn_crowd_420"
MODEL = SHARED / "models" / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"

FPS = 30.0
K = Intrinsics(240.0, 240.0, 159.5, 119.5, 320, 240)


# ----------------------------------------------------------------------------- the toy scene


def _pose(t: float, camera_speed: float) -> np.ndarray:
    """Camera-to-world: sliding along world x at ``camera_speed`` m/s and yawing a little,
    looking down +z."""
    a = 0.15 * t
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [camera_speed * t, 0.1 * t, 0.0]
    return T


def _render(pose: np.ndarray, boxes: list[tuple[float, float, float]]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Depth [H, W] of a wall at world z = 4 and of square faces (centre x, centre y, half
    size) at world z = 2, and each face's mask."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    d_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    d_w = d_cam @ pose[:3, :3].T
    o = pose[:3, 3]
    depth = (4.0 - o[2]) / d_w[..., 2]                    # camera z of the hit (d_cam's z is 1)
    masks = []
    s = (2.0 - o[2]) / d_w[..., 2]
    hit = o + s[..., None] * d_w
    for bx, by, half in boxes:
        m = (np.abs(hit[..., 0] - bx) <= half) & (np.abs(hit[..., 1] - by) <= half) & (s > 0)
        depth = np.where(m, s, depth)
        masks.append(m)
    return depth.astype(np.float32), masks


def _toy(box_speed: float, *, n: int = 12, camera_speed: float = 0.8, name: str = "box",
         present=lambda k: True, half: float = 0.4):
    frames = []
    for k in range(n):
        t = k / FPS
        pose = _pose(t, camera_speed)
        bx = 0.1 + box_speed * t                          # the face's world speed is box_speed
        depth, (mask,) = _render(pose, [(bx, 0.05, half)])
        inst = [(7, name, mask)] if present(k) else []
        frames.append(LabelFrame(k, 1000.0 + t, pose, depth, K, inst))
    return frames


def test_erosion_equals_opencv_with_a_square_kernel():
    rng = np.random.default_rng(0)
    for _ in range(200):
        h, w = rng.integers(4, 40, 2)
        m = np.zeros((h, w), bool)
        for _ in range(rng.integers(0, 4)):
            a, b = sorted(rng.integers(0, h, 2))
            c, d = sorted(rng.integers(0, w, 2))
            m[a:b + 1, c:d + 1] = True
        m ^= rng.random((h, w)) < 0.05
        r = int(rng.integers(1, 4))
        ref = cv2.erode(m.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)
        assert np.array_equal(erode_mask(m, r), ref)


def test_speed_is_the_world_speed_whatever_the_camera_does():
    """The face's median world point moves at the face's speed; the camera slides at
    0.8 m/s, so a label taken in camera coordinates would call the still face moving. (The
    yaw makes the pixels sample the face unevenly, so the median lags its centre by a
    few cm/s: hence the tolerance.)"""
    for speed in (0.0, 0.2, 0.3, 0.8, 1.5):
        labels = motion_labels(_toy(speed))
        got = [labels[k][7].speed_mps for k in range(12)]
        assert got == pytest.approx([speed] * 12, abs=0.08), (speed, got)
        assert all(labels[k][7].moving is (speed > 0.5) for k in range(12))
        assert all(labels[k][7].why == "speed" for k in range(12))


def test_threshold_and_window_are_keywords():
    frames = _toy(0.45)
    assert all(lab[7].moving is False for lab in motion_labels(frames).values())
    assert all(lab[7].moving is True for lab in motion_labels(frames, speed_threshold_mps=0.3).values())
    # window 1: only the direct neighbours count
    assert all(lab[7].neighbours == (1 if k in (0, 11) else 2) for k, lab in motion_labels(frames, window=1).items())
    assert motion_labels(frames)[5][7].neighbours == 6


def test_furniture_is_always_still():
    labels = motion_labels(_toy(1.5, name="chair"))
    assert "chair" in FURNITURE_CLASSES and "person" not in FURNITURE_CLASSES
    for k in range(12):
        lab = labels[k][7]
        assert lab.moving is False and lab.why == "furniture" and lab.state == "still"
        assert lab.speed_mps == pytest.approx(1.5, abs=0.08)    # still measured, for the record


def test_no_label_without_neighbours_pose_or_pixels():
    # in view in frames 0-4 and again in frame 9 only: frame 9 has no other frame within ±3
    labels = motion_labels(_toy(1.0, present=lambda k: k <= 4 or k == 9))
    assert [labels[k][7].moving for k in range(5)] == [True] * 5
    assert 7 not in labels[6] and labels[9][7].moving is None and labels[9][7].why == "no neighbours in the window"
    assert labels[9][7].state is None
    # a face too small to keep pixels after the erosion
    tiny = motion_labels(_toy(1.0, half=0.05))
    assert all(lab[7].moving is None and lab[7].why == "too few valid pixels" for lab in tiny.values())
    # no ground-truth pose in frame 3: that frame has no label, its neighbours still do
    frames = _toy(1.0)
    frames[3].pose_c2w = None
    labels = motion_labels(frames)
    assert labels[3][7].moving is None and labels[3][7].why == "no ground-truth pose"
    assert labels[2][7].moving is True and labels[4][7].moving is True


def test_labeller_streams_frames_and_takes_instances():
    """The metrics' use: one frame at a time, Instance objects, labels at the end."""
    from gassidy_core.segmentation.base import Instance

    frames = _toy(1.0)
    labeller = MotionLabeller()
    for f in frames:
        insts = [Instance(i, name, 1.0, m) for i, name, m in f.instances]
        labeller.add(f.frame, f.timestamp, f.pose_c2w, f.depth_m, f.intrinsics, insts)
    assert labeller.options() == {"speed_threshold_mps": 0.5, "window_frames": 3, "erode_px": 3, "min_pixels": 50}
    assert all(lab[7].moving for lab in labeller.labels().values())


# ----------------------------------------------------------------------------- the scorer


def _lab(frame, oid, name, moving, speed=None):
    why = "furniture" if name in FURNITURE_CLASSES else ("speed" if moving is not None else "too few valid pixels")
    return MotionLabel(frame, oid, name, moving, why, speed, 100, 2)


def _obj(oid, name, excluded, state=None):
    o = {"id": oid, "class": name, "excluded": excluded}
    if state is not None:
        o["state"] = state
    return o


def test_scorer_on_hand_written_decisions():
    """Person 1 walks in frames 0-4 (excluded from frame 1 on), person 2 stands in frames 0-4
    (excluded in frames 1 and 4), person 3 appears in frame 3 only once (a new id of one of
    them), a chair is excluded in frame 0 and 3 and is "dynamic" in frame 3; frame 2 has no
    label for person 2."""
    moving1 = [True] * 5
    labels = {f: {1: _lab(f, 1, "person", moving1[f], 1.0),
                  2: _lab(f, 2, "person", None if f == 2 else False, 0.1),
                  4: _lab(f, 4, "chair", False, 0.2)} for f in range(5)}
    labels[3][3] = _lab(3, 3, "person", True, 2.0)
    decisions = []
    for f in range(5):
        objs = [_obj(1, "person", f >= 1, "dynamic" if f >= 1 else "undecided"),
                _obj(2, "person", f in (1, 4), "static"),
                _obj(4, "chair", f in (0, 3), "dynamic" if f == 3 else "static")]
        if f == 3:
            objs.append(_obj(3, "person", False, "undecided"))
        decisions.append({"frame": f, "objects": objs})
    s = score_motion_labels(decisions, labels)
    # (a) moving people from the third frame in view: person 1 frames 2, 3, 4 (all excluded);
    # over all frames also person 1's frames 0, 1 and person 3's one frame
    assert s["moving_people"] == {"pairs": 3, "excluded": 3, "pairs_all": 6, "excluded_all": 4,
                                  "share_excluded": 1.0, "share_excluded_all": 4 / 6}
    # (b) standing person 2, labelled in frames 0, 1, 3, 4: used in 0 and 3
    assert s["standing_people"] == {"pairs": 4, "used": 2, "pairs_settled": 2, "used_settled": 1,
                                    "share_used": 0.5, "share_used_settled": 0.5}
    # (c) the chair: excluded in 2 of 5 frames, 1 of the 3 settled ones; "dynamic" once
    assert s["furniture"] == {"pairs": 5, "excluded": 2, "share_excluded": 0.4, "pairs_settled": 3,
                              "excluded_settled": 1, "share_excluded_settled": 1 / 3, "dynamic": 1,
                              "share_dynamic": 0.2, "dynamic_settled": 1, "share_dynamic_settled": 1 / 3}
    # (d) 3 person ids, at most 3 in one frame (frame 3)
    assert s["ids"]["person"] == {"ids": 3, "max_in_one_frame": 3, "ids_per_object": 1.0}
    assert s["ids_per_person"] == 1.0 and s["ids"]["chair"]["ids_per_object"] == 1.0
    # (e) counts: 16 pairs, one without a label
    assert s["counts"] == {"pairs": 16, "labelled": 15, "moving": 6, "still": 9, "unlabelled": 1, "furniture": 5,
                           "unlabelled_by_reason": {"too few valid pixels": 1}}
    assert s["objects"]["1"]["excluded_while_moving"] == 4 and s["objects"]["2"]["used_while_still"] == 2
    assert s["has_state"] is True


def test_scorer_without_state_and_with_id_churn():
    """Records as older cores write them (no ``state``): no dynamic share. One person seen
    under three ids one after the other: 3 ids per person."""
    labels = {f: {10 + f // 2: _lab(f, 10 + f // 2, "person", True, 1.0)} for f in range(6)}
    decisions = [{"frame": f, "objects": [_obj(10 + f // 2, "person", True)]} for f in range(6)]
    s = score_motion_labels(decisions, labels)
    assert "share_dynamic" not in s["furniture"] and s["furniture"]["share_excluded"] is None
    assert s["ids"]["person"] == {"ids": 3, "max_in_one_frame": 1, "ids_per_object": 3.0} and s["ids_per_person"] == 3.0
    # no id reaches its third frame: nothing settled to score, all frames are
    assert s["moving_people"]["pairs"] == 0 and s["moving_people"]["share_excluded"] is None
    assert s["moving_people"]["share_excluded_all"] == 1.0
    assert s["standing_people"]["share_used"] is None and s["has_state"] is False
    # a decided object whose frame has no label at all
    s = score_motion_labels([{"frame": 9, "objects": [_obj(1, "person", False)]}], labels)
    assert s["counts"]["unlabelled_by_reason"] == {"no label for this id": 1}


# ----------------------------------------------------------------------------- metrics.json


def test_metrics_json_holds_the_labels_and_says_why_when_there_are_none(tmp_path):
    """A fake system over the synthetic walking scene: the labels agree with the scene's own
    motion labels wherever both say something; without ground truth or masks the key is a
    sentence, and the run finishes."""
    from test_pipeline import FakeSystem, fake_factory, fast_cfg

    from gassidy_core.data.synthetic.dataset import SyntheticDataset
    from gassidy_core.segmentation import GroundTruthSegmenter
    from gassidy_core.slam.pipeline import run_sequence

    n = 24
    ds = SyntheticDataset("walking", n_frames=n, width=160, height=120, seed=1)
    cfg = fast_cfg("data.width=160", "data.height=120")
    summary = run_sequence(ds, GroundTruthSegmenter(), cfg, tmp_path / "a", progress=False,
                           system_factory=fake_factory(exclude=lambda k, i: k >= 2))
    m = summary.metrics["motion_labels"]
    assert m == json.loads((tmp_path / "a" / "metrics.json").read_text())["metrics"]["motion_labels"]
    assert m["frames"] == n and m["speed_threshold_mps"] == 0.5 and len(m["per_frame"]) == n
    assert m["counts"]["labelled"] > n
    truth = {f.index: set(f.extras["label"]["moving"]) for f in ds}
    compared = 0
    for row in m["per_frame"]:
        for o in row["objects"]:
            if o["label"] is not None and o["why"] == "speed":
                assert (o["label"] == "moving") is (o["id"] in truth[row["frame"]]), (row["frame"], o)
                compared += 1
    assert compared >= 10          # the walker is too small to label in the first frames
    assert m["moving_people"]["share_excluded"] == 1.0          # the fake excludes all from frame 2 on

    class NoGroundTruth(SyntheticDataset):
        def gt_trajectory(self):
            return None

    bare = NoGroundTruth("walking", n_frames=3, width=64, height=48, seed=1)
    s = run_sequence(bare, GroundTruthSegmenter(), fast_cfg(), tmp_path / "b", progress=False,
                     system_factory=lambda c, k, bus, gt: FakeSystem(c, k, bus, gt))
    assert "no ground-truth trajectory" in s.metrics["motion_labels"]
    small = SyntheticDataset("walking", n_frames=3, width=64, height=48, seed=1)
    s = run_sequence(small, None, fast_cfg(), tmp_path / "c", progress=False, system_factory=fake_factory())
    assert "no object masks" in s.metrics["motion_labels"]
    s = run_sequence(small, GroundTruthSegmenter(), fast_cfg("slam.dynamic=false"), tmp_path / "d", progress=False,
                     system_factory=fake_factory())
    assert "baseline" in s.metrics["motion_labels"]


# ----------------------------------------------------------------------------- the real slice


def _litert_missing() -> str | None:
    try:
        import ai_edge_litert  # noqa: F401
    except ImportError:
        return "the LiteRT runtime is not installed (pip install -e '.[litert]')"
    return None


@pytest.mark.skipif(not CROWD_420.is_dir(), reason=f"the BONN crowd_420 slice is not at {CROWD_420} "
                                                   "(set GASSIDY_DATA, or ../shared is absent)")
@pytest.mark.skipif(not MODEL.is_file(), reason=f"the shared YOLOv8n-seg model is not at {MODEL} (../shared is absent)")
@pytest.mark.skipif(_litert_missing() is not None, reason=_litert_missing() or "")
def test_crowd_420_people_walk_in_their_first_frames_and_chairs_never_move(tmp_path):
    """The first 30 frames of crowd_420 as a finished run folder would hold them (config.yaml,
    decisions.jsonl, metrics.json naming the sequence), labelled by the helper that re-opens
    a run's input: the default segmenter's masks (made here into the test's own cache),
    the run's processing size, the BONN ground truth converted to camera poses."""
    from app.bench.truth import finished_run_spec, run_motion_labels
    from gassidy_core.config import load_config, save_config
    from gassidy_core.slam.pipeline import dataset_from_config

    n = 30
    cfg = load_config("bonn", [f"data.max_frames={n}"])
    run = tmp_path / "run"
    run.mkdir()
    save_config(cfg, run / "config.yaml")
    ds = dataset_from_config(CROWD_420, cfg, is_path=True)
    decisions = [{"frame": i, "timestamp": r_t, "objects": []}
                 for i, r_t in enumerate(ds.records[j].t_rgb for j in ds.raw_indices)]
    (run / "decisions.jsonl").write_text("".join(json.dumps(d) + "\n" for d in decisions))
    (run / "metrics.json").write_text(json.dumps({"metrics": {"sequence": CROWD_420.name}}))
    spec = finished_run_spec(run, data_root=str(DATA))
    assert spec.source == "rgbd_bonn_crowd_420" and not spec.is_path
    got = run_motion_labels(spec, decisions)
    assert got.note is None, got.note
    labels = got.labels
    assert sorted(labels) == list(range(n))
    people: dict[int, list[MotionLabel]] = {}
    chairs = []
    for f in range(n):
        for lab in labels[f].values():
            assert lab.frame == f
            if lab.class_name == "person":
                people.setdefault(lab.id, []).append(lab)
            elif lab.class_name == "chair":
                chairs.append(lab)
    assert people and chairs
    assert any(any(lab.moving for lab in labs[:10]) for labs in people.values()), \
        {i: [(lab.frame, lab.speed_mps) for lab in labs[:10]] for i, labs in people.items()}
    assert all(lab.moving is False for lab in chairs)
    # the masks are the processed frames' size: the people cover thousands of pixels at 320x240
    assert max(lab.n_pixels for labs in people.values() for lab in labs) > 2000
