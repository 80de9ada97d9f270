"""Where the tests find the real material: the datasets' slices, the YOLOv8n-seg model and
the paper. ``GASSIDY_SHARED`` names the folder; by default it is ``shared/`` beside the
repository. Tests that need a piece skip with :func:`missing`'s reason when it is absent."""
from __future__ import annotations

import os
from pathlib import Path

SHARED = Path(os.environ["GASSIDY_SHARED"]) if os.environ.get("GASSIDY_SHARED") \
    else Path(__file__).resolve().parents[1].parent / "shared"
SHARED_DATA = SHARED / "data"
MODELS = SHARED / "models"
MODEL = MODELS / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"
PAPER = SHARED / "paper" / "gassidy.tex"


def missing(path: Path, what: str) -> str | None:
    """None when ``path`` exists, else the reason a test that needs ``what`` skips."""
    if path.exists():
        return None
    return f"{what} is not at {path} (set GASSIDY_SHARED, or the shared material is absent)"
