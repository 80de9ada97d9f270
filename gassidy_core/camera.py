"""Pinhole intrinsics shared by the datasets, the renderer and the SLAM core.

Pixel convention (OpenCV/TUM): the centre of pixel column ``u`` (0-based) lies at
image coordinate ``x = u``; a camera point (X, Y, Z) projects to
``u = fx * X / Z + cx``. The renderer samples Gaussians at these pixel centres,
so back-projecting a depth map and rendering it agree exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera of one image size. ``distortion`` holds OpenCV's (k1, k2, p1, p2, k3)
    of the raw images; frames handed to the SLAM core are already undistorted."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"intrinsics {name} must be finite, got {value}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.distortion)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera resampled to ``width`` x ``height``.

        With pixel centres at integer coordinates, pixel edges sit at -0.5 and W-0.5, so a
        resize by s maps x to (x + 0.5) * s - 0.5; hence the half-pixel terms on cx, cy.
        """
        sx = width / self.width
        sy = height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    def undistorted(self) -> "Intrinsics":
        """The same intrinsics with the distortion removed (after cv2.undistort)."""
        return replace(self, distortion=(0.0, 0.0, 0.0, 0.0, 0.0))
