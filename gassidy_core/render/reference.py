"""Plain-PyTorch reference rasterizer: the oracle the fast backends are tested against.

Dense and obviously correct rather than fast: every Gaussian is evaluated at every pixel
and gradients come from autograd. It follows exactly the model described in
``render/__init__.py`` (EWA projection with the 2D low-pass dilation, alpha >= 1/255,
alpha <= 0.99, front-to-back compositing by camera depth, stop once transmittance would
fall below 1e-4), so any difference to a fast backend is a bug in that backend.
Works in float32 and float64 (the finite-difference tests use float64).
"""
from __future__ import annotations

import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.geometry import gaussian_covariances
from gassidy_core.render.model import (
    ALPHA_MAX,
    ALPHA_MIN,
    TRANSMITTANCE_MIN,
    RawRender,
    RenderSettings,
    clamp_limits,
)


def project(
    means: Tensor,           # [N, 3] world
    quats: Tensor,           # [N, 4] (w, x, y, z), any norm > 0
    log_scales: Tensor,      # [N, 3]
    viewmat: Tensor,         # [4, 4] world-to-camera
    intrinsics: Intrinsics,
    settings: RenderSettings,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """EWA projection. Returns mean2d [N, 2] (px), cov2d [N, 2, 2] (px^2, dilated),
    depth z [N] (camera z, metres) and a validity mask [N] (in front of the near plane)."""
    R_wc = viewmat[:3, :3]
    t_wc = viewmat[:3, 3]
    p_cam = means @ R_wc.T + t_wc
    x, y, z = p_cam.unbind(-1)
    valid = z > settings.near_m
    z_safe = torch.where(valid, z, torch.ones_like(z))

    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    # J is evaluated at a view direction clamped to a bit beyond the image (as 3DGS does),
    # so Gaussians far outside the frustum do not get huge, unstable footprints.
    lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos = clamp_limits(intrinsics)
    tx = z_safe * torch.clamp(x / z_safe, -lim_x_neg, lim_x_pos)
    ty = z_safe * torch.clamp(y / z_safe, -lim_y_neg, lim_y_pos)
    zeros = torch.zeros_like(z_safe)
    J = torch.stack(
        [
            fx / z_safe, zeros, -fx * tx / (z_safe * z_safe),
            zeros, fy / z_safe, -fy * ty / (z_safe * z_safe),
        ],
        dim=-1,
    ).reshape(-1, 2, 3)

    cov_world = gaussian_covariances(quats, log_scales)  # R S S^T R^T
    cov_cam = R_wc @ cov_world @ R_wc.T
    cov2d = J @ cov_cam @ J.transpose(1, 2)
    cov2d = cov2d + settings.eps2d * torch.eye(2, dtype=means.dtype, device=means.device)

    mean2d = torch.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], dim=-1)
    return mean2d, cov2d, z, valid


def rasterize_reference(
    means: Tensor,           # [N, 3]
    quats: Tensor,           # [N, 4]
    log_scales: Tensor,      # [N, 3]
    colors: Tensor,          # [N, 3]
    opacity_logits: Tensor,  # [N]
    viewmat: Tensor,         # [4, 4]
    intrinsics: Intrinsics,
    settings: RenderSettings,
    pixel_chunk: int = 4096,
) -> RawRender:
    """Dense reference render. See :class:`RawRender` for the outputs."""
    W, H = intrinsics.width, intrinsics.height
    dtype, device = means.dtype, means.device
    N = means.shape[0]
    background = torch.tensor(settings.background, dtype=dtype, device=device)
    if N == 0:
        color = background.expand(H, W, 3).clone()
        zeros = torch.zeros(H, W, dtype=dtype, device=device)
        return RawRender(color, zeros, zeros.clone(), torch.zeros(0, dtype=torch.int32, device=device))

    mean2d, cov2d, z, valid = project(means, quats, log_scales, viewmat, intrinsics, settings)
    det = cov2d[:, 0, 0] * cov2d[:, 1, 1] - cov2d[:, 0, 1] * cov2d[:, 1, 0]
    valid = valid & (det > 0)
    det_safe = torch.where(valid, det, torch.ones_like(det))
    conic_a = cov2d[:, 1, 1] / det_safe
    conic_b = -cov2d[:, 0, 1] / det_safe
    conic_c = cov2d[:, 0, 0] / det_safe
    opacity = torch.sigmoid(opacity_logits)

    # Front-to-back order by camera depth (ties broken by index, as the fast backends do).
    order = torch.argsort(torch.where(valid, z, torch.full_like(z, float("inf"))), stable=True)
    order = order[valid[order]]

    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device),
        torch.arange(W, dtype=dtype, device=device),
        indexing="ij",
    )
    pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # pixel centres at integers

    color_out, depth_out, alpha_out = [], [], []
    counts = torch.zeros(N, dtype=torch.int64, device=device)
    g_mean = mean2d[order]
    g_a, g_b, g_c = conic_a[order], conic_b[order], conic_c[order]
    g_op, g_col, g_z = opacity[order], colors[order], z[order]
    for start in range(0, pix.shape[0], pixel_chunk):
        p = pix[start:start + pixel_chunk]
        dx = p[:, None, 0] - g_mean[None, :, 0]
        dy = p[:, None, 1] - g_mean[None, :, 1]
        power = -0.5 * (g_a * dx * dx + g_c * dy * dy) - g_b * dx * dy
        alpha = torch.clamp(g_op * torch.exp(power), max=ALPHA_MAX)
        alpha = torch.where(alpha >= ALPHA_MIN, alpha, torch.zeros_like(alpha))
        # Transmittance after each Gaussian; compositing stops before the Gaussian that
        # would bring it below the minimum, and nothing behind that one counts.
        T_after = torch.cumprod(1.0 - alpha, dim=1)
        keep = (T_after >= TRANSMITTANCE_MIN)
        keep = torch.cumprod(keep.to(torch.int8), dim=1).bool()
        alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
        T_before = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]], 1), 1)
        weight = alpha * T_before
        acc = weight.sum(1)
        color_out.append(weight @ g_col + (1.0 - acc)[:, None] * background)
        depth_out.append(weight @ g_z)
        alpha_out.append(acc)
        counts.index_add_(0, order, (weight > 0).sum(0))
    color = torch.cat(color_out).reshape(H, W, 3)
    depth_acc = torch.cat(depth_out).reshape(H, W)
    alpha_img = torch.cat(alpha_out).reshape(H, W)
    return RawRender(color, depth_acc, alpha_img, counts.to(torch.int32))
