"""The data modules agree with each other end to end: a synthetic sequence written to disk
and read back by the TUM loader gives the in-memory frames (pixels, depth, camera, poses,
stems), its mask folder gives the in-memory ground-truth instances, the prefetcher keeps
the order, and `gassidy segment` writes a mask folder the mask reader accepts."""
from __future__ import annotations

import argparse
import importlib.util
import json
import logging

import cv2
import numpy as np
import pytest

from gassidy_core.data.prefetch import Prefetcher
from gassidy_core.data.resize import downscale_depth
from gassidy_core.data.registry import open_dataset
from gassidy_core.data.synthetic import TUM_FR3_INTRINSICS, generate_sequence
from gassidy_core.errors import SegmentationError
from gassidy_core.segmentation import GroundTruthSegmenter, MaskFolderSegmenter, make_segmenter

from shared_material import SHARED
MODEL = SHARED / "models" / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"
HAVE_LITERT = importlib.util.find_spec("ai_edge_litert") is not None

W, H = 160, 120


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """(in-memory sequence, folder it was written to)."""
    seq = generate_sequence("walking", n_frames=6, width=W, height=H, seed=3)
    root = tmp_path_factory.mktemp("synthetic") / "walking_seed3"
    assert seq.write(root) == root
    return seq, root


def assert_same_instances(got, want):
    assert [(i.id, i.class_name) for i in got] == [(i.id, i.class_name) for i in want]
    for g, w in zip(got, want):
        assert g.mask.dtype == bool and g.mask.shape == w.mask.shape
        np.testing.assert_array_equal(g.mask, w.mask)


def test_written_sequence_reads_back_identically(written):
    seq, root = written
    ds = open_dataset(str(root))
    mem = seq.frames
    assert len(ds) == len(mem) == 6
    assert ds.intrinsics == mem[0].intrinsics == TUM_FR3_INTRINSICS.scaled(W, H)
    assert ds.has_ground_truth
    # groundtruth.txt is stamped at the rgb timestamps, so no pose is interpolated
    np.testing.assert_array_equal(ds.gt_trajectory().timestamps, [f.timestamp for f in mem])
    masks = MaskFolderSegmenter(root / "masks")
    gt = GroundTruthSegmenter()
    for i, (m, f) in enumerate(zip(mem, ds)):
        assert f.index == m.index == i
        assert f.timestamp == m.timestamp and f.stem == m.stem
        assert f.intrinsics == m.intrinsics
        np.testing.assert_array_equal(f.rgb, m.rgb)
        assert f.depth_m.dtype == m.depth_m.dtype == np.float32
        np.testing.assert_array_equal(f.depth_m, m.depth_m)   # same 1/5000 m quantisation
        np.testing.assert_allclose(f.gt_pose_c2w, m.gt_pose_c2w, rtol=0, atol=1e-6)
        from_folder = masks.segment(f)
        assert_same_instances(from_folder, m.extras["instances"])
        assert_same_instances(gt.segment(m), m.extras["instances"])
        assert {i.score for i in from_folder} <= {1.0}


