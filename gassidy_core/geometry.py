"""SO(3) / SE(3) in PyTorch, TUM pose conversion and depth back-projection.

Conventions (used everywhere in Gassidy):

- Quaternions are ``(w, x, y, z)``, scalar first: the order of ``rot_0..rot_3`` in 3DGS
  PLY files and of gsplat. TUM trajectory files store ``qx qy qz qw`` instead; only
  :func:`pose_c2w_from_tum` / :func:`tum_from_pose_c2w` see that order.
- Poses are 4x4 homogeneous matrices. ``T_w2c`` maps world points into the camera
  (``X_c = R X_w + t``), which is what the renderer consumes; trajectories are written
  as camera-to-world ``T_c2w = T_w2c^-1`` (TUM convention).
- Tangent vectors of SE(3) are ``xi = (rho, phi)``: translation part first, rotation
  (axis-angle, radians) second; ``se3_exp(xi) = [[exp(phi^), V(phi) rho], [0, 1]]``.
- A tracking step updates the pose on the LEFT of world-to-camera:
  ``T_w2c <- se3_exp(xi) @ T_w2c`` (:func:`apply_pose_update`), i.e. ``xi`` is a small
  motion expressed in the current camera frame. At ``xi = 0`` the gradient of the
  rendering loss w.r.t. ``xi`` is the camera-frame pose gradient.

All torch functions accept float32 and float64, broadcast over leading dimensions and
are differentiable, including at the identity (small-angle Taylor branches rather than
divisions by zero). Near-zero branches are selected with ``torch.where`` on inputs that
are made safe first, so the unused branch never injects NaN into the gradient.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics

__all__ = [
    "hat",
    "quat_normalize",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "so3_exp",
    "so3_log",
    "se3_exp",
    "se3_log",
    "se3_inverse",
    "apply_pose_update",
    "transform_points",
    "pose_c2w_from_tum",
    "tum_from_pose_c2w",
    "backproject_depth",
    "project_points",
]

# Below this squared angle (rad^2) the Taylor series are used. With the five terms kept
# below, the truncation error at the threshold is ~1e-18: exact in float64, and the
# closed forms above it have no harmful cancellation in float32 (theta >= 0.1 rad).
_SMALL_ANGLE2 = 1e-2


def _series(theta2: Tensor, coeffs: tuple[float, ...]) -> Tensor:
    """sum_k coeffs[k] * theta2**k, evaluated by Horner's rule."""
    out = torch.full_like(theta2, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * theta2 + c
    return out


# sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3 as series in t^2.
_A_COEFFS = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880)
_B_COEFFS = (1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800)
_C_COEFFS = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800)
# (1 - (t/2) cot(t/2)) / t^2, the K^2 coefficient of V^-1.
_D_COEFFS = (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160)


def hat(v: Tensor) -> Tensor:
    """Skew-symmetric matrix: ``hat(v) @ w == cross(v, w)``.

    v: Tensor  # [..., 3]
    returns: Tensor  # [..., 3, 3]
    """
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        -2,
    )


def _vee(m: Tensor) -> Tensor:
    """Inverse of :func:`hat` applied to the skew part of ``m`` [..., 3, 3] -> [..., 3]."""
    return 0.5 * torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )


def _eye(n: int, like: Tensor) -> Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


