"""YOLO-seg (v8/v11 head layout) TFLite exports run through Google's LiteRT runtime.

Optional dependency: ``pip install ai-edge-litert``. The raw instances carry no persistent
ids (ids are 1..N per frame); wrap in ``TrackingSegmenter`` (the factory does).

Decoding: output "detections" [1, 4 + nc + nm, N] (or [1, N, 4 + nc + nm]) holds per anchor
cx, cy, w, h (fractions of the input size; pixel units are detected and handled), nc class
scores (already sigmoid) and nm mask coefficients; output "prototypes" [1, Hp, Wp, nm]
(or [1, nm, Hp, Wp]). Each int8/uint8 tensor is dequantised with its own scale/zero point.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from gassidy_core.errors import SegmentationError
from gassidy_core.segmentation.base import Instance, Segmenter
from gassidy_core.segmentation.coco import COCO_CLASSES, class_indices

log = logging.getLogger("gassidy.segmentation")

LITERT_HINT = "pip install ai-edge-litert"


def _load_interpreter_class():
    try:
        from ai_edge_litert.interpreter import Interpreter  # type: ignore
    except ImportError as exc:
        raise SegmentationError(
            f"TFLite segmentation models need the LiteRT runtime, which is not installed "
            f"({exc}); install it with: {LITERT_HINT}"
        ) from exc
    return Interpreter


def letterbox_params(h: int, w: int, in_h: int, in_w: int) -> tuple[float, int, int, int, int]:
    """Ultralytics-style letterbox: (scale, new_w, new_h, left, top)."""
    r = min(in_h / h, in_w / w)
    new_w, new_h = int(round(w * r)), int(round(h * r))
    dw, dh = (in_w - new_w) / 2.0, (in_h - new_h) / 2.0
    left, top = int(round(dw - 0.1)), int(round(dh - 0.1))
    return r, new_w, new_h, left, top


def letterbox(rgb: np.ndarray, in_h: int, in_w: int, fill: int = 114):
    h, w = rgb.shape[:2]
    r, new_w, new_h, left, top = letterbox_params(h, w, in_h, in_w)
    out = np.full((in_h, in_w, 3), fill, dtype=np.uint8)
    resized = rgb if (new_w, new_h) == (w, h) else cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    out[top:top + new_h, left:left + new_w] = resized
    return out, (r, new_w, new_h, left, top)


def nms_classwise(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou: float) -> np.ndarray:
    """Greedy NMS per class (boxes xyxy [N, 4]); returns kept indices by descending score."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    # Shift each class into its own region so one pass never suppresses across classes.
    offset = classes.astype(np.float64)[:, None] * (float(np.abs(boxes).max()) + 1.0) * 2.0
    b = boxes.astype(np.float64) + offset
    x1, y1, x2, y2 = b.T
    area = np.maximum(x2 - x1, 0) * np.maximum(y2 - y1, 0)
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        iw = np.maximum(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0)
        ih = np.maximum(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0)
        inter = iw * ih
        ov = inter / np.maximum(area[i] + area[rest] - inter, 1e-12)
        order = rest[ov <= iou]
    return np.asarray(keep, dtype=np.int64)


def _dequant(arr: np.ndarray, detail: dict) -> np.ndarray:
    scale, zero = detail.get("quantization", (0.0, 0))
    if arr.dtype in (np.int8, np.uint8, np.int16, np.int32) and scale:
        return (arr.astype(np.float32) - np.float32(zero)) * np.float32(scale)
    return arr.astype(np.float32, copy=False)


