"""The mask folder format, shared by every segmentation source and by users' own tools.

Layout::

    masks/<rgb file stem>.png   16-bit (8-bit accepted) single-channel PNG; pixel value =
                                persistent instance id, 0 = no object
    masks/instances.json        {"<id>": "<class name>", ...}, e.g. {"1": "person"}

A frame without a mask file has no objects.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import cv2
import numpy as np

from gassidy_core.errors import SegmentationError
from gassidy_core.segmentation.base import Instance, Segmenter

log = logging.getLogger("gassidy.segmentation")

INSTANCES_FILE = "instances.json"
MAX_ID = 65535
_EXPECTED = (
    "expected <mask dir>/<rgb stem>.png (16-bit or 8-bit single-channel PNG, pixel value = "
    "instance id, 0 = none) and <mask dir>/instances.json mapping id -> class name, "
    'e.g. {"1": "person"}'
)


def read_instances_json(path: Path) -> dict[int, str]:
    """Parse an ``instances.json``; every failure names the file."""
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise SegmentationError(f"{path}: cannot read ({exc})") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SegmentationError(f"{path}: not valid JSON ({exc}); {_EXPECTED}") from exc
    if not isinstance(raw, dict):
        raise SegmentationError(
            f"{path}: expected a JSON object mapping id -> class name, got {type(raw).__name__}"
        )
    out: dict[int, str] = {}
    for key, value in raw.items():
        try:
            ident = int(key)
        except (TypeError, ValueError):
            ident = -1
        if not 1 <= ident <= MAX_ID:
            raise SegmentationError(
                f"{path}: key {key!r} is not an instance id (an integer 1..{MAX_ID})"
            )
        if not isinstance(value, str) or not value:
            raise SegmentationError(
                f"{path}: class name of id {key} must be a non-empty string, got {value!r}"
            )
        out[ident] = value
    return out


def read_label_png(path: Path) -> np.ndarray:
    """A mask PNG as an integer label image [H, W]; failures name the file."""
    path = Path(path)
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise SegmentationError(f"{path}: cannot read the mask PNG (missing, empty or corrupt)")
    if data.ndim == 3:
        if data.shape[2] == 4:
            data = data[..., :3]
        if data.shape[2] > 1 and not all(
            np.array_equal(data[..., 0], data[..., c]) for c in range(1, data.shape[2])
        ):
            raise SegmentationError(
                f"{path}: mask has {data.shape[2]} different colour channels; expected a "
                "single-channel PNG whose pixel value is the instance id (0 = none)"
            )
        data = data[..., 0]
    if data.dtype not in (np.uint8, np.uint16):
        raise SegmentationError(f"{path}: mask PNG must be 8- or 16-bit, got {data.dtype}")
    return data


class MaskFolderSegmenter(Segmenter):
    """Reads instances from a mask folder (see module docstring); every score is 1.0.

    ``resize_to_frame``: when the frame was resampled (processing resolution), resize the
    masks with nearest-neighbour instead of rejecting the size mismatch (default: reject).
    Only a mask with the frame's aspect ratio is resized: one of another shape belongs to
    other images, and stretching it would put the objects in the wrong place.
    """

    def __init__(self, mask_dir: str | os.PathLike, resize_to_frame: bool = False):
        self.mask_dir = Path(mask_dir)
        self.resize_to_frame = resize_to_frame
        if not self.mask_dir.is_dir():
            raise SegmentationError(f"mask folder {self.mask_dir} does not exist; {_EXPECTED}")
        pngs = sorted(self.mask_dir.glob("*.png"))
        json_path = self.mask_dir / INSTANCES_FILE
        if not pngs:
            log.warning(
                "mask folder %s holds no mask PNG: no frame will have objects", self.mask_dir
            )
        if json_path.is_file():
            self.classes = read_instances_json(json_path)
        elif pngs:
            raise SegmentationError(
                f"mask folder {self.mask_dir} has {len(pngs)} mask PNG(s) but no "
                f"{INSTANCES_FILE}; {_EXPECTED}"
            )
        else:
            self.classes = {}

    def mask_path(self, stem: str) -> Path:
        return self.mask_dir / f"{stem}.png"

    def segment(self, frame) -> list[Instance]:
        path = self.mask_path(frame.stem)
        if not path.is_file():
            return []
        labels = read_label_png(path)
        if frame.undistort_labels is not None:
            # masks of the raw images, frames undistorted: move the masks with the pixels
            labels = frame.undistort_labels(labels)
        h, w = frame.rgb.shape[:2]
        if labels.shape != (h, w):
            if not self.resize_to_frame:
                raise SegmentationError(
                    f"{path}: mask is {labels.shape[1]}x{labels.shape[0]} (WxH) but frame "
                    f"{frame.stem} is {w}x{h}"
                )
            mh, mw = labels.shape
            # The processing size is the source size scaled with rounding, so a mask of the
            # source images maps onto the frame to within a pixel in one direction.
            if abs(mh * w / mw - h) > 1.0 and abs(mw * h / mh - w) > 1.0:
                raise SegmentationError(
                    f"{path}: mask is {mw}x{mh} (WxH), not the aspect ratio of frame "
                    f"{frame.stem} ({w}x{h} after resizing); masks must match the rgb images"
                )
            labels = cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)
        ids = np.unique(labels)
        ids = ids[ids != 0]
        missing = [int(i) for i in ids if int(i) not in self.classes]
        if missing:
            raise SegmentationError(
                f"{path}: instance id(s) {', '.join(map(str, missing))} not listed in "
                f"{self.mask_dir / INSTANCES_FILE}"
            )
        return [
            Instance(id=int(i), class_name=self.classes[int(i)], score=1.0, mask=labels == i)
            for i in ids
        ]


class MaskFolderWriter:
    """Writes instances into a mask folder. ``instances.json`` is rewritten (atomically)
    whenever a new id appears, so the folder is consistent even after an interrupted run.

    Overlapping masks: the higher-scoring instance wins the pixel. An id keeps the class it
    was first written with (a later different class is logged and ignored).
    Use as a context manager or call ``close()``.
    """

    def __init__(self, mask_dir: str | os.PathLike):
        self.mask_dir = Path(mask_dir)
        try:
            self.mask_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SegmentationError(f"cannot create mask folder {self.mask_dir}: {exc}") from exc
        self.classes: dict[int, str] = {}
        self._dirty = True
        self.frames_written = 0

    def write(self, stem: str, instances: list[Instance], shape: tuple[int, int] | None = None) -> Path | None:
        """Write ``masks/<stem>.png``. ``shape`` (H, W) is needed when ``instances`` is
        empty (an all-zero mask is written); without it nothing is written for such a frame.
        Returns the written path, or None."""
        if shape is None and instances:
            shape = instances[0].mask.shape[:2]
        if shape is None:
            return None
        labels = np.zeros(tuple(shape), dtype=np.uint16)
        for inst in sorted(instances, key=lambda i: i.score):
            if not 1 <= int(inst.id) <= MAX_ID:
                raise SegmentationError(
                    f"frame {stem}: instance id {inst.id} cannot be stored (allowed 1..{MAX_ID})"
                )
            if inst.mask.shape[:2] != tuple(shape):
                raise SegmentationError(
                    f"frame {stem}: mask of instance {inst.id} is {inst.mask.shape[:2]}, "
                    f"expected {tuple(shape)}"
                )
            labels[inst.mask.astype(bool)] = int(inst.id)
            known = self.classes.get(int(inst.id))
            if known is None:
                self.classes[int(inst.id)] = inst.class_name
                self._dirty = True
            elif known != inst.class_name:
                log.warning(
                    "frame %s: instance %d labelled %r, keeping its first class %r",
                    stem, inst.id, inst.class_name, known,
                )
        path = self.mask_dir / f"{stem}.png"
        if not cv2.imwrite(str(path), labels):
            raise SegmentationError(f"{path}: cannot write the mask PNG")
        self.frames_written += 1
        if self._dirty:
            self.flush()
        return path

    def flush(self) -> None:
        """Write ``instances.json``."""
        path = self.mask_dir / INSTANCES_FILE
        tmp = path.with_suffix(".json.tmp")
        text = json.dumps({str(k): v for k, v in sorted(self.classes.items())}, indent=1)
        try:
            tmp.write_text(text + "\n", encoding="utf-8")
            os.replace(tmp, path)
        except OSError as exc:
            raise SegmentationError(f"{path}: cannot write ({exc})") from exc
        self._dirty = False

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> "MaskFolderWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
