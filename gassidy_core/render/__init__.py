"""``render()``: the one entry point of the differentiable Gaussian renderer.

Backends (``RenderSettings.backend``):

- ``cpu``: the compiled C++ kernel (render/cpu/), the default on CPU tensors;
- ``reference``: plain PyTorch (render/reference.py), the oracle of the tests and the
  fallback when no compiler is available;
- ``gsplat``: CUDA via gsplat, the default on CUDA tensors when gsplat is installed.

``auto`` picks gsplat for CUDA tensors, else the CPU kernel, else the reference. The
model all three implement is described in render/model.py.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.render import cpu as _cpu
from gassidy_core.render import gsplat_backend as _gsplat
from gassidy_core.render.model import RawRender, RenderSettings
from gassidy_core.render.reference import rasterize_reference

__all__ = ["DEPTH_ALPHA_MIN", "RenderOutput", "expected_depth", "RenderSettings", "render", "render_map", "resolve_backend"]

log = logging.getLogger("gassidy.render")

#: Expected depth is sum(w z) / sum(w) where sum(w) exceeds this, else 0.
DEPTH_ALPHA_MIN = 1e-4
_warned: set[str] = set()


@dataclass
class RenderOutput:
    """What a render produces. Image tensors are differentiable; counts are not."""

    color: Tensor            # [H, W, 3] composited colour incl. background
    depth: Tensor            # [H, W] expected depth: sum(w z) / sum(w), 0 where nothing rendered
    alpha: Tensor            # [H, W] accumulated opacity sum(w)
    visible_counts: Tensor   # [N] int32: pixels each Gaussian contributed to (co-visibility)
    backend: str             # the backend that produced it
    n_rejected: int = 0      # Gaussians dropped because a parameter was not finite

    @property
    def visible(self) -> Tensor:  # [N] bool
        return self.visible_counts > 0


def expected_depth(depth_acc: Tensor, alpha: Tensor) -> Tensor:
    """sum(w z) / sum(w) [H, W], 0 where almost nothing was rendered (the clamp keeps the
    division, and its gradient, stable there)."""
    return torch.where(alpha > DEPTH_ALPHA_MIN, depth_acc / alpha.clamp_min(DEPTH_ALPHA_MIN), torch.zeros_like(alpha))


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        log.warning(message)


def resolve_backend(requested: str, device: torch.device) -> str:
    """The backend that will run for ``requested`` on ``device`` (may fall back, with a warning)."""
    if requested == "gsplat" or (requested == "auto" and device.type == "cuda"):
        if _gsplat.available() and device.type == "cuda":
            return "gsplat"
        if requested == "gsplat":
            raise RuntimeError("render backend 'gsplat' needs CUDA tensors, a GPU and `pip install gsplat`")
    if device.type != "cpu":
        raise RuntimeError(f"no render backend for device {device}: install gsplat for CUDA")
    if requested in ("auto", "cpu"):
        try:
            _cpu.load_extension()
            return "cpu"
        except RuntimeError as exc:
            if requested == "cpu":
                raise
            _warn_once("cpu-fallback", f"{exc}; using the reference renderer (much slower)")
    return "reference"


def render(
    means: Tensor,           # [N, 3] world positions
    quats: Tensor,           # [N, 4] rotations (w, x, y, z), normalised here
    log_scales: Tensor,      # [N, 3] log of the per-axis standard deviations, metres
    colors: Tensor,          # [N, 3] linear RGB
    opacity_logits: Tensor,  # [N] opacity before the sigmoid
    viewmat: Tensor,         # [4, 4] world-to-camera pose
    intrinsics: Intrinsics,  # pinhole camera and image size of the output
    settings: RenderSettings | None = None,
) -> RenderOutput:
    """Render colour, expected depth, opacity and per-Gaussian visibility.

    Differentiable w.r.t. every Gaussian parameter and ``viewmat`` (compose a tangent-space
    pose update in torch, e.g. ``se3_exp(xi) @ T``, to get gradients on ``xi``).

    Gaussians with a non-finite parameter are dropped from this render (their gradients are
    zero and their count is 0) and counted in ``n_rejected``; a non-finite pose raises.
    """
    settings = settings or RenderSettings()
    N = means.shape[0]
    for name, t, shape in (
        ("means", means, (N, 3)), ("quats", quats, (N, 4)), ("log_scales", log_scales, (N, 3)),
        ("colors", colors, (N, 3)), ("opacity_logits", opacity_logits, (N,)), ("viewmat", viewmat, (4, 4)),
    ):
        if tuple(t.shape) != shape:
            raise ValueError(f"render: {name} has shape {tuple(t.shape)}, expected {shape}")
    if not torch.isfinite(viewmat).all():
        raise ValueError("render: the camera pose (viewmat) is not finite")

    backend = resolve_backend(settings.backend, means.device)
    if backend == "cpu":
        # The kernel checks every parameter while projecting (cheaper than here).
        from gassidy_core.render.cpu_backend import rasterize_cpu

        raw: RawRender = rasterize_cpu(means, quats, log_scales, colors, opacity_logits, viewmat, intrinsics, settings)
        counts, n_rejected = raw.visible_counts, raw.n_rejected
    else:
        finite = (
            torch.isfinite(means).all(1) & torch.isfinite(quats).all(1) & torch.isfinite(log_scales).all(1)
            & torch.isfinite(colors).all(1) & torch.isfinite(opacity_logits) & (quats.detach().norm(dim=1) > 0)
        )
        n_rejected = int(N - finite.sum()) if N else 0
        if n_rejected:
            keep = finite.nonzero().squeeze(1)
            means, quats, log_scales = means[keep], quats[keep], log_scales[keep]
            colors, opacity_logits = colors[keep], opacity_logits[keep]
        rasterize = _gsplat.rasterize_gsplat if backend == "gsplat" else rasterize_reference
        raw = rasterize(means, quats, log_scales, colors, opacity_logits, viewmat, intrinsics, settings)
        counts = raw.visible_counts
        if n_rejected:
            counts = torch.zeros(N, dtype=torch.int32, device=counts.device).index_copy_(0, keep, counts)
    if n_rejected:
        _warn_once("nonfinite", f"render: dropped {n_rejected} Gaussians with non-finite parameters")
    return RenderOutput(raw.color, expected_depth(raw.depth_acc, raw.alpha), raw.alpha, counts, backend, n_rejected)


def render_map(gaussians, viewmat: Tensor, intrinsics: Intrinsics, settings: RenderSettings | None = None) -> RenderOutput:
    """Render a :class:`gassidy_core.gaussians.GaussianMap` (see :func:`render`)."""
    return render(
        gaussians.means, gaussians.quats, gaussians.log_scales, gaussians.colors, gaussians.opacity_logits,
        viewmat, intrinsics, settings,
    )
