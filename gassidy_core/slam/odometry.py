"""Dense RGB-D alignment of a frame against the map's render (the fine phase's start pose).

The map is rendered once at a start pose; the rendered colour and depth form a reference
RGB-D image, and the camera motion from that view to the observed frame is found by
Gauss-Newton on a coarse-to-fine pyramid (the direct RGB-D odometry of DVO, Kerl et al.
2013, frame-to-model as in ElasticFusion). Per reference pixel ``p`` with rendered depth:

    X = D_ref(p) K^-1 p,   Y = T X,   u = pi(Y)
    r_I = I_obs(u) - (exp(a) I_ref(p) + b)     photometric, with an affine exposure (a, b)
    r_Z = D_obs(u) - Y_z                        geometric

Both are normalised by a robust scale (median absolute deviation) and Tukey-weighted, so
pixels the map explains badly (a person still drawn in the map, a depth edge) lose their
say instead of dragging the pose. Unknowns: a left update ``xi = (rho, phi)`` of
``T`` (``exp(xi) @ T``, as the tracker) and ``(a, b)``; 8 x 8 normal equations per
iteration, no rasterisation inside the loop. A few milliseconds per level, against
~10 ms for one render-and-backward iteration of the Adam tracker, and a second-order step
instead of Adam's fixed-size ones: on TUM fr1/rpy (3 deg per frame) the Adam phases alone
left ~0.6 deg of error per frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.geometry import se3_exp, se3_inverse

TUKEY_C = 4.685          # Tukey biweight cut-off in robust standard deviations (95 % efficiency)
MIN_PIXELS = 64          # fewer usable pixels than this: the level is skipped
DEPTH_EDGE_M = 0.05      # observed depth jumping by more than this between neighbours: an edge
STEP_TOL = 1e-6          # stop a level when the update norm falls below this
MAX_STEP = 0.2           # reject a step longer than this (rad or m): the linearisation broke
INTENSITY_FLOOR = 1.0 / 255  # smallest robust scale of the photometric residual (8-bit step)
DEPTH_FLOOR_M = 1e-3     # ... of the depth residual (Kinect depth is stored in 0.2 mm units, ~mm noise)
DAMPING = 1e-4           # Levenberg-Marquardt damping, relative to each unknown's own curvature


@dataclass
class OdometryResult:
    T: Tensor                 # [4, 4] float64: reference camera -> observed camera (left-composed)
    exposure: tuple[float, float]
    iterations: int
    ok: bool                  # False: too few pixels or a rejected step; T is then the start


def _pool(img: Tensor) -> Tensor:
    """[H, W] or [H, W, C] -> half size by 2x2 averaging (odd edges dropped)."""
    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    x = img[:h, :w]
    return 0.25 * (x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2])


def _pool_depth(depth: Tensor) -> Tensor:
    """Half-size depth: the mean of a 2x2 block when all four are valid, else 0 (a hole
    never averages into a surface)."""
    h, w = depth.shape[0] // 2 * 2, depth.shape[1] // 2 * 2
    x = depth[:h, :w]
    blocks = torch.stack([x[0::2, 0::2], x[1::2, 0::2], x[0::2, 1::2], x[1::2, 1::2]])
    ok = (blocks > 0).all(dim=0)
    return torch.where(ok, blocks.mean(dim=0), torch.zeros_like(blocks[0]))


def _gradients(img: Tensor) -> tuple[Tensor, Tensor]:
    """Central differences along x (columns) and y (rows); 0 on the border."""
    gx = torch.zeros_like(img)
    gy = torch.zeros_like(img)
    gx[:, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
    gy[1:-1, :] = 0.5 * (img[2:, :] - img[:-2, :])
    return gx, gy


def _sample(stack: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """Bilinear samples of a [C, H, W] stack at pixel coordinates (column u at x = u)."""
    _, h, w = stack.shape
    grid = torch.stack([2.0 * u / (w - 1) - 1.0, 2.0 * v / (h - 1) - 1.0], dim=-1).reshape(1, 1, -1, 2)
    out = F.grid_sample(stack[None], grid.to(stack.dtype), mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[0, :, 0, :]  # [C, N]


def _robust_scale(r: Tensor, floor: float) -> Tensor:
    """The residuals' standard deviation from their median absolute deviation, never below
    the sensor's resolution ``floor``: without it a near-perfect fit of one term would
    scale that term up without bound and drown the other."""
    return (1.4826 * r.abs().median()).clamp(min=floor)


def _tukey(z: Tensor) -> Tensor:
    """Tukey's biweight: residuals beyond TUKEY_C robust deviations get no say at all
    (a person in front of the wall must not pull the pose however far off they are)."""
    t = (z / TUKEY_C).clamp(-1.0, 1.0)
    return (1.0 - t * t) ** 2


def _pose_jacobian(Y: Tensor, fx: float, fy: float) -> tuple[Tensor, Tensor, Tensor]:
    """d(u, v)/dxi [N, 2, 6] and dY_z/dxi [N, 6] for the left update exp(xi) @ T:
    dY/drho = I, dY/dphi = -[Y]x."""
    x, y, z = Y.unbind(-1)
    iz = 1.0 / z
    n = Y.shape[0]
    dY = torch.zeros(n, 3, 6, dtype=Y.dtype)
    dY[:, 0, 0] = dY[:, 1, 1] = dY[:, 2, 2] = 1.0
    # -[Y]x = [[0, z, -y], [-z, 0, x], [y, -x, 0]]
    dY[:, 0, 4], dY[:, 0, 5] = z, -y
    dY[:, 1, 3], dY[:, 1, 5] = -z, x
    dY[:, 2, 3], dY[:, 2, 4] = y, -x
    dpi = torch.zeros(n, 2, 3, dtype=Y.dtype)
    dpi[:, 0, 0] = fx * iz
    dpi[:, 0, 2] = -fx * x * iz * iz
    dpi[:, 1, 1] = fy * iz
    dpi[:, 1, 2] = -fy * y * iz * iz
    return dpi @ dY, dY[:, 2, :], dpi


@dataclass
class Reference:
    """One RGB-D image the frame is aligned with: the map rendered at some pose, or the
    previous frame as observed."""

    rgb: Tensor                   # [H, W, 3] in [0, 1]
    depth: Tensor                 # [H, W] metres, 0 = none
    mask: Tensor                  # [H, W] bool: pixels that may take part
    T_w2c: Tensor                 # [4, 4] the pose it was taken (or rendered) from
    weight: float = 1.0           # its share of the cost against the other references
    lam: float | None = None      # photometric share (geometric: 1 - lam); None: equal shares
    exposure: tuple[float, float] = (0.0, 0.0)  # (a, b) to start from: obs ~ exp(a) * ref + b


@dataclass
class FrameAlignment:
    T_w2c: Tensor                 # [4, 4] float64 the frame's pose
    exposures: list[tuple[float, float]]  # per reference
    iterations: int
    ok: bool                      # False: too few pixels or a rejected step; T_w2c is then the start


def _pyramid(img: Tensor, levels: int, pool) -> list[Tensor]:
    out = [img]
    for _ in range(levels - 1):
        if min(out[-1].shape[:2]) < 16:
            break
        out.append(pool(out[-1]))
    return out


def _edges(depth: Tensor) -> Tensor:
    edge = torch.zeros_like(depth, dtype=torch.bool)
    edge[:, 1:-1] |= (depth[:, 2:] - depth[:, :-2]).abs() > 2 * DEPTH_EDGE_M
    edge[1:-1, :] |= (depth[2:, :] - depth[:-2, :]).abs() > 2 * DEPTH_EDGE_M
    return edge


def align_frame(refs: list[Reference], obs_rgb: Tensor, obs_depth: Tensor, intrinsics: Intrinsics,
                T_init: Tensor, *, levels: int = 3, iters: int = 10) -> FrameAlignment:
    """The pose (world -> camera) of an observed RGB-D frame aligning it with every
    reference at once: Gauss-Newton over a left update of the pose and one exposure
    (a, b) per reference, coarse to fine. Each reference's photometric and geometric
    residuals are normalised by their own robust scale and Tukey-weighted; its share of
    the normal equations is ``weight`` (times lam / 1 - lam when ``lam`` is given).

    obs_rgb: Tensor    # [H, W, 3] in [0, 1]; every reference has the same size
    obs_depth: Tensor  # [H, W] metres, 0 = none
    T_init: Tensor     # [4, 4] world -> camera start
    """
    dtype = torch.float64
    n_ref = len(refs)
    n_par = 6 + 2 * n_ref
    T = T_init.to(dtype).clone()
    expo = [list(map(float, r.exposure)) for r in refs]
    obs_i = _pyramid(obs_rgb.to(dtype).mean(-1), levels, _pool)
    obs_d = _pyramid(obs_depth.to(dtype), len(obs_i), _pool_depth)
    ref_pyr = []
    for r in refs:
        ri = _pyramid(r.rgb.to(dtype).mean(-1), len(obs_i), _pool)
        rd = _pyramid(torch.where(r.mask, r.depth.to(dtype), torch.zeros((), dtype=dtype)), len(obs_i), _pool_depth)
        if r.lam is None:
            wp, wg = r.weight, r.weight
        else:
            wp, wg = r.weight * float(r.lam), r.weight * float(1.0 - r.lam)
        ref_pyr.append((ri, rd, se3_inverse(r.T_w2c.to(dtype)), wp, wg))
    intr = [intrinsics]
    for lvl in range(1, len(obs_i)):
        intr.append(intr[-1].scaled(obs_i[lvl].shape[1], obs_i[lvl].shape[0]))
    total, ok = 0, True
    for lvl in reversed(range(len(obs_i))):
        K = intr[lvl]
        h, w = obs_i[lvl].shape
        vv, uu = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
        points = []
        for ri, rd, c2w, wp, wg in ref_pyr:
            d = rd[lvl]
            sel = d > 0
            z0 = d[sel]
            X = torch.stack([(uu[sel] - K.cx) / K.fx * z0, (vv[sel] - K.cy) / K.fy * z0, z0], dim=-1)
            points.append((X, ri[lvl][sel], c2w, wp, wg))
        if sum(p[0].shape[0] for p in points) < MIN_PIXELS:
            continue
        Io, Do = obs_i[lvl], obs_d[lvl]
        gIx, gIy = _gradients(Io)
        gDx, gDy = _gradients(Do)
        smooth = ((Do > 0) & ~_edges(Do)).to(dtype)
        stack = torch.stack([Io, gIx, gIy, Do, gDx, gDy, smooth])
        for _ in range(iters):
            total += 1
            H = torch.zeros(n_par, n_par, dtype=dtype)
            g = torch.zeros(n_par, dtype=dtype)
            used = 0
            for k, (X, I_ref, c2w, wp, wg) in enumerate(points):
                if X.shape[0] < MIN_PIXELS:
                    continue
                T_rel = T @ c2w
                Y = X @ T_rel[:3, :3].T + T_rel[:3, 3]
                front = Y[:, 2] > 1e-3
                zc = Y[:, 2].clamp(min=1e-3)
                u = K.fx * Y[:, 0] / zc + K.cx
                v = K.fy * Y[:, 1] / zc + K.cy
                inside = front & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
                if int(inside.sum()) < MIN_PIXELS:
                    continue
                s = _sample(stack, u, v)
                J_uv, J_z, _ = _pose_jacobian(torch.where(front[:, None], Y, X), K.fx, K.fy)
                a, b = expo[k]
                ea = float(np.exp(a))
                # photometric rows
                r_i = (s[0] - (ea * I_ref + b))[inside]
                J_i = torch.zeros(r_i.numel(), n_par, dtype=dtype)
                J_i[:, :6] = (s[1, :, None] * J_uv[:, 0] + s[2, :, None] * J_uv[:, 1])[inside]
                J_i[:, 6 + 2 * k] = (-ea * I_ref)[inside]
                J_i[:, 7 + 2 * k] = -1.0
                s_i = _robust_scale(r_i, INTENSITY_FLOOR)
                zi, Ji = r_i / s_i, J_i / s_i
                wi = _tukey(zi) * wp
                H += (Ji * wi[:, None]).T @ Ji
                g += (Ji * wi[:, None]).T @ zi
                used += r_i.numel()
                # geometric rows: where the four observed neighbours are one surface
                m_z = inside & (s[6] > 0.999)
                if int(m_z.sum()) >= MIN_PIXELS and wg > 0:
                    r_z = (s[3] - Y[:, 2])[m_z]
                    J_zr = torch.zeros(r_z.numel(), n_par, dtype=dtype)
                    J_zr[:, :6] = (s[4, :, None] * J_uv[:, 0] + s[5, :, None] * J_uv[:, 1] - J_z)[m_z]
                    s_z = _robust_scale(r_z, DEPTH_FLOOR_M)
                    zz, Jz = r_z / s_z, J_zr / s_z
                    wz = _tukey(zz) * wg
                    H += (Jz * wz[:, None]).T @ Jz
                    g += (Jz * wz[:, None]).T @ zz
            if used < MIN_PIXELS:
                ok = False
                break
            H = H + DAMPING * torch.diag(H.diagonal().clamp(min=1e-12))  # Marquardt: per unknown
            try:
                delta = -torch.linalg.solve(H, g)
            except RuntimeError:
                ok = False
                break
            if not bool(torch.isfinite(delta).all()) or float(delta[:6].norm()) > MAX_STEP:
                ok = False
                break
            T = se3_exp(delta[:6]) @ T
            for k in range(n_ref):
                expo[k][0] += float(delta[6 + 2 * k])
                expo[k][1] += float(delta[7 + 2 * k])
            if float(delta[:6].norm()) < STEP_TOL:
                break
        if not ok:
            break
    if not ok:
        return FrameAlignment(T_init.to(dtype).clone(), [tuple(r.exposure) for r in refs], total, False)
    return FrameAlignment(T, [(e[0], e[1]) for e in expo], total, True)


def align_rgbd(ref_rgb: Tensor, ref_depth: Tensor, ref_mask: Tensor, obs_rgb: Tensor, obs_depth: Tensor,
               intrinsics: Intrinsics, *, levels: int = 3, iters: int = 10, lam: float = 0.9,
               exposure: tuple[float, float] = (0.0, 0.0), T_init: Tensor | None = None,
               lam_weights: bool = False) -> OdometryResult:
    """The motion ``T`` (reference camera -> observed camera) aligning two RGB-D images:
    :func:`align_frame` with one reference at the origin.

    lam: photometric share when ``lam_weights`` (else equal shares); exposure: (a, b) to
    start from, obs ~ exp(a) * ref + b."""
    ref = Reference(ref_rgb, ref_depth, ref_mask, torch.eye(4, dtype=torch.float64),
                    lam=float(lam) if lam_weights else None, exposure=exposure)
    T0 = torch.eye(4, dtype=torch.float64) if T_init is None else T_init.to(torch.float64)
    res = align_frame([ref], obs_rgb, obs_depth, intrinsics, T0, levels=levels, iters=iters)
    return OdometryResult(res.T_w2c, res.exposures[0], res.iterations, res.ok)
