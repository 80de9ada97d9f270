"""The frame-to-frame id association (segmentation/association.py): synthetic masks with
known answers (class flips, fast motion, occlusions, crossings, duplicates), the mask
cache's record of it, and the ids it gives on the real BONN crowd slice."""
from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest

from gassidy_core.segmentation.association import (
    ASSOCIATION_VERSION,
    DEFAULTS,
    MaskAssociator,
    mask_iou_matrix,
    shift_mask,
)
from gassidy_core.segmentation.base import Instance
from gassidy_core.segmentation.factory import association_options

from shared_material import SHARED
MODEL = SHARED / "models" / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"
CROWD_420 = SHARED / "data" / "rgbd_bonn_crowd_420"

H, W = 120, 320


def box(x0, y0, x1, y1) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = True
    return m


def raw(*items) -> list[Instance]:
    """Instances without persistent ids (id 0), as a raw detector gives them."""
    return [Instance(0, cls, 0.9, m) for cls, m in items]


def one(assoc: MaskAssociator, cls: str, m: np.ndarray) -> Instance:
    (out,) = assoc.update(raw((cls, m)))
    return out


# ----------------------------------------------------------------------------- class flips

def test_a_class_flip_keeps_the_id_and_the_majority_class_is_reported():
    assoc = MaskAssociator()
    ids, classes = [], []
    labels = ["person"] * 3 + ["chair"] + ["person"] * 2 + ["chair"] * 6
    for t, cls in enumerate(labels):
        out = one(assoc, cls, box(40 + 2 * t, 20, 100 + 2 * t, 110))   # IoU ~0.94 frame to frame
        ids.append(out.id)
        classes.append(out.class_name)
    assert len(set(ids)) == 1
    # Person while person has the majority (5 : 5 keeps it), chair once chair has more.
    assert classes[:10] == ["person"] * 10 and classes[10:] == ["chair"] * 2


def test_another_class_needs_the_higher_iou_and_costs_a_little():
    assoc = MaskAssociator()
    a = one(assoc, "person", box(40, 20, 100, 110))
    # A chair at IoU 0.41 (below cross_class_iou 0.5) is another object.
    assert one(assoc, "chair", box(65, 20, 125, 110)).id != a.id
    assoc = MaskAssociator()
    a = one(assoc, "person", box(40, 20, 100, 110))
    # A chair at IoU 0.60 and a person at IoU 0.54: the person keeps the id (the switch costs 0.1).
    out = assoc.update(raw(("chair", box(55, 20, 115, 110)), ("person", box(22, 20, 82, 110))))
    iou = mask_iou_matrix([o.mask for o in out], [box(40, 20, 100, 110)])[:, 0]
    assert iou[0] > iou[1] > 0.5
    assert out[1].id == a.id and out[0].id != a.id


# ----------------------------------------------------------------------------- fast motion

def _square_run(assoc: MaskAssociator, xs) -> list[int]:
    return [one(assoc, "person", box(x, 40, x + 30, 70)).id for x in xs]


def test_a_square_accelerating_to_40px_per_frame_keeps_its_id_with_prediction_only():
    xs = [0, 10, 30, 60, 100, 140, 180, 220, 260]        # speeds 10, 20, 30, then 40 px/frame
    assert all(b - a >= 30 for a, b in zip(xs[3:], xs[4:]))   # a 30 px square: no overlap from there
    assert len(set(_square_run(MaskAssociator(), xs))) == 1
    assert len(set(_square_run(MaskAssociator(max_predict=0), xs))) > 1


def test_a_lost_tracks_prediction_is_capped():
    """Moving 10 px/frame, hidden 10 frames, back 30 px further on (it stopped behind
    something): three frames of motion find it, ten would have overshot."""
    def run(max_predict: int) -> set[int]:
        assoc = MaskAssociator(max_predict=max_predict)
        ids = {one(assoc, "person", box(x, 40, x + 40, 80)).id for x in range(0, 50, 10)}
        for _ in range(10):
            assert assoc.update([]) == []
        ids.add(one(assoc, "person", box(70, 40, 110, 80)).id)
        return ids

    assert len(run(DEFAULTS["max_predict"])) == 1
    assert len(run(100)) == 2


# ----------------------------------------------------------------------------- occlusions

def test_a_track_hidden_for_10_frames_comes_back_with_its_id():
    assoc = MaskAssociator()
    assert DEFAULTS["max_age"] == 30                       # about 1 s at 30 Hz
    first = [one(assoc, "person", box(50 + t, 20, 110 + t, 110)).id for t in range(3)]
    for _ in range(10):
        assoc.update([])
    assert one(assoc, "person", box(53, 20, 113, 110)).id == first[0] == first[-1]


