"""The 80 COCO class names in the order YOLO models (Ultralytics) number them."""
from __future__ import annotations

COCO_CLASSES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat",
    "dog", "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack",
    "umbrella", "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball",
    "kite", "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket",
    "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair",
    "couch", "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse",
    "remote", "keyboard", "cell phone", "microwave", "oven", "toaster", "sink",
    "refrigerator", "book", "clock", "vase", "scissors", "teddy bear", "hair drier",
    "toothbrush",
)
assert len(COCO_CLASSES) == 80


def class_indices(names, all_names=COCO_CLASSES) -> list[int]:
    """Indices of ``names`` (an iterable of class names) in ``all_names``.

    Raises ``ValueError`` naming the unknown ones."""
    lookup = {n: i for i, n in enumerate(all_names)}
    wanted = [str(n).strip() for n in names if str(n).strip()]
    unknown = [n for n in wanted if n not in lookup]
    if unknown:
        raise ValueError(
            f"unknown class name(s) {', '.join(repr(u) for u in unknown)}; "
            f"known: {', '.join(all_names)}"
        )
    return sorted({lookup[n] for n in wanted})
