"""Absolute trajectory error (ATE) as the TUM RGB-D benchmark and `evo` compute it.

TUM files hold one pose per line, ``timestamp tx ty tz qx qy qz qw`` (camera-to-world,
quaternion scalar last), with ``#`` comments. Estimate and ground truth are associated by
timestamp (each pose used at most once, nearest first, within ``max_dt``, as TUM's
``associate.py``), the estimate's positions are aligned to the ground truth's by the
SE(3) Umeyama fit (rotation + translation, no scale) and the residual distances give the
statistics. ``tests/test_eval.py`` holds these numbers against evo's own API.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gassidy_core.errors import DatasetError

MIN_PAIRS = 3  # a rigid alignment in 3D is not determined by fewer points
TUM_LINE_FORMAT = "timestamp tx ty tz qx qy qz qw"


@dataclass(frozen=True)
class Trajectory:
    """Timestamped camera-to-world poses; ``name`` (usually the file) appears in errors."""

    timestamps: np.ndarray   # [N] float64 seconds
    poses_c2w: np.ndarray    # [N, 4, 4] float64
    name: str = "trajectory"

    def __post_init__(self) -> None:
        ts = np.asarray(self.timestamps, dtype=np.float64)
        poses = np.asarray(self.poses_c2w, dtype=np.float64)
        if ts.ndim != 1 or poses.shape != (ts.shape[0], 4, 4):
            raise ValueError(f"{self.name}: timestamps must be [N] and poses_c2w [N, 4, 4], "
                             f"got {ts.shape} and {poses.shape}")
        object.__setattr__(self, "timestamps", ts)
        object.__setattr__(self, "poses_c2w", poses)

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def positions_m(self) -> np.ndarray:  # [N, 3]
        return self.poses_c2w[:, :3, 3]


@dataclass(frozen=True)
class AteResult:
    """ATE statistics in cm over the associated pairs (``np.std``: population std)."""

    rmse_cm: float
    std_cm: float
    mean_cm: float
    median_cm: float
    max_cm: float
    pairs: int
    aligned_est: Trajectory     # every estimated pose (not only the paired ones), aligned
    errors_cm: np.ndarray       # [pairs] per-pair position error
    est_index: np.ndarray       # [pairs] int: index into the estimate
    gt_index: np.ndarray        # [pairs] int: index into the ground truth
    alignment: np.ndarray       # [4, 4] T applied on the left of every estimated pose

    def to_dict(self) -> dict:
        """The JSON summary (`gassidy eval --json`)."""
        return {"ate_rmse_cm": self.rmse_cm, "ate_std_cm": self.std_cm, "ate_mean_cm": self.mean_cm,
                "ate_median_cm": self.median_cm, "ate_max_cm": self.max_cm, "pairs": self.pairs}


# ----------------------------------------------------------------------------- reading


def _parse_tum_line(path: Path, lineno: int, line: str) -> list[float]:
    # TUM's own tools also accept commas and tabs as separators
    fields = line.replace(",", " ").split()
    if len(fields) != 8:
        raise DatasetError(f"{path}:{lineno}: expected 8 numbers '{TUM_LINE_FORMAT}', "
                           f"got {len(fields)}: {line.strip()!r}")
    try:
        values = [float(f) for f in fields]
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: not a number in {line.strip()!r} "
                           f"(expected '{TUM_LINE_FORMAT}')") from None
    if not all(np.isfinite(values)):
        raise DatasetError(f"{path}:{lineno}: non-finite value in {line.strip()!r}")
    if np.linalg.norm(values[4:8]) < 1e-12:
        raise DatasetError(f"{path}:{lineno}: zero quaternion (qx qy qz qw) in {line.strip()!r}")
    return values


def load_tum_trajectory(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file; quaternions are normalised.

    Raises DatasetError naming the file (and line) when it is missing, unreadable, has a
    malformed line or holds no pose.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: trajectory file not found"
                           + (" (it is a folder)" if path.is_dir() else ""))
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read trajectory file: {exc}") from None
    rows = [_parse_tum_line(path, lineno, line)
            for lineno, line in enumerate(text.splitlines(), start=1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise DatasetError(f"{path}: no poses (expected lines '{TUM_LINE_FORMAT}')")
    data = np.array(rows, dtype=np.float64)  # [N, 8]
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()  # scipy: (x, y, z, w)
    poses[:, :3, 3] = data[:, 1:4]
    return Trajectory(data[:, 0], poses, str(path))


# ----------------------------------------------------------------------------- association


def associate(est_timestamps: np.ndarray, gt_timestamps: np.ndarray,
              max_dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (est index [P], gt index [P]) of timestamps closer than ``max_dt`` seconds.

    TUM ``associate.py`` semantics (the loaders' :func:`gassidy_core.data.tum.associate`,
    one implementation for both): the closest pairs first, each pose of either side used
    at most once. Sorted by estimate index.
    """
    from gassidy_core.data.tum import associate as tum_associate

    pairs = tum_associate(np.asarray(est_timestamps, dtype=np.float64), np.asarray(gt_timestamps, dtype=np.float64),
                          max_difference=max_dt)
    if not pairs:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    est_idx, gt_idx = (np.asarray(v, dtype=np.int64) for v in zip(*sorted(pairs)))
    return est_idx, gt_idx


