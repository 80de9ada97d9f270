"""Segment a sequence's raw rgb images once, into a mask folder: the frame loop shared by
``gassidy segment`` and the ahead-of-SLAM pass of the default segmenter (mask_cache.py).

It reads the images as they are on disk (no undistortion, no resize), so the masks have
the images' own size and coordinates, which is what a mask folder holds (mask_folder.py).
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.data.frame import Frame
from gassidy_core.errors import DatasetError
from gassidy_core.segmentation.base import Segmenter
from gassidy_core.segmentation.mask_folder import MaskFolderWriter

log = logging.getLogger("gassidy.segmentation")

__all__ = ["RGB_LAYOUT", "list_rgb_images", "load_raw_frame", "segment_images", "SegmentStats"]

RGB_LAYOUT = (
    "expected DIR/rgb.txt (TUM: '<timestamp> <relative image path>' per line, '#' comments) "
    "or a folder DIR/rgb/ of PNG images"
)

#: (timestamp or None, image path) of one rgb image.
RgbItem = tuple[float | None, Path]
#: on_frame(frames done, frames in all, instances so far), after each frame.
FrameCallback = Callable[[int, int, int], None]


def list_rgb_images(root: Path) -> list[RgbItem]:
    """(timestamp or None, path) of the sequence's rgb images, in order: rgb.txt when
    there is one, else the PNGs of DIR/rgb/ by name."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"sequence folder {root} does not exist; {RGB_LAYOUT}")
    index = root / "rgb.txt"
    items: list[RgbItem] = []
    if index.is_file():
        for lineno, line in enumerate(index.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) < 2:
                raise DatasetError(f"{index}:{lineno}: expected '<timestamp> <image path>', got {line!r}")
            try:
                ts = float(parts[0])
            except ValueError:
                raise DatasetError(f"{index}:{lineno}: timestamp {parts[0]!r} is not a number") from None
            items.append((ts, root / parts[1]))
        if not items:
            raise DatasetError(f"{index} lists no images; {RGB_LAYOUT}")
        return items
    folder = root / "rgb"
    pngs = sorted(folder.glob("*.png")) if folder.is_dir() else []
    if not pngs:
        raise DatasetError(f"{root}: no rgb.txt and no PNG images in {folder}; {RGB_LAYOUT}")
    for p in pngs:
        try:
            stamp: float | None = float(p.stem)
        except ValueError:
            stamp = None
        items.append((stamp, p))
    return items


def load_raw_frame(index: int, ts: float | None, path: Path) -> Frame:
    """One rgb image as a Frame for a segmenter (which uses only rgb and the file stem;
    depth is empty and the camera a placeholder)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{path}: cannot read the rgb image (missing, empty or corrupt)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    intr = Intrinsics(fx=float(max(w, h)), fy=float(max(w, h)), cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
    return Frame(index=index, timestamp=float(ts if ts is not None else index), rgb=rgb,
                 depth_m=np.zeros((h, w), dtype=np.float32), intrinsics=intr, rgb_path=Path(path))


@dataclass
class SegmentStats:
    """What one pass wrote: frames, instances, per-frame segmentation seconds, classes by id."""

    n_frames: int = 0
    n_instances: int = 0
    seconds: list[float] = field(default_factory=list)
    classes: dict[int, str] = field(default_factory=dict)


def segment_images(segmenter: Segmenter, items: Sequence[RgbItem] | Iterable[RgbItem], out: Path, *,
                   on_frame: FrameCallback | None = None, skip_unreadable: bool = False) -> SegmentStats:
    """Run ``segmenter`` over ``items`` in order (its persistent ids follow that order) and
    write ``out/<stem>.png`` + ``out/instances.json`` (an id's class: the last one the
    segmenter gave it; the association's is its track's majority class). The segmenter
    is not closed here: its owner does that. Errors of the segmenter propagate, and so
    do unreadable images unless ``skip_unreadable`` (then the image gets no mask, one
    warning each: the run that reads the frame reports it in its own place). What was written before an error
    stays (callers that need all-or-nothing write into a temporary folder)."""
    items = list(items)
    stats = SegmentStats()
    with MaskFolderWriter(out) as writer:
        for i, (ts, path) in enumerate(items):
            try:
                frame = load_raw_frame(i, ts, path)
            except DatasetError as exc:
                if not skip_unreadable:
                    raise
                log.warning("%s; no mask for it", exc)
                continue
            t0 = time.perf_counter()
            instances = segmenter.segment(frame)
            stats.seconds.append(time.perf_counter() - t0)
            stats.n_instances += len(instances)
            # An id's class may change with what its segmenter learns (the association
            # reports its track's majority class): the folder keeps the latest.
            for inst in instances:
                if int(inst.id) in writer.classes:
                    writer.classes[int(inst.id)] = inst.class_name
            writer.write(frame.stem, instances, shape=frame.rgb.shape[:2])
            stats.n_frames += 1
            if on_frame is not None:
                on_frame(i + 1, len(items), stats.n_instances)
    stats.classes = dict(writer.classes)
    return stats