def test_a_track_hidden_longer_than_max_age_gets_a_new_id_never_an_old_one():
    assoc = MaskAssociator(max_age=30)
    a = one(assoc, "person", box(50, 20, 110, 110))
    b = one(assoc, "person", box(50, 20, 110, 110))
    assert a.id == b.id
    for _ in range(31):
        assoc.update([])
    c = one(assoc, "person", box(50, 20, 110, 110))
    assert c.id != a.id and c.id > a.id
    assoc.reset()
    assert one(assoc, "person", box(50, 20, 110, 110)).id > c.id


def _passing_behind(handoff: bool, behind_cls: str = "person"):
    """A person (30 px wide) walks right behind another standing in front (x 120..180):
    seen while at least 40 % of it shows, hidden in between, out on the other side."""
    assoc = MaskAssociator(occlusion_handoff=handoff)
    front = box(120, 10, 180, 115)
    walker_ids, front_ids = [], []
    for t in range(30):
        x = 40 + 6 * t
        visible = box(x, 30, x + 30, 100) & ~front
        items = [("person", front)]
        if visible.sum() >= 0.4 * 30 * 70:
            items.append((behind_cls, visible))
        out = assoc.update(raw(*items))
        front_ids.append(out[0].id)
        if len(out) > 1:
            walker_ids.append((t, out[1].id))
    return walker_ids, set(front_ids)


def test_a_person_passing_behind_another_comes_out_with_its_id():
    seen, front = _passing_behind(handoff=True)
    frames = [t for t, _ in seen]
    assert frames[0] == 0 and frames[-1] == 29 and len(frames) < 30     # hidden for a while
    assert len({i for _, i in seen}) == 1 and len(front) == 1
    # Without the hand-off the one who comes out is someone new.
    seen, _ = _passing_behind(handoff=False)
    assert len({i for _, i in seen}) == 2


def _newcomer_beside_the_occluder(occluder_cls: str) -> tuple[int, int]:
    """A chair (x 150..180) is hidden by something walking right over it; while it is
    hidden, another chair shows up just beside the walker: (hidden chair id, newcomer id)."""
    assoc = MaskAssociator()
    chair = box(150, 60, 180, 110)
    hidden = assoc.update(raw(("chair", chair), (occluder_cls, box(60, 10, 100, 115))))[0].id
    for t in range(1, 10):                               # hidden from t = 7 on
        walker = box(60 + 10 * t, 10, 100 + 10 * t, 115)
        items = [(occluder_cls, walker)]
        if (chair & ~walker).sum() >= 0.4 * chair.sum():
            items.append(("chair", chair & ~walker))
        assert len(assoc.update(raw(*items))) == (1 if t >= 7 else 2)
    newcomer = assoc.update(raw((occluder_cls, walker), ("chair", box(196, 60, 226, 110))))[1].id
    return hidden, newcomer


def test_an_object_hidden_by_one_of_another_class_is_not_handed_to_a_newcomer():
    """A chair hidden by a person walking past is left to the overlap test (a hidden chair
    most often stays put): another chair showing up beside the person is a new object.
    Hidden by another chair (objects of one class passing each other), it is handed on."""
    hidden, newcomer = _newcomer_beside_the_occluder("person")
    assert newcomer != hidden
    hidden, newcomer = _newcomer_beside_the_occluder("chair")
    assert newcomer == hidden


def test_two_objects_crossing_with_a_frame_of_full_overlap_keep_their_ids():
    assoc = MaskAssociator()
    ids_a, ids_b = set(), set()
    for t in range(31):
        xa, xb = 10 + 8 * t, 250 - 8 * t                # the same box at t = 15
        items = [("person", box(xa, 30, xa + 40, 90)), ("person", box(xb, 30, xb + 40, 90))]
        if t % 2:
            items.reverse()
        out = assoc.update(raw(*items))
        if t % 2:
            out.reverse()
        if t != 15:                                     # at 15 nothing tells the two apart
            ids_a.add(out[0].id)
            ids_b.add(out[1].id)
    # After the frame where both masks are one, each track's motion tells which is which.
    assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a != ids_b


def test_a_duplicate_detection_hands_the_id_on_when_the_first_one_stops():
    """The detector reports an object twice (its upper half and the whole), then only the
    whole: the id goes on with the whole."""
    assoc = MaskAssociator()
    a = one(assoc, "person", box(100, 10, 140, 60))
    both = assoc.update(raw(("person", box(100, 10, 140, 60)), ("person", box(98, 10, 142, 110))))
    assert both[0].id == a.id and both[1].id != a.id
    assert one(assoc, "person", box(99, 10, 143, 111)).id == a.id
    assert one(assoc, "person", box(100, 10, 144, 112)).id == a.id


# ----------------------------------------------------------------------------- invariants

