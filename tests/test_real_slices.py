"""End to end on the real slices in ../shared/data, at each dataset's default config, on
short windows (skipped with the reason when ../shared is absent).

- TUM fr1/rpy (static office, fast rotation): the tracker alone; nothing moves, so any
  error is the tracker's, the map's or the loader's.
- BONN crowd (people walking close to a hand-held Kinect), masks from the shared
  YOLOv8n-seg through LiteRT: the people are excluded, and metrics.json carries the
  exclusion by class and the ghost share.

Tolerances are the figures measured at the time of writing with some room (the README's
results table), so a regression in tracking, mapping or the decision fails them.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main

from shared_material import SHARED

pytestmark = [pytest.mark.slow, pytest.mark.real_data]

RPY = SHARED / "data" / "rgbd_dataset_freiburg1_rpy"
CROWD = SHARED / "data" / "rgbd_bonn_crowd"
CROWD_420 = SHARED / "data" / "rgbd_bonn_crowd_420"
MODEL = SHARED / "models" / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"


def _litert_missing() -> str | None:
    try:
        import ai_edge_litert  # noqa: F401
    except ImportError:
        return "the LiteRT runtime is not installed (pip install -e '.[litert]')"
    return None


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())["metrics"]


@pytest.mark.skipif(not RPY.is_dir(), reason=f"the TUM fr1/rpy slice is not at {RPY} (../shared is absent)")
def test_fr1_rpy_window_is_tracked_to_a_centimetre(tmp_path):
    out = tmp_path / "rpy"
    assert main(["run", "--path", str(RPY), "--frames", "20", "--baseline", "--quiet", "--out", str(out)]) == 0
    m = _metrics(out)
    assert m["frames"] == 20
    ate = m["trajectory"]["ate_rmse_cm"]
    assert ate is not None and ate < 1.5, f"ATE {ate:.2f} cm on the first 20 frames"
    images = m["images"]
    assert images["psnr_static_depth_db"] > 24.0, images["psnr_static_depth_db"]
    assert images["ghost_fraction"] is not None and images["ghost_fraction"] < 0.02
    assert not m["flags"].get("tracking_rejected")


@pytest.mark.skipif(not CROWD.is_dir(), reason=f"the BONN crowd slice is not at {CROWD} (../shared is absent)")
@pytest.mark.skipif(not MODEL.is_file(), reason=f"the shared YOLOv8n-seg model is not at {MODEL} (../shared is absent)")
@pytest.mark.skipif(_litert_missing() is not None, reason=_litert_missing() or "")
def test_crowd_window_people_are_excluded_chairs_are_not(tmp_path):
    """25 frames from the moment a person walks across the office (frame 80 of the slice),
    segmented live by the shared model: the person is kept out of tracking and the map,
    chairs are not, and the tracker stays within a few centimetres. Measured when written:
    person 0.8+ of settled pairs, ATE 2.3 cm, ghosts 6.6 %; with probation copies pruned as
    soon as an object is judged dynamic again, person 1.0, ATE 1.67 cm, ghosts 6.6 % (the
    target is 2 %, not met on this window), so the ghost bound here only guards against
    worse. The map starts with the person in view, the case that pruning all of a moved-on
    object's Gaussians at once lost (18.9 cm)."""
    out = tmp_path / "crowd"
    assert main(["run", "--path", str(CROWD), "--seg-model", str(MODEL), "--set", "data.start=80", "--frames", "25",
                 "--quiet", "--out", str(out)]) == 0
    m = _metrics(out)
    by_class = m["exclusion_by_class"]
    person = by_class["person"]
    assert person["pairs_settled"] >= 15
    assert person["share_excluded_settled"] >= 0.8, person
    chair = by_class.get("chair")
    if chair and chair["pairs_settled"]:
        assert chair["share_excluded_settled"] <= 0.2, chair
    assert m["trajectory"]["ate_rmse_cm"] < 3.0
    assert m["images"]["ghost_fraction"] is not None and m["images"]["ghost_fraction"] < 0.10


