"""Instance segmentation sources behind one interface (see base.py).

Backends with optional dependencies (LiteRT, Ultralytics) are imported lazily by
``make_segmenter``; importing this package needs only numpy, scipy and OpenCV.
"""
from gassidy_core.segmentation.association import MaskAssociator, TrackingSegmenter, mask_iou_matrix
from gassidy_core.segmentation.base import Instance, Segmenter
from gassidy_core.segmentation.factory import make_segmenter
from gassidy_core.segmentation.ground_truth import GroundTruthSegmenter
from gassidy_core.segmentation.mask_folder import MaskFolderSegmenter, MaskFolderWriter

__all__ = [
    "Instance",
    "Segmenter",
    "MaskAssociator",
    "TrackingSegmenter",
    "mask_iou_matrix",
    "MaskFolderSegmenter",
    "MaskFolderWriter",
    "GroundTruthSegmenter",
    "make_segmenter",
]