def test_ids_are_unique_per_frame_never_reissued_and_deterministic():
    rng = np.random.default_rng(7)
    frames = []
    objects = [(rng.integers(0, 250), rng.integers(0, 60), rng.choice(["person", "chair"])) for _ in range(8)]
    for _ in range(60):
        items = []
        for k, (x, y, cls) in enumerate(objects):
            if rng.random() < 0.8:
                items.append((cls if rng.random() < 0.9 else "couch", box(x, y, x + 50, y + 50)))
            objects[k] = (int(np.clip(x + rng.integers(-12, 13), 0, 260)),
                          int(np.clip(y + rng.integers(-4, 5), 0, 60)), cls)
        frames.append(raw(*items))

    def run():
        assoc = MaskAssociator()
        return [[(o.id, o.class_name) for o in assoc.update(f)] for f in frames]

    first = run()
    assert first == run()
    for out in first:
        ids = [i for i, _ in out]
        assert len(ids) == len(set(ids)) and all(i >= 1 for i in ids)
    firsts = {}
    for f, out in enumerate(first):
        for i, _ in out:
            firsts.setdefault(i, f)
    order = sorted(firsts, key=lambda i: (firsts[i], i))
    assert order == sorted(order)                       # a later first sight is a larger id


def test_shift_mask_moves_without_wrapping():
    m = box(0, 0, 10, 10)
    s = shift_mask(m, 5, -3)
    assert s.sum() == 10 * 7 and s[5:15, 0:7].all()
    assert not shift_mask(m, 0, -10).any() and not shift_mask(m, H, 0).any()
    assert (shift_mask(m, 0, 0) == m).all()


def test_the_association_options_name_its_version_and_only_for_models_it_wraps():
    opts = association_options("/m/yolo-seg.tflite")
    assert opts["version"] == ASSOCIATION_VERSION and opts["max_age"] == DEFAULTS["max_age"]
    assert association_options("/m/yolo-seg.tflite", max_age=10, assoc_iou=0.4)["max_age"] == 10
    assert association_options("/m/yolo-seg.tflite", assoc_iou=0.4)["iou_threshold"] == 0.4
    assert association_options("/m/yolov8n-seg.pt") is None and association_options(None) is None
    with pytest.raises(ValueError):
        MaskAssociator(max_predict=-1)


def test_a_mask_folder_names_an_id_by_its_majority_class_without_warnings(tmp_path, caplog):
    """The first detection says chair, the next four person: the folder's instances.json
    names the id person (the latest class the association reported), and nothing warns."""
    import json
    import logging

    import cv2

    from gassidy_core.segmentation.association import TrackingSegmenter
    from gassidy_core.segmentation.base import Segmenter
    from gassidy_core.segmentation.precompute import segment_images

    class Flipping(Segmenter):
        def __init__(self):
            self.t = 0

        def segment(self, frame):
            self.t += 1
            return [Instance(1, "chair" if self.t == 1 else "person", 0.8, box(40, 20, 100, 110))]

    items = []
    for k in range(5):
        path = tmp_path / "rgb" / f"{k}.png"
        path.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(path), np.zeros((H, W, 3), np.uint8))
        items.append((float(k), path))
    with caplog.at_level(logging.WARNING, logger="gassidy.segmentation"):
        stats = segment_images(TrackingSegmenter(Flipping()), items, tmp_path / "masks")
    assert json.loads((tmp_path / "masks" / "instances.json").read_text()) == {"1": "person"}
    assert stats.classes == {1: "person"} and not caplog.records


# ----------------------------------------------------------------------------- the real slice

def _real_data_missing() -> str | None:
    if not CROWD_420.is_dir():
        return f"the BONN crowd_420 slice is not at {CROWD_420} (../shared is absent)"
    if not MODEL.is_file():
        return f"the shared YOLOv8n-seg model is not at {MODEL} (../shared is absent)"
    if importlib.util.find_spec("ai_edge_litert") is None:
        return "the LiteRT runtime is not installed (pip install -e '.[litert]')"
    return None


@pytest.mark.skipif(_real_data_missing() is not None, reason=_real_data_missing() or "")
def test_people_keep_their_ids_on_the_first_60_frames_of_crowd_420():
    """The default segmenter's model and options over the raw images: three people walk
    across the first frames and two of them pass behind the third. Measured: 5 person ids
    with this association (7 with the IoU-only one before it); frame 30 shows the three
    of frame 0 with their ids (before: one of them)."""
    from gassidy_core.segmentation.factory import make_segmenter
    from gassidy_core.segmentation.precompute import list_rgb_images, load_raw_frame

    t0 = time.perf_counter()
    seg = make_segmenter(str(MODEL), None)
    try:
        frames = [[o for o in seg.segment(load_raw_frame(i, ts, p)) if o.class_name == "person"]
                  for i, (ts, p) in enumerate(list_rgb_images(CROWD_420)[:60])]
    finally:
        seg.close()
    assert time.perf_counter() - t0 < 60
    people = {o.id for f in frames for o in f}
    assert len(people) <= 6, sorted(people)
    at0, at30 = {o.id for o in frames[0]}, {o.id for o in frames[30]}
    assert len(at0 & at30) >= 2, (at0, at30)