def test_stride_start_and_processing_resolution(written):
    seq, root = written
    mem = seq.frames
    ds = open_dataset(str(root), start=1, stride=2, width=80, height=60)
    assert list(ds.raw_indices) == [1, 3, 5] and len(ds) == 3
    k = mem[0].intrinsics.scaled(80, 60)
    assert ds.intrinsics == k
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx(
        tuple(getattr(TUM_FR3_INTRINSICS.scaled(80, 60), a) for a in ("fx", "fy", "cx", "cy")))
    # the documented path for masks at another resolution: nearest-neighbour resize
    resizing = MaskFolderSegmenter(root / "masks", resize_to_frame=True)
    strict = MaskFolderSegmenter(root / "masks")
    gt = GroundTruthSegmenter()
    for i, f in enumerate(ds):
        m = mem[1 + 2 * i]
        assert f.index == i and f.stem == m.stem and f.timestamp == m.timestamp
        assert f.rgb.shape == (60, 80, 3) and f.depth_m.shape == (60, 80)
        assert f.intrinsics == k
        np.testing.assert_array_equal(f.rgb, cv2.resize(m.rgb, (80, 60), interpolation=cv2.INTER_AREA))
        # depth: block means at the colour's pixel centres (tests/test_real_data_parts.py holds
        # downscale_depth to a naive loop)
        np.testing.assert_array_equal(f.depth_m, downscale_depth(m.depth_m, 80, 60))
        np.testing.assert_allclose(f.gt_pose_c2w, m.gt_pose_c2w, rtol=0, atol=1e-6)
        got = resizing.segment(f)
        ids_small = cv2.resize(m.extras["instance_ids"], (80, 60), interpolation=cv2.INTER_NEAREST)
        assert [g.id for g in got] == sorted(set(np.unique(ids_small).tolist()) - {0})
        classes = seq.instances_classes
        for g in got:
            assert g.mask.shape == (60, 80) and g.class_name == classes[g.id]
            np.testing.assert_array_equal(g.mask, ids_small == g.id)
        # the ground-truth source resizes the same way
        small = type(m)(index=m.index, timestamp=m.timestamp, rgb=f.rgb, depth_m=f.depth_m,
                        intrinsics=k, extras=m.extras)
        assert_same_instances(gt.segment(small), got)
        with pytest.raises(SegmentationError, match="80x60"):
            strict.segment(f)


def test_labels_json_matches_mask_files(written):
    seq, root = written
    labels = json.loads((root / "labels.json").read_text())
    assert labels == seq.labels
    classes = json.loads((root / "masks" / "instances.json").read_text())
    seen = set()
    for stem, entry in labels.items():
        ids = cv2.imread(str(root / "masks" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert ids.dtype == np.uint16
        assert entry["present"] == sorted(set(np.unique(ids).tolist()) - {0})
        assert set(entry["moving"]) <= set(seq.instances_classes)
        seen.update(entry["present"])
    assert {int(k) for k in classes} == seen
    assert all(classes[str(i)] == seq.instances_classes[i] for i in seen)


@pytest.mark.parametrize("depth", [0, 2])
def test_prefetcher_keeps_frames_and_order(written, depth):
    _, root = written
    ds = open_dataset(str(root), stride=2)
    direct = list(ds)
    with Prefetcher(ds, depth=depth) as pf:
        fetched = list(pf)
    assert [f.index for f in fetched] == [f.index for f in direct] == [0, 1, 2]
    assert [f.stem for f in fetched] == [f.stem for f in direct]
    for a, b in zip(fetched, direct):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.gt_pose_c2w, b.gt_pose_c2w)


def test_ground_truth_source_on_loaded_frames_is_empty(written, caplog):
    _, root = written
    seg = make_segmenter("ground_truth")
    assert isinstance(seg, GroundTruthSegmenter)
    with caplog.at_level(logging.WARNING, logger="gassidy.segmentation"):
        assert [seg.segment(f) for f in open_dataset(str(root), max_frames=3)] == [[], [], []]
    assert sum("no ground-truth masks" in r.getMessage() for r in caplog.records) == 1


@pytest.mark.skipif(not HAVE_LITERT or not MODEL.is_file(),
                    reason="needs ai_edge_litert (pip install ai-edge-litert)" if not HAVE_LITERT
                    else f"needs the shared model {MODEL}")
def test_segment_command_on_synthetic_folder(written, tmp_path, capsys):
    from app.commands import segment as segment_cmd

    _, root = written
    out = tmp_path / "yolo_masks"
    parser = argparse.ArgumentParser()
    segment_cmd.register(parser.add_subparsers())
    args = parser.parse_args(["segment", "--path", str(root), "--seg-model", str(MODEL),
                              "--out", str(out), "--limit", "3"])
    assert args.func(args) == 0, capsys.readouterr().err
    reader = MaskFolderSegmenter(out)
    frames = list(open_dataset(str(root), max_frames=3))
    assert sorted(p.stem for p in out.glob("*.png")) == [f.stem for f in frames]
    for f in frames:
        for inst in reader.segment(f):
            assert inst.mask.shape == (H, W) and inst.mask.any() and inst.id >= 1
