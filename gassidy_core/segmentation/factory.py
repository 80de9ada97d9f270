"""Pick a segmentation source from the user's options."""
from __future__ import annotations

from pathlib import Path

from gassidy_core.errors import SegmentationError
from gassidy_core.segmentation.base import Segmenter

GROUND_TRUTH_NAMES = ("ground_truth", "gt")


def parse_classes(classes) -> list[str] | None:
    """"person,chair" or ["person", "chair"] -> ["person", "chair"]; empty/None -> None."""
    if classes is None:
        return None
    if isinstance(classes, str):
        classes = classes.split(",")
    names = [str(c).strip() for c in classes if str(c).strip()]
    return names or None


def make_segmenter(
    seg_model: str | None = None,
    masks_dir: str | None = None,
    *,
    classes=None,
    conf: float = 0.25,
    iou: float = 0.45,
    threads: int = 2,
    assoc_iou: float | None = None,
    max_age: int | None = None,
    tracker: str = "bytetrack.yaml",
    device: str | None = None,
    resize_masks: bool = False,
) -> Segmenter | None:
    """The segmenter for ``--seg-model`` / ``--masks`` (None when neither is given).

    ``*.tflite`` -> LiteRT YOLO-seg wrapped in IoU+class association (``assoc_iou``,
    ``max_age``; None: the association's defaults, see ``association_options``);
    ``*.pt`` / ``*.onnx`` -> Ultralytics YOLO-seg with its tracker; a folder
    (``masks_dir``, or a folder given as ``seg_model``) -> the mask folder reader;
    ``"ground_truth"`` / ``"gt"`` -> the synthetic scene's exact instances (a folder of that
    name is then given as ``./gt``).
    ``classes``: names to keep ("person,chair" or a list); ``conf``/``iou``: detection
    confidence and NMS IoU; ``threads``: LiteRT threads.
    """
    if seg_model and masks_dir:
        raise SegmentationError(
            f"give either a segmentation model ({seg_model}) or a mask folder ({masks_dir}), not both"
        )
    if not seg_model and not masks_dir:
        return None
    if seg_model and str(seg_model).strip().lower() in GROUND_TRUTH_NAMES:
        from gassidy_core.segmentation.ground_truth import GroundTruthSegmenter

        return GroundTruthSegmenter(classes=parse_classes(classes))
    names = parse_classes(classes)
    if masks_dir or Path(seg_model).is_dir():
        from gassidy_core.segmentation.mask_folder import MaskFolderSegmenter

        return MaskFolderSegmenter(masks_dir or seg_model, resize_to_frame=resize_masks)
    path = Path(seg_model)
    suffix = path.suffix.lower()
    if suffix == ".tflite":
        from gassidy_core.segmentation.association import TrackingSegmenter
        from gassidy_core.segmentation.litert_yolo import LiteRTYoloSegmenter

        inner = LiteRTYoloSegmenter(path, classes=names, conf=conf, iou=iou, threads=threads)
        return TrackingSegmenter(inner, **_association_kwargs(assoc_iou, max_age))
    if suffix in (".pt", ".onnx"):
        from gassidy_core.segmentation.ultralytics_yolo import UltralyticsYoloSegmenter

        return UltralyticsYoloSegmenter(
            path, classes=names, conf=conf, iou=iou, tracker=tracker, device=device
        )
    raise SegmentationError(
        f"segmentation model {path}: unknown kind {suffix or '(no extension)'!r}; expected a "
        "*.tflite (LiteRT), *.pt / *.onnx (Ultralytics) file or a mask folder"
    )


def _association_kwargs(assoc_iou: float | None, max_age: int | None) -> dict:
    kw: dict = {}
    if assoc_iou is not None:
        kw["iou_threshold"] = float(assoc_iou)
    if max_age is not None:
        kw["max_age"] = int(max_age)
    return kw


def association_options(seg_model: str | None, *, assoc_iou: float | None = None,
                        max_age: int | None = None, **_ignored) -> dict | None:
    """What decides the persistent ids of the segmenter ``make_segmenter`` builds for
    ``seg_model`` with these options: the association's version and parameters
    (``MaskAssociator.options()``) for a model wrapped in it (``*.tflite``), None for the
    others (a model with its own tracker, a mask folder, ground truth). The mask cache
    records it, so masks made by another association are made again."""
    if not seg_model or Path(str(seg_model)).suffix.lower() != ".tflite":
        return None
    from gassidy_core.segmentation.association import MaskAssociator

    return MaskAssociator(**_association_kwargs(assoc_iou, max_age)).options()
