"""Ground-truth instances of the built-in synthetic scene.

Synthetic frames generated in memory (``generate_sequence`` / ``SyntheticGenerator``)
carry the exact instances in ``frame.extras["instances"]``; this source hands them on.
A frame read back from disk has no such entry: use the written mask folder instead
(``MaskFolderSegmenter(<sequence>/masks)``), which holds the same instances.
"""
from __future__ import annotations

import logging

import cv2
import numpy as np

from gassidy_core.segmentation.base import Instance, Segmenter

log = logging.getLogger("gassidy.segmentation")

EXTRAS_KEY = "instances"


class GroundTruthSegmenter(Segmenter):
    """Returns ``frame.extras["instances"]`` (exact ids, classes, masks; score 1.0).

    Frames without that entry give ``[]``; the first such frame is logged (once per
    segmenter) as carrying no ground-truth masks. Masks of another size than the frame
    (a frame resampled after generation) are resized nearest-neighbour; instances that
    vanish in the resize are dropped. ``classes``: class names to keep (default all).
    """

    def __init__(self, classes: list[str] | None = None) -> None:
        self.classes = set(classes) if classes else None
        self._warned = False

    def segment(self, frame) -> list[Instance]:
        extras = getattr(frame, "extras", None) or {}
        instances = extras.get(EXTRAS_KEY)
        if instances is None:
            if not self._warned:
                self._warned = True
                log.warning(
                    "frame %s carries no ground-truth masks (frame.extras[%r] is absent: only "
                    "synthetic frames generated in memory have them); it gets no instances. "
                    "For a written synthetic sequence use its masks/ folder instead",
                    getattr(frame, "stem", "?"), EXTRAS_KEY,
                )
            return []
        h, w = frame.rgb.shape[:2]
        out = []
        for inst in instances:
            if self.classes is not None and inst.class_name not in self.classes:
                continue
            mask = np.asarray(inst.mask, dtype=bool)
            if mask.shape != (h, w):
                mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
                if not mask.any():
                    continue
            out.append(Instance(int(inst.id), inst.class_name, float(inst.score), mask))
        return out