# ----------------------------------------------------------------------------- alignment


def umeyama_rigid(src_m: np.ndarray, dst_m: np.ndarray) -> np.ndarray:
    """[4, 4] T = (R, t) minimising sum ||dst - (R src + t)||^2 (Umeyama 1991, no scale).

    src_m, dst_m: [N, 3] corresponding points, N >= 3.
    """
    src = np.asarray(src_m, dtype=np.float64)
    dst = np.asarray(dst_m, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < MIN_PAIRS:
        raise ValueError(f"umeyama_rigid needs two [N>=3, 3] point sets, got {src.shape} and {dst.shape}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    cov = (dst - mu_dst).T @ (src - mu_src) / src.shape[0]  # [3, 3]
    U, _, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # the best orthogonal fit is a reflection
        S[2, 2] = -1.0
    T = np.eye(4)
    T[:3, :3] = U @ S @ Vt
    T[:3, 3] = mu_dst - T[:3, :3] @ mu_src
    return T


def _residuals_m(src_m: np.ndarray, dst_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(alignment [4, 4], per-point distance after it [N])."""
    T = umeyama_rigid(src_m, dst_m)
    aligned = src_m @ T[:3, :3].T + T[:3, 3]
    return T, np.linalg.norm(dst_m - aligned, axis=1)


# ----------------------------------------------------------------------------- ATE


def _span(traj: Trajectory) -> str:
    if len(traj) == 0:
        return "no poses"
    return f"{len(traj)} poses, t = {traj.timestamps.min():.3f}..{traj.timestamps.max():.3f} s"


def compute_ate(gt: Trajectory, est: Trajectory, max_dt: float = 0.02) -> AteResult:
    """ATE of ``est`` against ``gt`` after SE(3) Umeyama alignment (no scale).

    Raises DatasetError naming both trajectories when fewer than 3 timestamps associate.
    """
    if not max_dt > 0:
        raise ValueError(f"max_dt must be > 0 seconds, got {max_dt}")
    est_idx, gt_idx = associate(est.timestamps, gt.timestamps, max_dt)
    if est_idx.shape[0] < MIN_PAIRS:
        raise DatasetError(
            f"only {est_idx.shape[0]} timestamps of the estimate {est.name} ({_span(est)}) match the "
            f"ground truth {gt.name} ({_span(gt)}) within {max_dt} s; ATE needs at least {MIN_PAIRS} "
            f"(are both files in seconds on the same clock?)")
    T, err_m = _residuals_m(est.positions_m[est_idx], gt.positions_m[gt_idx])
    err_cm = err_m * 100.0
    aligned = Trajectory(est.timestamps.copy(), T[None] @ est.poses_c2w, f"{est.name} (aligned)")
    return AteResult(
        rmse_cm=float(np.sqrt(np.mean(err_cm ** 2))), std_cm=float(np.std(err_cm)),
        mean_cm=float(np.mean(err_cm)), median_cm=float(np.median(err_cm)), max_cm=float(np.max(err_cm)),
        pairs=int(err_cm.shape[0]), aligned_est=aligned, errors_cm=err_cm,
        est_index=est_idx, gt_index=gt_idx, alignment=T)


def ate_so_far(est_timestamps: np.ndarray, est_poses: np.ndarray, gt: Trajectory,
               max_dt: float = 0.02) -> float | None:
    """ATE RMSE in cm of the poses estimated so far, or None while fewer than 3 associate.

    est_timestamps: [N] seconds; est_poses: [N, 4, 4] camera-to-world (or [N, 3] positions).
    Cheap (one association + one 3x3 SVD) so that a progress bar can call it every few frames.
    """
    ts = np.asarray(est_timestamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(est_poses, dtype=np.float64)
    positions = poses[:, :3, 3] if poses.ndim == 3 else poses
    if positions.shape != (ts.shape[0], 3):
        raise ValueError(f"est_poses must be [N, 4, 4] or [N, 3] for N = {ts.shape[0]} timestamps, "
                         f"got {poses.shape}")
    est_idx, gt_idx = associate(ts, gt.timestamps, max_dt)
    if est_idx.shape[0] < MIN_PAIRS:
        return None
    _, err_m = _residuals_m(positions[est_idx], gt.positions_m[gt_idx])
    return float(np.sqrt(np.mean(err_m ** 2)) * 100.0)