# ----------------------------------------------------------------------------- quaternions


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Unit quaternion of the same rotation.

    q: Tensor  # [..., 4] (w, x, y, z); a zero quaternion stays zero (no NaN)
    returns: Tensor  # [..., 4]
    """
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrix of a quaternion; ``q`` need not be unit length (normalised first,
    as 3DGS optimises unnormalised quaternions).

    q: Tensor  # [..., 4] (w, x, y, z)
    returns: Tensor  # [..., 3, 3]
    """
    w, x, y, z = quat_normalize(q).unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def gaussian_covariances(quats: Tensor, log_scales: Tensor) -> Tensor:
    """World covariances ``R S Sᵀ Rᵀ`` of 3D Gaussians (the 3DGS parameterisation).

    quats: Tensor       # [N, 4] (w, x, y, z), any norm > 0
    log_scales: Tensor  # [N, 3] log of the standard deviations along the rotated axes
    returns: Tensor     # [N, 3, 3] symmetric positive definite
    """
    M = quat_to_rotmat(quats) * torch.exp(log_scales)[:, None, :]   # R S
    return M @ M.transpose(-1, -2)


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Unit quaternion of a rotation matrix, with ``w >= 0``.

    Shepperd's method: of the four algebraically equal formulas, each element uses the one
    whose divisor (``4 * |q_i|``) is largest, so there is no cancellation anywhere,
    including at 180 degrees where ``w`` vanishes.

    R: Tensor  # [..., 3, 3]
    returns: Tensor  # [..., 4] (w, x, y, z)
    """
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z.
    q2x4 = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )
    positive = q2x4 > 0
    # sqrt with a zero (not infinite) derivative at 0, so unused candidates stay NaN-free.
    q_abs = torch.where(positive, torch.sqrt(torch.where(positive, q2x4, torch.ones_like(q2x4))), 0.0)
    d21, d12 = R[..., 2, 1], R[..., 1, 2]
    d02, d20 = R[..., 0, 2], R[..., 2, 0]
    d10, d01 = R[..., 1, 0], R[..., 0, 1]
    # Row i: 2 |q_i| * q, computed from the formulas that divide by q_i.
    candidates = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, d21 - d12, d02 - d20, d10 - d01], -1),
            torch.stack([d21 - d12, q_abs[..., 1] ** 2, d10 + d01, d02 + d20], -1),
            torch.stack([d02 - d20, d10 + d01, q_abs[..., 2] ** 2, d21 + d12], -1),
            torch.stack([d10 - d01, d20 + d02, d21 + d12, q_abs[..., 3] ** 2], -1),
        ],
        -2,
    ) / (2.0 * q_abs[..., :, None].clamp_min(0.1))  # the chosen row has q_abs >= 1; the clamp only
    # keeps the discarded rows finite (their values never reach the output)
    best = q_abs.argmax(dim=-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = quat_normalize(q)
    return torch.where(q[..., :1] < 0, -q, q)


# ----------------------------------------------------------------------------- SO(3)


def _safe_theta(theta2: Tensor) -> tuple[Tensor, Tensor]:
    """(small mask, theta) with theta computed from a value that is never 0, so that
    sqrt's infinite derivative at 0 cannot reach the gradient through torch.where."""
    small = theta2 < _SMALL_ANGLE2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    return small, theta


