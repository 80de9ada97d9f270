"""View-frustum culling: the Gaussians that can reach an image from around one pose.

Tracking renders the map tens of times per frame from poses a few millimetres apart;
projecting, sorting and back-propagating the Gaussians behind the camera or far outside
the view costs as much as the ones that are drawn, and more of them every frame as the
map grows. :func:`in_view` keeps, once per phase, every Gaussian that could reach the
image from a pose up to 12 degrees and 5 cm from the one culled at (tracking rejects more
than 10 degrees / 10 cm between frames): a cone test on its alpha >= 1/255 ball. The
renders from the kept ones are the renders from all of them while the pose stays that
close: culled Gaussians would have drawn nothing, and the depth sort is stable, so the
order of the kept ones does not change.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics

ROTATION_RAD = math.radians(12.0)  # the camera may turn this far from the pose culled at ...
TRANSLATION_M = 0.05               # ... and move this far (tracking rejects more than 10 deg / 10 cm per frame)
SIGMAS = 3.33                      # alpha = opacity * exp(-d^2 / 2) >= 1/255 needs d <= 3.33 sigma


def within_cull_margin(xi, rotation_rad: float = ROTATION_RAD, translation_m: float = TRANSLATION_M) -> bool:
    """Is the pose ``exp(xi) @ T`` (xi = (rho, phi) [6], left perturbation of the pose a
    subset was culled at) still inside :func:`in_view`'s margin? The camera turns by |phi|
    and its centre moves by |V(phi) rho|, which is |rho| to first order; 80 % of each
    margin is allowed, to stay on the safe side of that approximation."""
    rho, phi = xi[:3], xi[3:6]
    return float((rho * rho).sum()) ** 0.5 <= 0.8 * translation_m and float((phi * phi).sum()) ** 0.5 <= 0.8 * rotation_rad


def _camera_balls(means: Tensor, log_scales: Tensor, viewmat: Tensor) -> tuple[Tensor, Tensor]:
    """(p [N, 3], r [N]): each Gaussian's mean in the camera frame of ``viewmat`` and the
    radius of its alpha >= 1/255 ball (``SIGMAS`` of its largest axis), detached."""
    V = viewmat.detach().to(means.dtype)
    p = means.detach() @ V[:3, :3].T + V[:3, 3]
    return p, SIGMAS * log_scales.detach().amax(1).exp()


def in_view(means: Tensor, log_scales: Tensor, viewmat: Tensor, intrinsics: Intrinsics,
            rotation_rad: float = ROTATION_RAD, translation_m: float = TRANSLATION_M) -> Tensor:
    """[N] bool: may this Gaussian touch the image seen from ``viewmat`` (world-to-camera
    [4, 4]) or from a pose up to ``rotation_rad`` / ``translation_m`` away?

    A cone test, conservative by construction: the image lies within the cone around the
    optical axis of its half-diagonal angle; a rotation by r moves every direction by at
    most r, a move by t the direction to a point at distance d by at most asin(t / d), and
    the Gaussian's alpha >= 1/255 ball (``SIGMAS`` of its largest axis) subtends
    asin(radius / d). Within ``radius + t`` of the camera it is always kept."""
    with torch.no_grad():
        p, r = _camera_balls(means, log_scales, viewmat)
        dist = p.norm(dim=1)
        reach = r + translation_m
        near = dist <= reach + 1e-3
        k = intrinsics
        half_x = max(k.cx, k.width - 1 - k.cx) + 0.5
        half_y = max(k.cy, k.height - 1 - k.cy) + 0.5
        half_diag = math.atan(math.hypot(half_x / k.fx, half_y / k.fy))
        spread = torch.asin((reach / dist.clamp_min(1e-9)).clamp(max=1.0))
        limit = (half_diag + rotation_rad + spread).clamp(max=math.pi)
        inside = p[:, 2] >= dist * torch.cos(limit)
        return near | inside


def reaches_boxes(means: Tensor, log_scales: Tensor, viewmat: Tensor, intrinsics: Intrinsics,
                  boxes: list[tuple[int, int, int, int]], margin_px: float = 2.0) -> Tensor:
    """[N] bool: may this Gaussian draw on a pixel of one of ``boxes`` (``(x0, y0, x1, y1)``,
    inclusive pixel indices) of the image seen from ``viewmat``? A Gaussian that cannot
    draws nothing there, so a render of the kept ones equals a render of all of them on
    those pixels, bit for bit (each pixel composites the Gaussians that reach it, in depth
    order, and the order of the kept ones is unchanged).

    Conservative by construction: every point of the alpha >= 1/255 ball (radius ``SIGMAS``
    largest axes ``r`` around the camera-frame mean ``p``) projects within
    ``fx * r * (1 + |p_x| / p_z) / (p_z - r)`` pixels of the mean's projection
    horizontally (and likewise vertically), which also bounds the linearised 2D footprint
    the rasteriser draws; ``margin_px`` covers its 2D dilation. A ball that reaches the
    camera plane is always kept."""
    with torch.no_grad():
        p, r = _camera_balls(means, log_scales, viewmat)
        z = p[:, 2]
        z_min = z - r
        close = z_min <= 1e-3
        zs = z.clamp_min(1e-3)
        zm = z_min.clamp_min(1e-3)
        k = intrinsics
        u = k.fx * p[:, 0] / zs + k.cx
        v = k.fy * p[:, 1] / zs + k.cy
        ru = k.fx * r * (1.0 + p[:, 0].abs() / zs) / zm + margin_px
        rv = k.fy * r * (1.0 + p[:, 1].abs() / zs) / zm + margin_px
        keep = close.clone()
        for x0, y0, x1, y1 in boxes:
            keep |= (u + ru >= x0) & (u - ru <= x1) & (v + rv >= y0) & (v - rv <= y1)
        return keep


class ViewSubset:
    """The Gaussians of a map that :func:`in_view` keeps from ``viewmat``, as detached
    tensors ready to render, with the way back to the whole map's indices."""

    def __init__(self, gmap, viewmat: Tensor, intrinsics: Intrinsics, rotation_rad: float = ROTATION_RAD,
                 translation_m: float = TRANSLATION_M):
        self.n_total = len(gmap)
        keep = in_view(gmap.means, gmap.log_scales, viewmat, intrinsics, rotation_rad, translation_m)
        self.index: Tensor | None = None if bool(keep.all()) else keep.nonzero().squeeze(1)
        self.params = tuple(self.take(t) for t in (gmap.means, gmap.quats, gmap.log_scales, gmap.colors,
                                                   gmap.opacity_logits))

    def __len__(self) -> int:
        return self.n_total if self.index is None else int(self.index.numel())

    def take(self, tensor: Tensor) -> Tensor:
        """The kept rows of a per-Gaussian tensor of the whole map (detached)."""
        tensor = tensor.detach()
        return tensor if self.index is None else tensor.index_select(0, self.index)

    def whole_map_output(self, out):
        """``out`` (a RenderOutput of the subset) with ``visible_counts`` for the whole map."""
        if self.index is None:
            return out
        counts = torch.zeros(self.n_total, dtype=out.visible_counts.dtype).index_copy_(0, self.index, out.visible_counts)
        out.visible_counts = counts
        return out
