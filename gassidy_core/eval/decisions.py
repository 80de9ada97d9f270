"""Precision / recall of the dynamic-object decisions against ground-truth motion labels.

Labels come as ``labels.json`` (written by the synthetic generator):
``{"<rgb stem>": {"present": [ids in view], "moving": [ids that moved since the previous
frame]}}``. A prediction is the set of object ids a frame *excluded* (judged dynamic or
still held dynamic by the lifecycle table).

Conventions (per frame):

- Only ids present in the frame are scored, on both sides: excluding an object that is
  out of view, or missing one that moved out of view, changes no pixel of that frame.
  ``labels.json`` lists moving ids whether or not they are in view, hence the restriction.
- TP = excluded and moving, FP = excluded and not moving, FN = moving and not excluded.
- precision = TP / (TP + FP), None when nothing was excluded (undefined, not 1 or 0);
  recall = TP / (TP + FN), None when nothing moved. So a frame with no prediction and no
  moving object has both None; a frame that excludes a static object while nothing moves
  has precision 0 and recall None.

Sequence level: micro-averaged, i.e. the same ratios of TP / FP / FN summed over frames
(frames with undefined ratios still contribute their counts), None when the sum in the
denominator is 0.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from gassidy_core.errors import DatasetError


@dataclass(frozen=True)
class FrameLabels:
    """Ground truth of one frame: object ids in view and object ids that moved."""

    present: frozenset[int]
    moving: frozenset[int]


@dataclass(frozen=True)
class FrameScore:
    frame: str                    # rgb stem (the labels.json key)
    true_positives: int
    false_positives: int
    false_negatives: int
    precision: float | None       # None: nothing excluded
    recall: float | None          # None: nothing moving in view


@dataclass(frozen=True)
class SequenceScore:
    frames: list[FrameScore]
    true_positives: int
    false_positives: int
    false_negatives: int
    precision: float | None       # micro-averaged; None: nothing excluded in any frame
    recall: float | None          # micro-averaged; None: nothing moved in any frame


def _ratio(num: int, den: int) -> float | None:
    return None if den == 0 else num / den


def _ids(values, where: str) -> frozenset[int]:
    if not isinstance(values, (list, tuple)) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                        for v in values):
        raise DatasetError(f"{where}: expected a list of integer object ids, got {values!r}")
    return frozenset(values)


def load_labels(path: str | Path) -> dict[str, FrameLabels]:
    """Read labels.json; DatasetError naming the file (and frame) when it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: labels file not found")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read labels JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: expected an object {{rgb stem: {{present, moving}}}}")
    labels: dict[str, FrameLabels] = {}
    for stem, entry in raw.items():
        if not isinstance(entry, dict) or not {"present", "moving"} <= set(entry):
            raise DatasetError(f"{path}: frame {stem!r} needs keys 'present' and 'moving', got {entry!r}")
        labels[stem] = FrameLabels(_ids(entry["present"], f"{path}: frame {stem!r} 'present'"),
                                   _ids(entry["moving"], f"{path}: frame {stem!r} 'moving'"))
    return labels


def score_frame(frame: str, excluded_ids: Iterable[int], labels: FrameLabels) -> FrameScore:
    """Precision / recall of one frame's excluded ids (conventions in the module docstring)."""
    predicted = frozenset(int(i) for i in excluded_ids) & labels.present
    moving = labels.moving & labels.present
    tp = len(predicted & moving)
    fp = len(predicted - moving)
    fn = len(moving - predicted)
    return FrameScore(frame, tp, fp, fn, _ratio(tp, tp + fp), _ratio(tp, tp + fn))


def score_sequence(excluded_per_frame: Mapping[str, Iterable[int]],
                   labels: Mapping[str, FrameLabels]) -> SequenceScore:
    """Score every frame that has a prediction (frames not processed, e.g. skipped by a
    stride, are left out) and micro-average. A predicted frame without labels is an error."""
    frames: list[FrameScore] = []
    for stem, excluded in excluded_per_frame.items():
        if stem not in labels:
            raise DatasetError(f"frame {stem!r} has a decision but no ground-truth label "
                               f"(labels cover {len(labels)} frames)")
        frames.append(score_frame(stem, excluded, labels[stem]))
    tp = sum(f.true_positives for f in frames)
    fp = sum(f.false_positives for f in frames)
    fn = sum(f.false_negatives for f in frames)
    return SequenceScore(frames, tp, fp, fn, _ratio(tp, tp + fp), _ratio(tp, tp + fn))
