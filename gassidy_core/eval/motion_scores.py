"""A run's dynamic-object decisions scored against moving / still labels made from the
ground truth (:mod:`gassidy_core.eval.motion_labels`): the figures metrics.json holds
under ``motion_labels`` and the bench reports for the real sequences.

Input: the run's decision records (decisions.jsonl lines, or the same dicts built in the
run: ``frame`` and ``objects``, each object with ``id``, ``class``, ``excluded`` and,
from cores that write it, ``state`` = "undecided" / "static" / "dynamic") and the labels
({frame: {id: MotionLabel}}). A (frame, object) pair is an object of a decision record;
it counts as *settled* from its id's third frame in view (the run's frames in which the
id appears), as :class:`gassidy_core.slam.metrics.ExclusionByClass` counts: the lifecycle
needs a frame or two to decide.

- ``moving_people``: (frame, person) pairs labelled moving, settled; the share excluded
  (``share_excluded``, the main figure; ``*_all`` over every frame in view);
- ``standing_people``: (frame, person) pairs labelled still; the share used, i.e. not
  excluded (``share_used``; ``*_settled`` from the third frame);
- ``furniture``: pairs of :data:`~gassidy_core.eval.motion_labels.FURNITURE_CLASSES`; the
  share excluded over every frame and settled; with ``state`` in the records also the
  share whose state is "dynamic" (``share_dynamic``, ``share_dynamic_settled``);
- ``ids``: per class the distinct ids, the most ids present in one frame, and their ratio
  (``ids_per_object``); ``ids_per_person`` is that ratio for class person (1.0 when every
  person kept one id; 3 ids for at most one person in view give 3.0);
- ``counts``: pairs, labelled pairs (moving / still), pairs without a label by reason
  ("no label for this id": the labels' masks do not have the id in that frame; "the
  masks' class differs": they give it another class; either means the labels were made
  from other masks than the run's, e.g. a mask cache made again since).

Shares are None when their pair count is 0.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

from gassidy_core.eval.motion_labels import FURNITURE_CLASSES, MotionLabel

__all__ = ["PERSON", "SETTLE_FRAMES", "score_motion_labels", "labels_per_frame", "motion_labels_summary"]

PERSON = "person"
SETTLE_FRAMES = 2   # frames in view before a pair counts as settled (its id's third frame on)


def _share(num: int, den: int) -> float | None:
    return num / den if den else None


def score_motion_labels(decisions: Iterable[Mapping[str, Any]],
                        labels: Mapping[int, Mapping[int, MotionLabel]], *,
                        furniture: Iterable[str] = FURNITURE_CLASSES) -> dict[str, Any]:
    """The ``motion_labels`` figures of one run (module docstring)."""
    furniture = frozenset(furniture)
    seen: dict[int, int] = {}
    has_state = False
    mp = {"pairs": 0, "excluded": 0, "pairs_all": 0, "excluded_all": 0}
    sp = {"pairs": 0, "used": 0, "pairs_settled": 0, "used_settled": 0}
    fu = {"pairs": 0, "excluded": 0, "pairs_settled": 0, "excluded_settled": 0, "dynamic": 0,
          "dynamic_settled": 0}
    counts = {"pairs": 0, "labelled": 0, "moving": 0, "still": 0, "unlabelled": 0, "furniture": 0}
    unlabelled_why: dict[str, int] = {}
    ids: dict[str, set[int]] = {}
    most: dict[str, int] = {}
    objects: dict[int, dict[str, Any]] = {}
    frames = 0
    for rec in decisions:
        frames += 1
        frame = int(rec["frame"])
        frame_labels = labels.get(frame, {})
        in_frame: dict[str, set[int]] = {}
        for o in rec.get("objects") or ():
            oid, name, excluded = int(o["id"]), str(o["class"]), bool(o["excluded"])
            state = o.get("state") or None    # "" or absent: a core without that field
            has_state |= state is not None
            k = seen.get(oid, 0)
            seen[oid] = k + 1
            settled = k >= SETTLE_FRAMES
            in_frame.setdefault(name, set()).add(oid)
            lab = frame_labels.get(oid)
            if lab is not None and lab.class_name != name:
                lab = None                    # other masks than the run's: this label is another object's
            counts["pairs"] += 1
            ob = objects.setdefault(oid, {"class": name, "frames": 0, "moving": 0, "still": 0, "unlabelled": 0,
                                          "excluded": 0, "excluded_while_moving": 0, "used_while_still": 0,
                                          "max_speed_mps": None})
            ob["frames"] += 1
            ob["excluded"] += int(excluded)
            if lab is not None and lab.speed_mps is not None:
                ob["max_speed_mps"] = max(ob["max_speed_mps"] or 0.0, lab.speed_mps)
            if lab is None or lab.moving is None:
                counts["unlabelled"] += 1
                ob["unlabelled"] += 1
                why = ("no label for this id" if oid not in frame_labels else "the masks' class differs") \
                    if lab is None else lab.why
                unlabelled_why[why] = unlabelled_why.get(why, 0) + 1
            else:
                counts["labelled"] += 1
                counts["moving" if lab.moving else "still"] += 1
                ob["moving" if lab.moving else "still"] += 1
                ob["excluded_while_moving"] += int(lab.moving and excluded)
                ob["used_while_still"] += int(not lab.moving and not excluded)
            if name in furniture:
                counts["furniture"] += 1
                fu["pairs"] += 1
                fu["excluded"] += int(excluded)
                fu["dynamic"] += int(state == "dynamic")
                if settled:
                    fu["pairs_settled"] += 1
                    fu["excluded_settled"] += int(excluded)
                    fu["dynamic_settled"] += int(state == "dynamic")
            elif name == PERSON and lab is not None and lab.moving is not None:
                if lab.moving:
                    mp["pairs_all"] += 1
                    mp["excluded_all"] += int(excluded)
                    if settled:
                        mp["pairs"] += 1
                        mp["excluded"] += int(excluded)
                else:
                    sp["pairs"] += 1
                    sp["used"] += int(not excluded)
                    if settled:
                        sp["pairs_settled"] += 1
                        sp["used_settled"] += int(not excluded)
        for name, present in in_frame.items():
            ids.setdefault(name, set()).update(present)
            most[name] = max(most.get(name, 0), len(present))
    furniture_out: dict[str, Any] = {
        "pairs": fu["pairs"], "excluded": fu["excluded"], "share_excluded": _share(fu["excluded"], fu["pairs"]),
        "pairs_settled": fu["pairs_settled"], "excluded_settled": fu["excluded_settled"],
        "share_excluded_settled": _share(fu["excluded_settled"], fu["pairs_settled"]),
    }
    if has_state:
        furniture_out.update({
            "dynamic": fu["dynamic"], "share_dynamic": _share(fu["dynamic"], fu["pairs"]),
            "dynamic_settled": fu["dynamic_settled"],
            "share_dynamic_settled": _share(fu["dynamic_settled"], fu["pairs_settled"]),
        })
    ids_out = {name: {"ids": len(v), "max_in_one_frame": most[name],
                      "ids_per_object": len(v) / most[name] if most[name] else None}
               for name, v in sorted(ids.items())}
    person = ids_out.get(PERSON)
    return {
        "frames": frames,
        "moving_people": {**mp, "share_excluded": _share(mp["excluded"], mp["pairs"]),
                          "share_excluded_all": _share(mp["excluded_all"], mp["pairs_all"])},
        "standing_people": {**sp, "share_used": _share(sp["used"], sp["pairs"]),
                            "share_used_settled": _share(sp["used_settled"], sp["pairs_settled"])},
        "furniture": furniture_out,
        "ids_per_person": None if person is None else person["ids_per_object"],
        "ids": ids_out,
        "counts": {**counts, "unlabelled_by_reason": dict(sorted(unlabelled_why.items()))},
        "has_state": has_state,
        "objects": {str(k): v for k, v in sorted(objects.items())},
    }


def labels_per_frame(labels: Mapping[int, Mapping[int, MotionLabel]]) -> list[dict[str, Any]]:
    """The labels as JSON-ready rows, one per frame: [{frame, objects: [{id, class,
    label ("moving" / "still" / null), why, speed_mps, pixels}]}] (metrics.json's
    ``per_frame``, to check a label by eye)."""
    rows = []
    for frame in sorted(labels):
        objs = [{"id": lab.id, "class": lab.class_name, "label": lab.state, "why": lab.why,
                 "speed_mps": None if lab.speed_mps is None else round(lab.speed_mps, 4), "pixels": lab.n_pixels}
                for _, lab in sorted(labels[frame].items())]
        rows.append({"frame": int(frame), "objects": objs})
    return rows


def motion_labels_summary(decisions: Iterable[Mapping[str, Any]],
                          labels: Mapping[int, Mapping[int, MotionLabel]],
                          options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What metrics.json holds under ``motion_labels``: the labelling options, the figures
    of :func:`score_motion_labels` and the labels themselves (``per_frame``)."""
    return {**dict(options or {}), **score_motion_labels(decisions, labels), "per_frame": labels_per_frame(labels)}
