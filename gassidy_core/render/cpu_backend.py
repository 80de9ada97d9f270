"""The compiled CPU rasterizer as a differentiable torch function."""
from __future__ import annotations

import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.render.cpu import load_extension
from gassidy_core.render.model import RawRender, RenderSettings, clamp_limits


NO_WORLD_TABLE = torch.empty(0)  # the kernel computes the view-independent part itself


class _RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, log_scales, colors, opacity_logits, viewmat, cam_args):
        ext = load_extension()
        (color, depth_acc, alpha, counts, proj, tile_offsets, isect_gauss, final_T, last, rejected) = ext.forward(
            means, quats, log_scales, colors, opacity_logits, viewmat, *cam_args, NO_WORLD_TABLE, True
        )
        ctx.cam_args = cam_args
        ctx.save_for_backward(means, quats, log_scales, viewmat, proj, tile_offsets, isect_gauss, final_T, last)
        ctx.mark_non_differentiable(counts, rejected)
        return color, depth_acc, alpha, counts, rejected

    @staticmethod
    def backward(ctx, grad_color, grad_depth, grad_alpha, _grad_counts, _grad_rejected):
        means, quats, log_scales, viewmat, proj, tile_offsets, isect_gauss, final_T, last = ctx.saved_tensors
        H, W = final_T.shape

        def dense(g: Tensor | None, shape) -> Tensor:
            return torch.zeros(shape, dtype=torch.float32) if g is None else g.contiguous().float()

        need = ctx.needs_input_grad
        need_map = any(need[:5])
        need_view = need[5]
        if not (need_map or need_view):
            return (None,) * 7
        g_means, g_quats, g_logs, g_colors, g_opac, g_view = load_extension().backward(
            means, quats, log_scales, viewmat, proj, tile_offsets, isect_gauss, final_T, last,
            dense(grad_color, (H, W, 3)), dense(grad_depth, (H, W)), dense(grad_alpha, (H, W)),
            *ctx.cam_args, need_map, need_view, NO_WORLD_TABLE,
        )
        return (
            g_means if need[0] else None,
            g_quats if need[1] else None,
            g_logs if need[2] else None,
            g_colors if need[3] else None,
            g_opac if need[4] else None,
            g_view if need_view else None,
            None,
        )


def camera_args(intrinsics: Intrinsics, settings: RenderSettings) -> tuple:
    """The kernel's camera and render arguments, in its order."""
    return (
        float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
        int(intrinsics.width), int(intrinsics.height), float(settings.near_m), float(settings.eps2d),
        list(clamp_limits(intrinsics)), [float(v) for v in settings.background],
    )


class PoseOnlyRender:
    """One render for pose optimisation, without autograd: the forward's raw images, and
    the gradient of a loss on them with respect to the world-to-camera matrix only (the
    map's gradients are never formed). The tracker runs this tens of times per frame;
    through autograd each iteration also paid for a graph of a few dozen small ops.

    params: the five map tensors, float32 contiguous and detached (a ViewSubset's)
    cam_args, world: ``camera_args(intrinsics, settings)`` and :func:`world_table` of
        ``params``, which a caller rendering many poses of one map makes once
    counts: whether to count the pixels each Gaussian contributes to (``self.counts``;
        zeros without); only the render a phase ends on needs them
    """

    def __init__(self, params: tuple[Tensor, ...], viewmat: Tensor, intrinsics: Intrinsics, settings: RenderSettings,
                 cam_args: tuple | None = None, world: Tensor | None = None, counts: bool = True):
        self.ext = load_extension()
        self.params = params
        self.viewmat = viewmat.detach().float().contiguous()
        self.cam_args = camera_args(intrinsics, settings) if cam_args is None else cam_args
        self.world = NO_WORLD_TABLE if world is None else world
        (self.color, self.depth_acc, self.alpha, self.counts, self._proj, self._tile_offsets, self._isect_gauss,
         self._final_T, self._last, rejected) = self.ext.forward(*params, self.viewmat, *self.cam_args, self.world,
                                                                 counts)
        self.has_counts = counts
        self.n_rejected = int(rejected[0])

    def viewmat_gradient(self, grad_color: Tensor, grad_depth_acc: Tensor, grad_alpha: Tensor) -> Tensor:
        """dL/d viewmat [4, 4] from dL/d color [H, W, 3], dL/d depth_acc and dL/d alpha [H, W]."""
        means, quats, log_scales = self.params[:3]
        grads = self.ext.backward(means, quats, log_scales, self.viewmat, self._proj, self._tile_offsets,
                                  self._isect_gauss, self._final_T, self._last, grad_color, grad_depth_acc,
                                  grad_alpha, *self.cam_args, False, True, self.world)
        return grads[5]


def world_table(params: tuple[Tensor, ...]) -> Tensor:
    """[N, 8] float32: each Gaussian's view-independent projection data (world covariance,
    opacity, usable flag) for :class:`PoseOnlyRender`; params as there."""
    return load_extension().world_table(*params)


def rasterize_cpu(
    means: Tensor,           # [N, 3]
    quats: Tensor,           # [N, 4]
    log_scales: Tensor,      # [N, 3]
    colors: Tensor,          # [N, 3]
    opacity_logits: Tensor,  # [N]
    viewmat: Tensor,         # [4, 4]
    intrinsics: Intrinsics,
    settings: RenderSettings,
) -> RawRender:
    """Render with the compiled kernel (float32; inputs of other dtypes are converted and
    gradients flow back through the conversion). Gaussians with a non-finite parameter or
    a zero quaternion are skipped by the kernel and counted in ``n_rejected``."""
    cam_args = camera_args(intrinsics, settings)
    args = [t.float().contiguous() for t in (means, quats, log_scales, colors, opacity_logits, viewmat)]
    color, depth_acc, alpha, counts, rejected = _RasterizeCPU.apply(*args, cam_args)
    return RawRender(color, depth_acc, alpha, counts, int(rejected[0]))
