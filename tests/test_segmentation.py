"""Instance masks: the mask folder format, id association, the LiteRT YOLO-seg runner on
real TUM frames, and the `gassidy segment` command."""
from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from gassidy_core.camera import Intrinsics
from gassidy_core.data.frame import Frame
from gassidy_core.errors import SegmentationError
from gassidy_core.segmentation.association import MaskAssociator, TrackingSegmenter
from gassidy_core.segmentation.base import Instance, Segmenter
from gassidy_core.segmentation.factory import make_segmenter
from gassidy_core.segmentation.mask_folder import MaskFolderSegmenter, MaskFolderWriter

from shared_material import SHARED
MODEL = SHARED / "models" / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"
FRAMES = SHARED / "data" / "tum_fr3_walking_xyz" / "frames"
STEM1 = "1341846313.553992"

HAVE_LITERT = importlib.util.find_spec("ai_edge_litert") is not None
needs_model = pytest.mark.skipif(
    not HAVE_LITERT or not MODEL.is_file() or not (FRAMES / "rgb" / f"{STEM1}.png").is_file(),
    reason=(
        "needs ai_edge_litert (pip install ai-edge-litert)" if not HAVE_LITERT
        else f"needs the shared model and frames under {SHARED}"
    ),
)

H, W = 48, 64


def make_frame(stem: str, h: int = H, w: int = W, rgb: np.ndarray | None = None, index: int = 0) -> Frame:
    if rgb is None:
        rgb = np.zeros((h, w, 3), np.uint8)
    h, w = rgb.shape[:2]
    return Frame(
        index=index, timestamp=float(index), rgb=rgb, depth_m=np.zeros((h, w), np.float32),
        intrinsics=Intrinsics(50.0, 50.0, w / 2, h / 2, w, h), rgb_path=Path(f"/seq/rgb/{stem}.png"),
    )


def box(x0, y0, x1, y1, h=H, w=W) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


# ----------------------------------------------------------------------------- mask folder

