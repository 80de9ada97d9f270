"""gsplat on CUDA behind the same entry point (optional extra: ``pip install gassidy[gpu]``).

gsplat implements the same model (alpha >= 1/255, alpha <= 0.99, transmittance stop at
1e-4, 2D dilation eps2d). Two conventions are translated here: gsplat samples pixel
(u, v) at (u + 0.5, v + 0.5), so the principal point is shifted by half a pixel, and gsplat
does not report per-pixel contribution counts, so ``visible_counts`` is 1 for every Gaussian
whose footprint reaches the image and 0 otherwise (enough for co-visibility sets).
"""
from __future__ import annotations

import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.render.model import RawRender, RenderSettings


def available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def rasterize_gsplat(
    means: Tensor,           # [N, 3] on CUDA
    quats: Tensor,           # [N, 4]
    log_scales: Tensor,      # [N, 3]
    colors: Tensor,          # [N, 3]
    opacity_logits: Tensor,  # [N]
    viewmat: Tensor,         # [4, 4]
    intrinsics: Intrinsics,
    settings: RenderSettings,
) -> RawRender:
    from gsplat import rasterization

    device = means.device
    K = torch.tensor(
        [[intrinsics.fx, 0.0, intrinsics.cx + 0.5], [0.0, intrinsics.fy, intrinsics.cy + 0.5], [0.0, 0.0, 1.0]],
        dtype=means.dtype, device=device,
    )
    background = torch.tensor(settings.background, dtype=means.dtype, device=device)
    renders, alphas, meta = rasterization(
        means=means,
        quats=quats,
        scales=torch.exp(log_scales),
        opacities=torch.sigmoid(opacity_logits),
        colors=colors,
        viewmats=viewmat[None],
        Ks=K[None],
        width=intrinsics.width,
        height=intrinsics.height,
        near_plane=settings.near_m,
        eps2d=settings.eps2d,
        render_mode="RGB+D",
        packed=False,
        rasterize_mode="classic",
        backgrounds=torch.cat([background, background.new_zeros(1)])[None],
    )
    color = renders[0, ..., :3]
    depth_acc = renders[0, ..., 3]
    alpha = alphas[0, ..., 0]
    radii = meta["radii"][0]
    in_view = (radii > 0).reshape(radii.shape[0], -1).all(dim=-1)
    return RawRender(color, depth_acc, alpha, in_view.to(torch.int32))