def _so3_coeffs(phi: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """theta^2 and A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3 of |phi|,
    each of shape [..., 1, 1] for broadcasting against matrices."""
    theta2 = (phi * phi).sum(-1)
    small, theta = _safe_theta(theta2)
    half = 0.5 * theta
    a = torch.where(small, _series(theta2, _A_COEFFS), torch.sin(theta) / theta)
    # 2 sin^2(t/2) / t^2 instead of (1 - cos t) / t^2: no cancellation in float32.
    b = torch.where(small, _series(theta2, _B_COEFFS), 0.5 * (torch.sin(half) / half) ** 2)
    # theta (never 0) rather than theta2 in the divisor: the discarded branch must stay
    # finite too, or its NaN reaches the gradient at phi = 0.
    c = torch.where(small, _series(theta2, _C_COEFFS), (theta - torch.sin(theta)) / (theta * theta * theta))
    e = lambda t: t[..., None, None]  # noqa: E731
    return e(theta2), e(a), e(b), e(c)


def so3_exp(phi: Tensor) -> Tensor:
    """Rotation matrix of an axis-angle vector (Rodrigues' formula).

    phi: Tensor  # [..., 3] axis * angle (radians)
    returns: Tensor  # [..., 3, 3]
    """
    _, a, b, _ = _so3_coeffs(phi)
    K = hat(phi)
    return _eye(3, phi) + a * K + b * (K @ K)


def so3_log(R: Tensor) -> Tensor:
    """Axis-angle vector of a rotation matrix, angle in [0, pi].

    Three regimes: near the identity a series in sin^2(theta) (no 0/0); in general
    ``theta / sin(theta) * vee(R)``; near pi, where sin(theta) -> 0 makes the skew part
    useless, the axis comes from the symmetric part ``(R + R^T)/2 - cos(theta) I =
    (1 - cos theta) a a^T`` and only its sign from the skew part.

    R: Tensor  # [..., 3, 3]
    returns: Tensor  # [..., 3]
    """
    v = _vee(R)  # sin(theta) * axis
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5).clamp(-1.0, 1.0)
    sin2 = (v * v).sum(-1)
    near_pi = cos < -0.7
    small = (sin2 < _SMALL_ANGLE2) & ~near_pi
    general = ~(small | near_pi)

    # asin(s)/s = 1 + s^2/6 + 3 s^4/40 + 5 s^6/112 + 35 s^8/1152
    ratio_small = _series(sin2, (1.0, 1 / 6, 3 / 40, 5 / 112, 35 / 1152))
    sin_safe = torch.sqrt(torch.where(general, sin2, torch.ones_like(sin2)))
    theta = torch.atan2(sin_safe, cos)  # atan2, not acos: well conditioned at every angle
    ratio = torch.where(small, ratio_small, theta / sin_safe)
    phi_regular = v * ratio[..., None]

    # Near pi: a a^T from the symmetric part; take the best-conditioned column.
    one_minus_cos = torch.where(near_pi, 1.0 - cos, torch.ones_like(cos))
    sym = 0.5 * (R + R.transpose(-1, -2)) - cos[..., None, None] * _eye(3, R)
    aat = sym / one_minus_cos[..., None, None]
    diag = torch.diagonal(aat, dim1=-2, dim2=-1)
    k = diag.argmax(-1)
    col = torch.gather(aat, -1, k[..., None, None].expand(*k.shape, 3, 1)).squeeze(-1)
    d_k = torch.gather(diag, -1, k[..., None]).clamp_min(torch.finfo(R.dtype).tiny)
    axis = col / torch.sqrt(d_k)
    # The skew part is sin(theta) * axis with sin(theta) >= 0: it fixes the axis sign
    # (at exactly pi it is zero and both signs describe the same rotation).
    sign = torch.where((axis * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    sin_pi = torch.sqrt(torch.where(near_pi, sin2, torch.ones_like(sin2)).clamp_min(torch.finfo(R.dtype).tiny))
    theta_pi = torch.atan2(sin_pi, cos)
    phi_pi = sign * axis * theta_pi[..., None]

    return torch.where(near_pi[..., None], phi_pi, phi_regular)


# ----------------------------------------------------------------------------- SE(3)


def se3_exp(xi: Tensor) -> Tensor:
    """Homogeneous transform of a tangent vector ``xi = (rho, phi)``.

    ``T = [[exp(phi^), V rho], [0, 1]]`` with the left Jacobian
    ``V = I + B K + C K^2`` (K = phi^), so that a pure translation maps to itself.

    xi: Tensor  # [..., 6] (rho [3] translation part, phi [3] rotation part)
    returns: Tensor  # [..., 4, 4]
    """
    rho, phi = xi[..., :3], xi[..., 3:]
    _, a, b, c = _so3_coeffs(phi)
    K = hat(phi)
    K2 = K @ K
    eye = _eye(3, xi)
    R = eye + a * K + b * K2
    V = eye + b * K + c * K2
    t = (V @ rho[..., None])[..., 0]
    return _compose(R, t)


def se3_exp_np(xi: np.ndarray) -> np.ndarray:
    """:func:`se3_exp` of one tangent vector in numpy float64 (the tracker's per-iteration
    pose, where torch's per-op cost on 3x3 matrices is most of the time).

    xi: np.ndarray  # [6] (rho, phi)
    returns: np.ndarray  # [4, 4] float64
    """
    x = np.asarray(xi, dtype=np.float64)
    rho, phi = x[:3], x[3:]
    theta2 = float(phi @ phi)
    if theta2 < 1e-8:  # Taylor to the theta^2 term: the next ones are below 1e-17
        a, b, c = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0
    else:
        theta = np.sqrt(theta2)
        a = np.sin(theta) / theta
        b = 0.5 * (np.sin(0.5 * theta) / (0.5 * theta)) ** 2
        c = (theta - np.sin(theta)) / (theta2 * theta)
    K = _skew_np(phi)
    K2 = K @ K
    T = np.eye(4)
    T[:3, :3] += a * K + b * K2
    T[:3, 3] = rho + b * (K @ rho) + c * (K2 @ rho)
    return T


def _skew_np(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def se3_pose_gradient(grad_T, T, xi) -> np.ndarray:
    """dL/d xi of ``L(se3_exp(xi) @ T_start)`` where ``T = se3_exp(xi) @ T_start``, from dL/dT.

    grad_T  # [4, 4] dL/dT (the bottom row is ignored); array or tensor
    T       # [4, 4] the pose at xi
    xi      # [6] (rho, phi)
    returns: np.ndarray  # [6], float64

    Without autograd, in numpy (the tracker asks for it every iteration; on 3x3 and 6x6
    matrices torch's per-op cost is most of the time). First the gradient of a left
    update ``exp(eps) @ T`` at eps = 0: to first order that adds
    ``[[phi^ R, phi^ t + rho], [0, 0]]``, so dL/d rho is the translation column's gradient
    and dL/d phi the axial part of ``M = G_R R^T + g_t t^T``. Then
    ``exp(xi + d) = exp(J(xi) d) exp(xi)`` with the left Jacobian
    ``J = sum_n ad(xi)^n / (n + 1)!`` (ad = [[phi^, rho^], [0, phi^]]) gives
    dL/d xi = J^T (dL/d eps).
    """
    G = _as_np(grad_T)[:3]
    Tn = _as_np(T)
    M = G[:, :3] @ Tn[:3, :3].T + np.outer(G[:, 3], Tn[:3, 3])
    g_eps = np.concatenate([G[:, 3], [M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]]])
    x = _as_np(xi)
    ad = np.zeros((6, 6))
    ad[:3, :3] = ad[3:, 3:] = _skew_np(x[3:])
    ad[:3, 3:] = _skew_np(x[:3])
    # The series converges like |xi|^n / (n + 1)!; tracking's |xi| stays well below 1.
    J, term = np.eye(6), np.eye(6)
    for n in range(1, 20):
        term = term @ ad / (n + 1)
        J += term
        if np.abs(term).max() < 1e-17:
            break
    return J.T @ g_eps


def _as_np(a) -> np.ndarray:
    """float64 numpy view of an array or a (detached) tensor."""
    return (a.detach().numpy() if isinstance(a, Tensor) else np.asarray(a)).astype(np.float64, copy=False)


def _compose(R: Tensor, t: Tensor) -> Tensor:
    """[..., 3, 3], [..., 3] -> [..., 4, 4]."""
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom = torch.cat([bottom[..., :3], torch.ones_like(bottom[..., 3:])], -1)
    return torch.cat([top, bottom], -2)


def se3_log(T: Tensor) -> Tensor:
    """Tangent vector of a homogeneous transform; inverse of :func:`se3_exp`.

    ``rho = V^-1 t`` with ``V^-1 = I - K/2 + D K^2``,
    ``D = (1 - (theta/2) cot(theta/2)) / theta^2``.

    T: Tensor  # [..., 4, 4]
    returns: Tensor  # [..., 6] (rho, phi)
    """
    R, t = T[..., :3, :3], T[..., :3, 3]
    phi = so3_log(R)
    theta2 = (phi * phi).sum(-1)
    small, theta = _safe_theta(theta2)
    half = 0.5 * theta
    d = torch.where(small, _series(theta2, _D_COEFFS), (1.0 - half * torch.cos(half) / torch.sin(half)) / theta2)
    K = hat(phi)
    V_inv = _eye(3, T) - 0.5 * K + d[..., None, None] * (K @ K)
    rho = (V_inv @ t[..., None])[..., 0]
    return torch.cat([rho, phi], -1)


def nearest_rigid(T: Tensor) -> Tensor:
    """``T`` with its 3x3 block replaced by the nearest rotation (the polar factor, via
    SVD; a reflection is flipped to a rotation); the translation column is kept.

    Products of poses drift off SO(3) in floating point, and :func:`se3_inverse` (a
    transpose) then amplifies the drift every time a pose is derived from the last two,
    as a constant-velocity guess does: measured ~2.4x per frame, from 1e-16 to 0.17 of
    R R^T - I in 42 frames of TUM fr1/rpy, when tracking ran away.

    T: Tensor  # [..., 4, 4]
    """
    R = T[..., :3, :3]
    U, _, Vh = torch.linalg.svd(R)
    d = torch.linalg.det(U @ Vh)
    D = torch.ones_like(T[..., 0, :3])
    D[..., 2] = torch.sign(d)
    R_rigid = (U * D[..., None, :]) @ Vh
    return _compose(R_rigid, T[..., :3, 3])


def se3_inverse(T: Tensor) -> Tensor:
    """Inverse of a rigid transform without a general matrix inverse.

    T: Tensor  # [..., 4, 4]
    returns: Tensor  # [..., 4, 4]
    """
    R_t = T[..., :3, :3].transpose(-1, -2)
    t = T[..., :3, 3]
    return _compose(R_t, -(R_t @ t[..., None])[..., 0])


def apply_pose_update(T_w2c: Tensor, xi: Tensor) -> Tensor:
    """Left update of a world-to-camera pose: ``se3_exp(xi) @ T_w2c``.

    T_w2c: Tensor  # [..., 4, 4]
    xi: Tensor  # [..., 6] (rho, phi), a motion in the current camera frame
    returns: Tensor  # [..., 4, 4]
    """
    return se3_exp(xi.to(T_w2c.dtype)) @ T_w2c


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply a rigid transform to points.

    T: Tensor  # [..., 4, 4]
    points: Tensor  # [..., N, 3]
    returns: Tensor  # [..., N, 3]
    """
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


# ----------------------------------------------------------------------------- TUM format


def pose_c2w_from_tum(tx: float, ty: float, tz: float, qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Camera-to-world 4x4 (float64) from one TUM trajectory line's values
    (``timestamp tx ty tz qx qy qz qw``, quaternion scalar last)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"TUM pose has an invalid quaternion (qx, qy, qz, qw) = {(qx, qy, qz, qw)}")
    T = np.eye(4)
    T[:3, :3] = quat_to_rotmat(torch.from_numpy(q)).numpy()
    T[:3, 3] = (tx, ty, tz)
    return T


def tum_from_pose_c2w(T_c2w: np.ndarray | Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(t [3], q_xyzw [4]) of a camera-to-world pose, float64, with ``qw >= 0``."""
    if isinstance(T_c2w, Tensor):
        T = T_c2w.detach().cpu().to(torch.float64)
    else:
        T = torch.from_numpy(np.asarray(T_c2w, dtype=np.float64))
    if T.shape != (4, 4):
        raise ValueError(f"expected a 4x4 pose, got shape {tuple(T.shape)}")
    w, x, y, z = rotmat_to_quat(T[:3, :3]).tolist()
    return T[:3, 3].numpy().copy(), np.array([x, y, z, w])


# ----------------------------------------------------------------------------- depth


def _pixel_grid(intrinsics: Intrinsics, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Normalised image coordinates ((u - cx) / fx, (v - cy) / fy) of every pixel, [H, W] each."""
    u = torch.arange(intrinsics.width, dtype=dtype, device=device)
    v = torch.arange(intrinsics.height, dtype=dtype, device=device)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return (uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy


def backproject_depth(depth_m: Tensor | np.ndarray, intrinsics: Intrinsics) -> tuple[Tensor, Tensor]:
    """Camera-frame 3D point of every pixel (row-major order) and which are valid.

    Pixel centres follow :mod:`gassidy_core.camera`: column ``u`` is at ``x = u``. Invalid
    pixels (depth <= 0 or not finite) get the point (0, 0, 0), so that no NaN leaks into
    whatever the caller computes before applying the mask.

    depth_m: Tensor | np.ndarray  # [H, W] metres; a numpy array gives CPU tensors
    returns: (points_cam: Tensor  # [H*W, 3], same dtype/device as depth (float32 for ints)
              valid: Tensor  # [H*W] bool)
    """
    depth = torch.as_tensor(depth_m)
    if not depth.is_floating_point():
        depth = depth.float()
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth map of shape {tuple(depth.shape)} does not match the intrinsics' "
            f"{intrinsics.height}x{intrinsics.width} (H x W)"
        )
    valid = torch.isfinite(depth) & (depth > 0)
    z = torch.where(valid, depth, torch.zeros_like(depth))
    xn, yn = _pixel_grid(intrinsics, depth.dtype, depth.device)
    points = torch.stack([xn * z, yn * z, z], -1).reshape(-1, 3)
    return points, valid.reshape(-1)


def project_points(points_cam: Tensor, intrinsics: Intrinsics) -> tuple[Tensor, Tensor]:
    """Pinhole projection of camera-frame points (no culling; z <= 0 gives inf/garbage uv).

    points_cam: Tensor  # [..., 3]
    returns: (uv: Tensor  # [..., 2] pixel coordinates, centre of column u at x = u
              depth: Tensor  # [..., ] z in metres)
    """
    x, y, z = points_cam.unbind(-1)
    u = intrinsics.fx * x / z + intrinsics.cx
    v = intrinsics.fy * y / z + intrinsics.cy
    return torch.stack([u, v], -1), z
