"""The rendering model every backend implements, and the types they exchange.

Model (3DGS / gsplat conventions, with OpenCV pixel centres at integer coordinates):

- a Gaussian's camera-space mean is ``p = R_wc mu + t_wc``; it is culled when ``p_z <= near``;
- its image covariance is ``Sigma_I = J R_wc Sigma_W R_wc^T J^T + eps2d * I`` (EWA, docs/design.md §3),
  with J evaluated at a view direction clamped to 1.3x the half field of view;
- at pixel centre x its alpha is ``min(0.99, sigmoid(o) * exp(-1/2 d^T Sigma_I^-1 d))``;
  alphas below 1/255 are skipped;
- Gaussians are composited front to back by ``p_z``; compositing of a pixel stops before the
  Gaussian that would bring its transmittance below 1e-4;
- outputs: colour ``sum w_i c_i + T_final * background``, accumulated depth ``sum w_i z_i``,
  opacity ``sum w_i``, and per Gaussian the number of pixels it contributed to.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from torch import Tensor

from gassidy_core.camera import Intrinsics

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
TRANSMITTANCE_MIN = 1e-4
# Extra field of view (fraction of the half-FOV tangent) over which J is still evaluated
# at the true direction; beyond it the direction is clamped.
FOV_CLAMP_MARGIN = 0.3


@dataclass(frozen=True)
class RenderSettings:
    """Options of a render, kept apart from the inputs so the entry point stays small."""

    near_m: float = 0.01
    eps2d: float = 0.3                    # 2D low-pass dilation added to Sigma_I, px^2
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    backend: str = "auto"                 # auto | cpu | reference | gsplat

    def __post_init__(self) -> None:
        if not (self.near_m > 0 and math.isfinite(self.near_m)):
            raise ValueError(f"render near_m must be a positive finite number, got {self.near_m}")
        if not (self.eps2d >= 0 and math.isfinite(self.eps2d)):
            raise ValueError(f"render eps2d must be >= 0, got {self.eps2d}")
        if len(self.background) != 3:
            raise ValueError(f"render background must have 3 values, got {self.background}")
        if self.backend not in ("auto", "cpu", "reference", "gsplat"):
            raise ValueError(f"unknown render backend {self.backend!r}: use auto, cpu, reference or gsplat")

    @classmethod
    def from_config(cls, render_cfg) -> "RenderSettings":
        """From the ``render`` section of :class:`gassidy_core.config.GassidyConfig`."""
        return cls(near_m=render_cfg.near_m, eps2d=render_cfg.eps2d,
                   background=tuple(float(v) for v in render_cfg.background), backend=render_cfg.backend)


@dataclass
class RawRender:
    """What a backend returns; :func:`gassidy_core.render.render` turns it into RenderOutput."""

    color: Tensor            # [H, W, 3]
    depth_acc: Tensor        # [H, W]  sum of w_i z_i (not normalised)
    alpha: Tensor            # [H, W]  sum of w_i
    visible_counts: Tensor   # [N] int32
    n_rejected: int = 0      # Gaussians the backend skipped for non-finite parameters


def clamp_limits(intr: Intrinsics) -> tuple[float, float, float, float]:
    """(x_neg, x_pos, y_neg, y_pos) bounds on x/z and y/z used when evaluating J."""
    tan_x = 0.5 * intr.width / intr.fx
    tan_y = 0.5 * intr.height / intr.fy
    return (
        intr.cx / intr.fx + FOV_CLAMP_MARGIN * tan_x,
        (intr.width - intr.cx) / intr.fx + FOV_CLAMP_MARGIN * tan_x,
        intr.cy / intr.fy + FOV_CLAMP_MARGIN * tan_y,
        (intr.height - intr.cy) / intr.fy + FOV_CLAMP_MARGIN * tan_y,
    )