@pytest.mark.skipif(not CROWD_420.is_dir(), reason=f"the BONN crowd 420-569 slice is not at {CROWD_420} (../shared is absent)")
@pytest.mark.skipif(not MODEL.is_file(), reason=f"the shared YOLOv8n-seg model is not at {MODEL} (../shared is absent)")
@pytest.mark.skipif(_litert_missing() is not None, reason=_litert_missing() or "")
def test_people_walking_across_the_first_frame_never_steer_tracking(tmp_path):
    """With ``dynamics.filter: evidence``. The slice opens with three people walking across
    the first frame, close to the camera. A new object is undecided until its frames show it static, so none of them
    enters the first map as background or the fine phase while it moves; a chair seen
    from the first frame is used once its frames show it static and is never judged
    dynamic. Labels: the ground truth's motion of each mask (gassidy_core/eval)."""
    out = tmp_path / "crowd420"
    assert main(["run", "--path", str(CROWD_420), "--seg-model", str(MODEL), "--frames", "20", "--quiet",
                 "--set", "dynamics.filter=evidence", "--out", str(out)]) == 0
    m = _metrics(out)
    labels = m["motion_labels"]
    assert isinstance(labels, dict), labels
    moving = labels["moving_people"]
    assert moving["pairs_all"] >= 40, moving
    # Measured when written: 38 of 43 moving (frame, person) pairs from each one's 3rd frame in
    # view, 44 of 49 from frame 0 (a person coming out from behind another looks static for a
    # few frames: the frame the free-space test compares with saw the other person there, so
    # the 0.9 this guards toward is not reached yet); one chair frame of 33 judged dynamic;
    # ATE 1.60 cm over the 20 frames from the previous pose (8.05 cm over 30 when the people
    # were background); 2.22 cm with tracking started from the last rotation carried on.
    assert moving["share_excluded"] >= 0.85, moving
    furniture = labels["furniture"]
    assert furniture["share_dynamic"] <= 0.05, furniture
    decisions = [json.loads(line) for line in (out / "decisions.jsonl").read_text().splitlines()]
    first = {o["id"] for o in decisions[0]["objects"] if o["class"] == "person"}
    assert len(first) >= 2 and all(o["excluded"] for o in decisions[0]["objects"])
    assert m["trajectory"]["ate_rmse_cm"] < 2.5, m["trajectory"]


@pytest.mark.skipif(not CROWD_420.is_dir(), reason=f"the BONN crowd 420-569 slice is not at {CROWD_420} (../shared is absent)")
@pytest.mark.skipif(not MODEL.is_file(), reason=f"the shared YOLOv8n-seg model is not at {MODEL} (../shared is absent)")
@pytest.mark.skipif(_litert_missing() is not None, reason=_litert_missing() or "")
def test_a_person_back_in_use_who_walks_on_is_excluded_again(tmp_path):
    """At the default config. In crowd 420-569 a person excluded from the first frame is
    judged static again around frame 20 and walks on at 0.6-0.85 m/s. In use, it is seeded
    into the map at each keyframe, so the map follows it and hardly any of its pixels stand
    in front of the map; the frame ten frames back saw the wall where it now walks.
    Measured when written, frames 20-39: 58 of 59 moving (frame, person) pairs excluded
    (37 of 59 with the map's test alone); furniture 4 of 48 pairs excluded over the 40
    frames. Labels: the ground truth's motion of each mask."""
    out = tmp_path / "crowd420"
    assert main(["run", "--path", str(CROWD_420), "--seg-model", str(MODEL), "--frames", "40", "--quiet",
                 "--out", str(out)]) == 0
    m = _metrics(out)
    labels_of = {labels["frame"]: labels["objects"] for labels in m["motion_labels"]["per_frame"]}
    decisions = [json.loads(line) for line in (out / "decisions.jsonl").read_text().splitlines()]
    moving, excluded, furniture, furniture_excluded = 0, 0, 0, 0
    for row in decisions:
        out_now = {o["id"] for o in row["objects"] if o["excluded"]}
        for o in labels_of.get(row["frame"], []):
            if o["class"] == "person" and o["label"] == "moving" and row["frame"] >= 20:
                moving, excluded = moving + 1, excluded + (o["id"] in out_now)
            elif o["why"] == "furniture":
                furniture, furniture_excluded = furniture + 1, furniture_excluded + (o["id"] in out_now)
    assert moving >= 40, moving
    assert excluded >= 0.9 * moving, f"{excluded} of {moving} moving (frame, person) pairs excluded from frame 20"
    assert furniture >= 30 and furniture_excluded <= 0.2 * furniture, (furniture_excluded, furniture)
