"""Ultralytics YOLO-seg with its built-in multi-object tracker (persistent ids).

Optional dependency: ``pip install ultralytics`` (it pulls torchvision; install it next to a
matching torch build). The model path is the user's (``--seg-model yolo11n-seg.pt``, or an
ONNX / other export Ultralytics can load); it is never downloaded: a missing file is an error.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from gassidy_core.errors import SegmentationError
from gassidy_core.segmentation.base import Instance, Segmenter

log = logging.getLogger("gassidy.segmentation")

ULTRALYTICS_HINT = "pip install ultralytics"


def _load_yolo_class():
    try:
        from ultralytics import YOLO  # type: ignore
    except ImportError as exc:
        raise SegmentationError(
            f"*.pt / *.onnx segmentation models need the ultralytics package, which is not "
            f"installed ({exc}); install it with: {ULTRALYTICS_HINT} (or use a *.tflite "
            "export with: pip install ai-edge-litert)"
        ) from exc
    return YOLO


def _to_numpy(x) -> np.ndarray:
    """A torch tensor (any device) or array-like as a numpy array."""
    if hasattr(x, "detach"):
        x = x.detach()
    if hasattr(x, "cpu"):
        x = x.cpu()
    if hasattr(x, "numpy"):
        return x.numpy()
    return np.asarray(x)


class UltralyticsYoloSegmenter(Segmenter):
    """``model.track(frame, persist=True)`` per frame; ids come from the tracker
    (``results[0].boxes.id``), masks from ``results[0].masks.data`` (``retina_masks=True``:
    at the frame's size), classes from ``.boxes.cls`` and ``.names``.

    ``classes``: class names to keep (default all). ``tracker``: "bytetrack.yaml" or
    "botsort.yaml". ``device``: e.g. "cpu", "cuda:0" (default: Ultralytics' choice).
    Detections the tracker has not confirmed yet carry no id and are left out.
    """

    def __init__(
        self,
        model_path: str | os.PathLike,
        classes: list[str] | None = None,
        conf: float = 0.25,
        iou: float = 0.45,
        tracker: str = "bytetrack.yaml",
        device: str | None = None,
        imgsz: int | None = None,
    ):
        self.model_path = Path(model_path)
        if not self.model_path.exists():
            raise SegmentationError(
                f"segmentation model {self.model_path} does not exist (models are never "
                "downloaded; give the path of a local *-seg.pt / *.onnx file)"
            )
        YOLO = _load_yolo_class()
        try:
            self.model = YOLO(str(self.model_path), task="segment")
        except Exception as exc:  # ultralytics raises many kinds on a bad file
            raise SegmentationError(f"{self.model_path}: cannot load as a YOLO model ({exc})") from exc
        names = self.model.names
        self.names: dict[int, str] = dict(names) if isinstance(names, dict) else dict(enumerate(names))
        self.class_ids: list[int] | None = None
        if classes:
            lookup = {v: k for k, v in self.names.items()}
            unknown = [c for c in classes if c not in lookup]
            if unknown:
                raise SegmentationError(
                    f"--classes: {', '.join(map(repr, unknown))} not among the classes of "
                    f"{self.model_path}: {', '.join(self.names.values())}"
                )
            self.class_ids = sorted(lookup[c] for c in classes)
        self.kwargs = dict(
            persist=True, conf=float(conf), iou=float(iou), tracker=tracker,
            retina_masks=True, verbose=False,
        )
        if self.class_ids is not None:
            self.kwargs["classes"] = self.class_ids
        if device is not None:
            self.kwargs["device"] = device
        if imgsz is not None:
            self.kwargs["imgsz"] = int(imgsz)

    def segment(self, frame) -> list[Instance]:
        H, W = frame.rgb.shape[:2]
        bgr = np.ascontiguousarray(frame.rgb[..., ::-1])  # ultralytics takes numpy images as BGR
        results = self.model.track(bgr, **self.kwargs)
        if not results:
            return []
        res = results[0]
        if res.masks is None or res.boxes is None or res.boxes.id is None:
            return []
        masks = _to_numpy(res.masks.data)
        ids = _to_numpy(res.boxes.id).astype(np.int64)
        cls = _to_numpy(res.boxes.cls).astype(np.int64)
        conf = _to_numpy(res.boxes.conf).astype(np.float64)
        names = res.names if getattr(res, "names", None) is not None else self.names
        out: list[Instance] = []
        for k in range(min(len(ids), len(masks))):
            m = masks[k]
            if m.shape != (H, W):  # retina_masks should make this the frame size already
                m = cv2.resize(m.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
            mask = m > 0.5
            if int(ids[k]) < 1 or not mask.any():
                continue
            out.append(Instance(
                id=int(ids[k]), class_name=str(names[int(cls[k])]), score=float(conf[k]), mask=mask
            ))
        return out
