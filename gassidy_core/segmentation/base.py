"""The segmenter interface: a frame in, a list of instances with persistent ids out."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass
class Instance:
    """One object in one frame. ``id`` is persistent: the same physical object keeps it
    across frames (0 is never an object id; it means "no object" in mask files)."""

    id: int
    class_name: str
    score: float
    mask: np.ndarray  # bool [H, W]


class Segmenter(ABC):
    """Turns frames into instances. Implementations that have no persistent ids of their
    own wrap themselves in the frame-to-frame association (segmentation/association.py)."""

    @abstractmethod
    def segment(self, frame) -> list[Instance]:  # frame: gassidy_core.data.Frame
        """Instances of ``frame``; masks have the frame's size."""

    def close(self) -> None:  # pragma: no cover - default no-op
        """Release resources (threads, interpreters)."""
