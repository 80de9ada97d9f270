"""The compiled CPU rasterizer as a differentiable torch function."""
from __future__ import annotations

import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.render.cpu import load_extension
from gassidy_core.render.model import RawRender, RenderSettings, clamp_limits


class _RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, log_scales, colors, opacity_logits, viewmat, cam_args):
        ext = load_extension()
        (color, depth_acc, alpha, counts, proj, tile_offsets, isect_gauss, final_T, last, rejected) = ext.forward(
            means, quats, log_scales, colors, opacity_logits, viewmat, *cam_args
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
            *ctx.cam_args, need_map, need_view,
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
    cam_args = (
        float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
        int(intrinsics.width), int(intrinsics.height), float(settings.near_m), float(settings.eps2d),
        list(clamp_limits(intrinsics)), [float(v) for v in settings.background],
    )
    args = [t.float().contiguous() for t in (means, quats, log_scales, colors, opacity_logits, viewmat)]
    color, depth_acc, alpha, counts, rejected = _RasterizeCPU.apply(*args, cam_args)
    return RawRender(color, depth_acc, alpha, counts, int(rejected[0]))