def test_mask_folder_round_trip(tmp_path):
    frames = {
        "000": [Instance(3, "person", 0.9, box(0, 0, 10, 10)), Instance(7, "chair", 0.5, box(20, 20, 40, 30))],
        "001": [Instance(3, "person", 0.8, box(2, 0, 12, 10))],
        "002": [],
    }
    with MaskFolderWriter(tmp_path / "masks") as w:
        for stem, inst in frames.items():
            w.write(stem, inst, shape=(H, W))
    assert json.loads((tmp_path / "masks" / "instances.json").read_text()) == {"3": "person", "7": "chair"}
    assert cv2.imread(str(tmp_path / "masks" / "000.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    seg = MaskFolderSegmenter(tmp_path / "masks")
    for stem, inst in frames.items():
        got = seg.segment(make_frame(stem))
        assert [(g.id, g.class_name) for g in got] == [(i.id, i.class_name) for i in sorted(inst, key=lambda i: i.id)]
        for g in got:
            want = next(i for i in inst if i.id == g.id)
            assert np.array_equal(g.mask, want.mask) and g.score == 1.0
    assert seg.segment(make_frame("no_such_frame")) == []  # no mask file -> no objects


def test_mask_folder_accepts_8bit(tmp_path):
    (tmp_path / "instances.json").write_text('{"1": "person"}')
    cv2.imwrite(str(tmp_path / "a.png"), box(5, 5, 9, 9).astype(np.uint8))
    (inst,) = MaskFolderSegmenter(tmp_path).segment(make_frame("a"))
    assert inst.id == 1 and inst.class_name == "person" and inst.mask.sum() == 16


def test_mask_folder_wrong_size(tmp_path):
    (tmp_path / "instances.json").write_text('{"1": "person"}')
    cv2.imwrite(str(tmp_path / "a.png"), np.ones((20, 30), np.uint16))
    with pytest.raises(SegmentationError) as e:
        MaskFolderSegmenter(tmp_path).segment(make_frame("a"))
    msg = str(e.value)
    assert "a.png" in msg and "30x20" in msg and f"{W}x{H}" in msg


def test_mask_folder_unknown_id(tmp_path):
    (tmp_path / "instances.json").write_text('{"1": "person"}')
    lab = np.zeros((H, W), np.uint16)
    lab[:5] = 1
    lab[10:15] = 42
    lab[20:25] = 9
    cv2.imwrite(str(tmp_path / "b.png"), lab)
    with pytest.raises(SegmentationError) as e:
        MaskFolderSegmenter(tmp_path).segment(make_frame("b"))
    msg = str(e.value)
    assert "b.png" in msg and "9" in msg and "42" in msg and "instances.json" in msg


def test_mask_folder_unreadable_png(tmp_path):
    (tmp_path / "instances.json").write_text('{"1": "person"}')
    (tmp_path / "c.png").write_bytes(b"this is not a png")
    with pytest.raises(SegmentationError, match="c.png"):
        MaskFolderSegmenter(tmp_path).segment(make_frame("c"))


def test_mask_folder_missing_instances_json(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((H, W), np.uint16))
    with pytest.raises(SegmentationError) as e:
        MaskFolderSegmenter(tmp_path)
    assert "instances.json" in str(e.value) and "expected" in str(e.value)


def test_mask_folder_bad_instances_json(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((H, W), np.uint16))
    (tmp_path / "instances.json").write_text('{"one": "person"}')
    with pytest.raises(SegmentationError, match="instances.json.*'one'"):
        MaskFolderSegmenter(tmp_path)
    (tmp_path / "instances.json").write_text("{not json")
    with pytest.raises(SegmentationError, match="instances.json"):
        MaskFolderSegmenter(tmp_path)


def test_mask_folder_empty_warns(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="gassidy.segmentation"):
        seg = MaskFolderSegmenter(tmp_path)
    assert any("no frame will have objects" in r.getMessage() for r in caplog.records)
    assert seg.segment(make_frame("x")) == []


def test_mask_folder_missing_dir(tmp_path):
    with pytest.raises(SegmentationError, match="does not exist"):
        MaskFolderSegmenter(tmp_path / "nope")


# ----------------------------------------------------------------------------- association

def raw(*items) -> list[Instance]:
    """Instances without persistent ids (id 0), as a raw detector gives them."""
    return [Instance(0, cls, 0.9, m) for cls, m in items]


def test_crossing_objects_keep_ids():
    assoc = MaskAssociator()
    ids_a, ids_b = set(), set()
    for t in range(12):  # A moves right, B moves left; they overlap and pass each other
        xa, xb = 2 + 4 * t, 46 - 4 * t
        # Detector output order changes every frame, so ids cannot come from the order.
        items = [("person", box(xa, 10, xa + 16, 30)), ("person", box(xb, 16, xb + 16, 36))]
        if t % 2:
            items.reverse()
        out = assoc.update(raw(*items))
        by_pos = {int(np.argwhere(o.mask)[0][0]): o.id for o in out}  # top row -> id
        ids_a.add(by_pos[10])
        ids_b.add(by_pos[16])
    assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a != ids_b


def test_reappearing_within_max_age_keeps_id():
    assoc = MaskAssociator(max_age=5)
    (first,) = assoc.update(raw(("person", box(10, 10, 30, 30))))
    for _ in range(5):  # unseen for max_age frames
        assert assoc.update([]) == []
    (again,) = assoc.update(raw(("person", box(12, 10, 32, 30))))
    assert again.id == first.id


def test_new_object_after_max_age_gets_fresh_id():
    assoc = MaskAssociator(max_age=3)
    seen = set()
    a, b = assoc.update(raw(("person", box(10, 10, 30, 30)), ("chair", box(40, 10, 60, 30))))
    seen |= {a.id, b.id}
    for _ in range(4):  # the person stays away longer than max_age; the chair stays
        (c,) = assoc.update(raw(("chair", box(40, 10, 60, 30))))
        assert c.id == b.id
    out = assoc.update(raw(("person", box(10, 10, 30, 30)), ("chair", box(40, 10, 60, 30))))
    new = next(o for o in out if o.class_name == "person")
    assert new.id not in seen and new.id > 0
    assert next(o for o in out if o.class_name == "chair").id == b.id


def test_class_mismatch_needs_a_higher_iou():
    # Another class matches only at cross_class_iou (0.5), the same class at 0.3.
    assoc = MaskAssociator()
    (a,) = assoc.update(raw(("person", box(10, 10, 30, 30))))
    (b,) = assoc.update(raw(("chair", box(18, 10, 38, 30))))  # IoU 240/560 = 0.43
    assert b.id != a.id
    assoc = MaskAssociator()
    (a,) = assoc.update(raw(("person", box(10, 10, 30, 30))))
    (b,) = assoc.update(raw(("person", box(18, 10, 38, 30))))
    assert b.id == a.id


def test_low_iou_not_matched():
    assoc = MaskAssociator(iou_threshold=0.3)
    (a,) = assoc.update(raw(("person", box(0, 0, 20, 20))))
    (b,) = assoc.update(raw(("person", box(15, 0, 35, 20))))  # IoU 100/700
    assert b.id != a.id


def test_tracking_segmenter_wraps_inner():
    class Inner(Segmenter):
        def __init__(self):
            self.t = 0

        def segment(self, frame):
            self.t += 1
            x = 5 + 2 * self.t
            return [Instance(99, "dog", 0.7, box(x, 5, x + 20, 25))]  # non-persistent id

    seg = TrackingSegmenter(Inner())
    ids = {seg.segment(make_frame(str(i)))[0].id for i in range(5)}
    assert ids == {1}


# ----------------------------------------------------------------------------- factory

def test_factory(tmp_path):
    assert make_segmenter(None, None) is None
    (tmp_path / "m").mkdir()
    assert isinstance(make_segmenter(None, str(tmp_path / "m")), MaskFolderSegmenter)
    assert isinstance(make_segmenter(str(tmp_path / "m"), None), MaskFolderSegmenter)
    with pytest.raises(SegmentationError, match="unknown kind"):
        make_segmenter(str(tmp_path / "model.bin"), None)
    with pytest.raises(SegmentationError, match="missing.tflite does not exist"):
        make_segmenter(str(tmp_path / "missing.tflite"), None)
    with pytest.raises(SegmentationError, match="not both"):
        make_segmenter(str(tmp_path / "a.tflite"), str(tmp_path / "m"))


def test_litert_missing_hint(monkeypatch, tmp_path):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name.startswith("ai_edge_litert"):
            raise ImportError("No module named 'ai_edge_litert'")
        return real_import(name, *a, **k)

    model = tmp_path / "m.tflite"
    model.write_bytes(b"x")
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(SegmentationError, match="pip install ai-edge-litert"):
        make_segmenter(str(model), None)


@pytest.mark.skipif(importlib.util.find_spec("ultralytics") is None,
                    reason="ultralytics is not installed (optional extra: pip install ultralytics)")
def test_ultralytics_missing_model_is_not_downloaded(tmp_path):
    with pytest.raises(SegmentationError, match="does not exist"):
        make_segmenter(str(tmp_path / "yolo11n-seg.pt"), None)
    assert not (tmp_path / "yolo11n-seg.pt").exists()


@pytest.mark.skipif(importlib.util.find_spec("ultralytics") is None,
                    reason="ultralytics is not installed (optional extra: pip install ultralytics)")
@needs_model
def test_ultralytics_tracker_persistent_ids():
    from gassidy_core.segmentation.ultralytics_yolo import UltralyticsYoloSegmenter

    seg = UltralyticsYoloSegmenter(MODEL, classes=["person"], imgsz=320, device="cpu")
    stems = [STEM1, "1341846313.592026"]
    out = [seg.segment(make_frame(s, rgb=load_rgb(FRAMES / "rgb" / f"{s}.png"))) for s in stems]
    assert len(out[0]) == 2 and {i.id for i in out[0]} == {i.id for i in out[1]}
    assert all(i.class_name == "person" and i.mask.shape == (480, 640) for i in out[0])


def test_ultralytics_missing_hint(monkeypatch, tmp_path):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "ultralytics" or name.startswith("ultralytics."):
            raise ImportError("No module named 'ultralytics'")
        return real_import(name, *a, **k)

    model = tmp_path / "m.pt"
    model.write_bytes(b"x")
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(SegmentationError, match="pip install ultralytics"):
        make_segmenter(str(model), None)


class FakeInterpreter:
    """A float32 YOLO-seg "model" with a hand-made output, layout [1, N, C] / [1, nm, Hp, Wp]."""

    def __init__(self, model_path=None, num_threads=None):
        n, nm = 3, 2
        det = np.zeros((n, 4 + 80 + nm), np.float32)
        det[0, :4] = [32 / 64, 32 / 64, 20 / 64, 10 / 64]   # frame box x 22..42, y 19..29
        det[0, 4 + 0] = 0.9                                   # person
        det[0, 84:] = [10.0, 0.0]
        det[1] = det[0]
        det[1, 0] += 1 / 64                                    # near-duplicate: NMS removes it
        det[1, 4] = 0.8
        det[2] = det[0]
        det[2, 4] = 0.1                                        # below the confidence threshold
        self.det = det[None]
        proto = np.zeros((1, nm, 16, 16), np.float32)
        proto[0, 0] = 1.0
        self.proto = proto

    def allocate_tensors(self):
        pass

    def get_input_details(self):
        return [{"index": 0, "shape": np.array([1, 64, 64, 3]), "dtype": np.float32, "quantization": (0.0, 0)}]

    def get_output_details(self):
        return [
            {"index": 1, "shape": np.array(self.proto.shape), "dtype": np.float32, "quantization": (0.0, 0)},
            {"index": 2, "shape": np.array(self.det.shape), "dtype": np.float32, "quantization": (0.0, 0)},
        ]

    def set_tensor(self, index, value):
        assert index == 0 and value.dtype == np.float32 and value.shape == (1, 64, 64, 3)
        assert 0.0 <= value.min() and value.max() <= 1.0

    def invoke(self):
        pass

    def get_tensor(self, index):
        return {1: self.proto, 2: self.det}[index]


def test_litert_decoding_geometry_float_model(monkeypatch, tmp_path):
    from gassidy_core.segmentation import litert_yolo

    monkeypatch.setattr(litert_yolo, "_load_interpreter_class", lambda: FakeInterpreter)
    model = tmp_path / "fake.tflite"
    model.write_bytes(b"x")
    seg = litert_yolo.LiteRTYoloSegmenter(model)
    (inst,) = seg.segment(make_frame("f", h=48, w=64))
    assert inst.class_name == "person" and abs(inst.score - 0.9) < 1e-6
    assert np.array_equal(inst.mask, box(22, 19, 42, 29, h=48, w=64))
    assert litert_yolo.LiteRTYoloSegmenter(model, classes=["chair"]).segment(make_frame("f", h=48, w=64)) == []
    with pytest.raises(SegmentationError, match="unknown class name"):
        litert_yolo.LiteRTYoloSegmenter(model, classes=["persn"])


# ----------------------------------------------------------------------------- real model

def load_rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@needs_model
def test_litert_yolo_finds_both_people():
    from gassidy_core.segmentation.litert_yolo import LiteRTYoloSegmenter

    seg = LiteRTYoloSegmenter(MODEL)
    frame = make_frame(STEM1, rgb=load_rgb(FRAMES / "rgb" / f"{STEM1}.png"))
    inst = seg.segment(frame)
    people = [i for i in inst if i.class_name == "person"]
    assert len(people) == 2
    for i in inst:
        assert i.mask.shape == (480, 640) and i.mask.dtype == bool and 0.25 < i.score <= 1.0
    union = np.logical_or.reduce([p.mask for p in people])
    gt = cv2.imread(str(FRAMES / "person_masks" / f"{STEM1}_yolact.png"), cv2.IMREAD_GRAYSCALE) > 127
    iou = (union & gt).sum() / (union | gt).sum()
    assert iou >= 0.8, f"person IoU {iou:.3f}"
    # Class filter: only people are kept.
    only = LiteRTYoloSegmenter(MODEL, classes=["person"]).segment(frame)
    assert [i.class_name for i in only] == ["person", "person"]


@needs_model
def test_segment_command_writes_persistent_ids(tmp_path, capsys):
    from app.commands import segment as segment_cmd

    seq = tmp_path / "seq"
    (seq / "rgb").mkdir(parents=True)
    for p in sorted((FRAMES / "rgb").glob("*.png")):
        shutil.copy(p, seq / "rgb" / p.name)
    parser = argparse.ArgumentParser()
    segment_cmd.register(parser.add_subparsers())
    args = parser.parse_args(["segment", "--path", str(seq), "--seg-model", str(MODEL), "--classes", "person"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "per-frame" in out
    masks = seq / "masks"
    classes = json.loads((masks / "instances.json").read_text())
    assert set(classes.values()) == {"person"}
    stems = sorted(p.stem for p in (seq / "rgb").glob("*.png"))
    ids = [set(np.unique(cv2.imread(str(masks / f"{s}.png"), cv2.IMREAD_UNCHANGED))) - {0} for s in stems]
    # The first two frames are 0.04 s apart: the same two people keep their ids.
    assert len(ids[0]) == 2 and ids[0] == ids[1]
    assert all(str(i) in classes for s in ids for i in s)
    # Read back through the mask folder source.
    got = MaskFolderSegmenter(masks).segment(make_frame(stems[0], rgb=load_rgb(seq / "rgb" / f"{stems[0]}.png")))
    assert {g.id for g in got} == {int(i) for i in ids[0]}
    # A second run refuses to overwrite unless asked.
    assert args.func(args) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_segment_command_bad_path(tmp_path, capsys):
    from app.commands import segment as segment_cmd

    parser = argparse.ArgumentParser()
    segment_cmd.register(parser.add_subparsers())
    args = parser.parse_args(["segment", "--path", str(tmp_path / "none"), "--seg-model", "m.tflite"])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "none" in err and "rgb.txt" in err


# ----------------------------------------------------------------------------- ground truth

def test_ground_truth_segmenter_returns_synthetic_instances():
    from gassidy_core.data.synthetic import generate_sequence
    from gassidy_core.segmentation import GroundTruthSegmenter

    seq = generate_sequence("walking", n_frames=2, width=64, height=48, seed=1)
    seg = GroundTruthSegmenter()
    for f in seq.frames:
        got = seg.segment(f)
        want = f.extras["instances"]
        assert [(g.id, g.class_name, g.score) for g in got] == [(w.id, w.class_name, 1.0) for w in want]
        assert got and all(np.array_equal(g.mask, w.mask) for g, w in zip(got, want))
        ids = f.extras["instance_ids"]
        assert all(np.array_equal(g.mask, ids == g.id) for g in got)
    only = GroundTruthSegmenter(classes=["chair"]).segment(seq.frames[0])
    assert {g.class_name for g in only} == {"chair"}


def test_ground_truth_segmenter_resizes_to_frame():
    from gassidy_core.segmentation import GroundTruthSegmenter

    big = box(8, 8, 40, 30, h=96, w=128)
    tiny = np.zeros((96, 128), bool)
    tiny[1, 1] = True  # lost in a 2x nearest-neighbour downscale
    frame = make_frame("a")
    frame.extras["instances"] = [Instance(3, "person", 1.0, big), Instance(4, "cup", 1.0, tiny)]
    got = GroundTruthSegmenter().segment(frame)
    assert [g.id for g in got] == [3]
    np.testing.assert_array_equal(got[0].mask, box(4, 4, 20, 15))


def test_ground_truth_segmenter_without_masks_logs_once(caplog):
    from gassidy_core.segmentation import GroundTruthSegmenter

    seg = GroundTruthSegmenter()
    with caplog.at_level(logging.WARNING, logger="gassidy.segmentation"):
        assert seg.segment(make_frame("a")) == []
        assert seg.segment(make_frame("b")) == []
    msgs = [r.getMessage() for r in caplog.records if r.name == "gassidy.segmentation"]
    assert len(msgs) == 1 and "no ground-truth masks" in msgs[0]


def test_factory_ground_truth(tmp_path):
    from gassidy_core.segmentation import GroundTruthSegmenter

    for name in ("ground_truth", "gt", "GT"):
        assert isinstance(make_segmenter(name, None), GroundTruthSegmenter)
    assert make_segmenter("gt", None, classes="person").classes == {"person"}
    with pytest.raises(SegmentationError, match="not both"):
        make_segmenter("gt", str(tmp_path))