class LiteRTYoloSegmenter(Segmenter):
    """Runs a YOLO-seg ``.tflite`` model on CPU with LiteRT.

    ``classes``: class names to keep (default: all). ``conf``: confidence threshold.
    ``iou``: class-wise NMS IoU. ``threads``: interpreter threads. ``class_names``: the
    model's class list (default COCO-80). ``max_det``: most instances per frame.
    ``box_margin_steps``: for quantised outputs, the mask crop box is widened by this many
    quantisation steps of the box values (their rounding error; 0 = crop to the box as is).
    """

    def __init__(
        self,
        model_path: str | os.PathLike,
        classes: list[str] | None = None,
        conf: float = 0.25,
        iou: float = 0.45,
        threads: int = 2,
        class_names: tuple[str, ...] | list[str] = COCO_CLASSES,
        max_det: int = 100,
        mask_threshold: float = 0.5,
        box_margin_steps: float = 0.5,
    ):
        self.model_path = Path(model_path)
        if not self.model_path.is_file():
            raise SegmentationError(f"segmentation model {self.model_path} does not exist")
        if not 0.0 <= conf <= 1.0:
            raise SegmentationError(f"confidence threshold must be in [0, 1], got {conf}")
        if not 0.0 < iou <= 1.0:
            raise SegmentationError(f"NMS IoU must be in (0, 1], got {iou}")
        self.conf, self.iou, self.max_det = float(conf), float(iou), int(max_det)
        self.mask_threshold = float(mask_threshold)
        self.class_names = tuple(class_names)
        try:
            self.keep_classes = None if not classes else np.array(class_indices(classes, self.class_names))
        except ValueError as exc:
            raise SegmentationError(f"--classes: {exc}") from exc
        Interpreter = _load_interpreter_class()
        try:
            self.interp = Interpreter(model_path=str(self.model_path), num_threads=int(threads))
            self.interp.allocate_tensors()
        except (ValueError, RuntimeError) as exc:
            raise SegmentationError(f"{self.model_path}: cannot load as a TFLite model ({exc})") from exc
        ins = self.interp.get_input_details()
        outs = self.interp.get_output_details()
        if len(ins) != 1 or len(ins[0]["shape"]) != 4 or ins[0]["shape"][-1] != 3:
            raise SegmentationError(
                f"{self.model_path}: expected one NHWC RGB image input, got "
                f"{[list(d['shape']) for d in ins]}"
            )
        self.input = ins[0]
        self.in_h, self.in_w = int(self.input["shape"][1]), int(self.input["shape"][2])
        det = [d for d in outs if len(d["shape"]) == 3]
        proto = [d for d in outs if len(d["shape"]) == 4]
        if len(det) != 1 or len(proto) != 1:
            raise SegmentationError(
                f"{self.model_path}: not a YOLO-seg export (expected a [1, C, N] detection output "
                f"and a 4-D prototype output, got {[list(d['shape']) for d in outs]})"
            )
        self.det, self.proto = det[0], proto[0]
        ps = list(self.proto["shape"])
        # Prototype layout: channels last [1, Hp, Wp, nm] unless the channel axis is smaller.
        self.proto_channels_last = ps[3] <= ps[1]
        self.nm = ps[3] if self.proto_channels_last else ps[1]
        nc = len(self.class_names)
        c = 4 + nc + self.nm
        ds = list(self.det["shape"])
        if ds[1] == c:
            self.det_transposed = False
        elif ds[2] == c:
            self.det_transposed = True
        else:
            raise SegmentationError(
                f"{self.model_path}: detection output {ds} does not hold 4 box values + {nc} "
                f"class scores + {self.nm} mask coefficients per anchor"
            )
        self.input_dtype = self.input["dtype"]
        # Quantised box values are coarse (one step of the output scale); widen the mask
        # crop by half a step (default) so a box edge rounded inwards does not cut the object.
        det_scale = float(self.det.get("quantization", (0.0, 0))[0] or 0.0)
        self.box_step = det_scale * float(box_margin_steps) if self.det["dtype"] in (np.int8, np.uint8, np.int16) else 0.0

    # -- pre/post ---------------------------------------------------------------------
    def _prepare(self, rgb: np.ndarray):
        img, lb = letterbox(rgb, self.in_h, self.in_w)
        dtype = self.input_dtype
        scale, zero = self.input.get("quantization", (0.0, 0))
        if dtype in (np.int8, np.uint8):
            if scale and abs(scale * 255.0 - 1.0) < 1e-4:  # value = pixel + zero point
                q = img.astype(np.int16) + int(zero)
            elif scale:
                q = np.round(img.astype(np.float32) / 255.0 / scale + zero)
            else:
                q = img.astype(np.float32)
            info = np.iinfo(dtype)
            x = np.clip(q, info.min, info.max).astype(dtype)
        else:
            x = (img.astype(np.float32) / 255.0).astype(dtype)
        return x[None], lb

    def raw(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dequantised (detections [N, 4+nc+nm], prototypes [Hp, Wp, nm]) and letterbox info."""
        x, lb = self._prepare(rgb)
        self.interp.set_tensor(self.input["index"], x)
        self.interp.invoke()
        det = _dequant(self.interp.get_tensor(self.det["index"])[0], self.det)
        det = det if self.det_transposed else det.T
        proto = _dequant(self.interp.get_tensor(self.proto["index"])[0], self.proto)
        if not self.proto_channels_last:
            proto = np.transpose(proto, (1, 2, 0))
        return det, proto, lb

    def segment(self, frame) -> list[Instance]:
        rgb = frame.rgb
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise SegmentationError(
                f"frame {frame.stem}: expected a uint8 RGB image [H, W, 3], got {rgb.dtype} {rgb.shape}"
            )
        H, W = rgb.shape[:2]
        det, proto, (r, new_w, new_h, left, top) = self.raw(rgb)
        nc = len(self.class_names)
        scores_all = det[:, 4:4 + nc]
        if self.keep_classes is not None:
            sub = scores_all[:, self.keep_classes]
            cls = self.keep_classes[np.argmax(sub, axis=1)]
            score = sub.max(axis=1)
        else:
            cls = np.argmax(scores_all, axis=1)
            score = scores_all[np.arange(len(det)), cls]
        sel = np.nonzero(score > self.conf)[0]
        if sel.size == 0:
            return []
        boxes = det[sel, :4].astype(np.float64)
        # Box units: fractions of the input size (this format) or pixels (some exports).
        unit = np.ones(4)
        if float(np.abs(det[:, :4]).max()) <= 2.0:
            unit = np.array([self.in_w, self.in_h, self.in_w, self.in_h], dtype=np.float64)
        boxes = boxes * unit
        cx, cy, bw, bh = boxes.T
        xyxy = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1)
        keep = nms_classwise(xyxy, score[sel], cls[sel], self.iou)[: self.max_det]
        sel, xyxy = sel[keep], xyxy[keep]
        coeffs = det[sel, 4 + nc:4 + nc + self.nm]
        hp, wp = proto.shape[:2]
        logits = coeffs @ proto.reshape(-1, self.nm).T  # [K, Hp*Wp]
        prob = (1.0 / (1.0 + np.exp(-logits))).reshape(-1, hp, wp).astype(np.float32)
        # Content area of the letterboxed input, in prototype pixels.
        sx, sy = wp / self.in_w, hp / self.in_h
        x0, y0 = left * sx, top * sy
        x1, y1 = (left + new_w) * sx, (top + new_h) * sy
        # Affine map frame pixel centres -> prototype pixel coordinates (un-letterbox).
        ax, ay = (x1 - x0) / W, (y1 - y0) / H
        M = np.array([[ax, 0.0, x0 + 0.5 * ax - 0.5], [0.0, ay, y0 + 0.5 * ay - 0.5]])
        # Crop boxes in frame pixels (widened by one quantisation step, see __init__).
        margin = self.box_step * unit * np.array([-1.0, -1.0, 1.0, 1.0])
        fb = (xyxy + margin - np.array([left, top, left, top])) / r
        fb[:, [0, 2]] = np.clip(fb[:, [0, 2]], 0, W)
        fb[:, [1, 3]] = np.clip(fb[:, [1, 3]], 0, H)
        out: list[Instance] = []
        for k in range(len(sel)):
            bx0, by0, bx1, by1 = fb[k]
            c0, r0 = int(np.floor(bx0)), int(np.floor(by0))
            c1, r1 = int(np.ceil(bx1)), int(np.ceil(by1))
            if c1 <= c0 or r1 <= r0:
                continue
            # Sample the prototype-resolution mask only inside the box (crop), at frame size.
            Mk = M.copy()
            Mk[:, 2] += M[:, :2] @ np.array([c0, r0])
            patch = cv2.warpAffine(
                prob[k], Mk, (c1 - c0, r1 - r0),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE,
            )
            mask = np.zeros((H, W), dtype=bool)
            mask[r0:r1, c0:c1] = patch > self.mask_threshold
            if not mask.any():
                continue
            out.append(Instance(
                id=len(out) + 1,
                class_name=self.class_names[int(cls[sel[k]])],
                score=float(score[sel[k]]),
                mask=mask,
            ))
        return out

    def close(self) -> None:
        self.interp = None
