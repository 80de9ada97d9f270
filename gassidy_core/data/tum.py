"""TUM RGB-D layout: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, ``rgb/``, ``depth/``.

Also read by this loader: a folder with a ready ``associations.txt`` (``t_rgb rgb/x.png
t_depth depth/y.png``) instead of rgb.txt/depth.txt, and a *generic* folder in the same
layout whose camera is given by ``intrinsics.json`` / ``intrinsics.yaml`` (the synthetic
sequences are written that way).

File formats: https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats (TUM RGB-D
benchmark, Sturm et al., IROS 2012).
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.errors import DatasetError
from gassidy_core.data.base import Dataset, Trajectory
from gassidy_core.data.frame import Frame

log = logging.getLogger("gassidy.data")

TUM_DOWNLOAD_URL = "https://cvg.cit.tum.de/data/datasets/rgbd-dataset/download"
EXPECTED_LAYOUT = ("rgb.txt, depth.txt, groundtruth.txt (optional), rgb/, depth/ "
                   "(or associations.txt instead of rgb.txt + depth.txt)")
DEFAULT_DEPTH_SCALE = 5000.0     # TUM: 5000 raw units = 1 m
ASSOC_MAX_DT_S = 0.02            # associate.py's default --max_difference
GT_MAX_DT_S = 0.02

# TUM's published calibration of the Kinect colour cameras (OpenCV k1 k2 p1 p2 k3), from
# https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats ("Intrinsic Camera
# Calibration of the Kinect"). freiburg3 images are already undistorted by TUM.
TUM_INTRINSICS = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480,
                            (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480,
                            (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}

INTRINSICS_FILES = ("intrinsics.json", "intrinsics.yaml", "intrinsics.yml")
_INTRINSICS_KEYS = "fx, fy, cx, cy, width, height; optional distortion (k1 k2 p1 p2 k3), depth_scale"


# ---------------------------------------------------------------------------------------
# index files
# ---------------------------------------------------------------------------------------
def _read_rows(path: Path, min_cols: int, form: str) -> list[tuple[int, list[str]]]:
    """Non-comment rows of a TUM text file as (1-based line number, fields)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) < min_cols:
            raise DatasetError(f"{path} line {n}: expected '{form}', got {line!r}")
        rows.append((n, fields))
    if not rows:
        raise DatasetError(f"{path}: no entries (empty or only '#' comments); expected lines '{form}'")
    return rows


def _stamp(path: Path, n: int, field: str) -> float:
    try:
        t = float(field)
    except ValueError:
        t = math.nan
    if not math.isfinite(t):
        raise DatasetError(f"{path} line {n}: timestamp {field!r} is not a number")
    return t


def read_file_list(path: Path) -> list[tuple[float, str]]:
    """``rgb.txt`` / ``depth.txt``: (timestamp, file path relative to the folder)."""
    path = Path(path)
    out, seen = [], {}
    for n, f in _read_rows(path, 2, "timestamp filename"):
        t = _stamp(path, n, f[0])
        if t in seen:
            raise DatasetError(f"{path} line {n}: timestamp {f[0]} repeats line {seen[t]}")
        seen[t] = n
        out.append((t, f[1]))
    return out


def read_associations(path: Path) -> list[tuple[float, str, float, str]]:
    """``associations.txt``: (t_rgb, rgb path, t_depth, depth path). A file written the other
    way round (depth columns first, as some tools do) is recognised by its paths."""
    path = Path(path)
    out = []
    for n, f in _read_rows(path, 4, "t_rgb rgb/x.png t_depth depth/y.png"):
        t1, p1, t2, p2 = _stamp(path, n, f[0]), f[1], _stamp(path, n, f[2]), f[3]
        if "depth" in Path(p1).parts[0].lower() and "rgb" in Path(p2).parts[0].lower():
            t1, p1, t2, p2 = t2, p2, t1, p1
        out.append((t1, p1, t2, p2))
    return out


def associate(first: Sequence[float], second: Sequence[float],
              max_difference: float = ASSOC_MAX_DT_S, offset: float = 0.0) -> list[tuple[int, int]]:
    """Pair two timestamp lists exactly as TUM's ``associate.py`` does.

    Every pair with ``|a - (b + offset)| < max_difference`` is a candidate; candidates are
    taken greedily in order of (|Δt|, a, b), each timestamp used at most once. Returns index
    pairs ``(i, j)`` into ``first`` / ``second``, sorted by ``first[i]``.
    """
    a = np.asarray(first, dtype=np.float64)
    b = np.asarray(second, dtype=np.float64)
    if a.size == 0 or b.size == 0:
        return []
    order = np.argsort(b, kind="stable")
    bs = b[order] + offset
    lo = np.clip(np.searchsorted(bs, a - max_difference, side="left") - 1, 0, bs.size)
    hi = np.clip(np.searchsorted(bs, a + max_difference, side="right") + 1, 0, bs.size)
    ci, cj = [], []
    for i in range(a.size):
        ks = np.arange(lo[i], hi[i])
        ci.append(np.full(ks.size, i))
        cj.append(order[ks])
    ci = np.concatenate(ci)
    cj = np.concatenate(cj)
    diff = np.abs(a[ci] - (b[cj] + offset))
    keep = diff < max_difference
    ci, cj, diff = ci[keep], cj[keep], diff[keep]
    rank = np.lexsort((b[cj], a[ci], diff))       # sort by diff, then a, then b
    used_a = np.zeros(a.size, bool)
    used_b = np.zeros(b.size, bool)
    matches = []
    for k in rank:
        i, j = int(ci[k]), int(cj[k])
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            matches.append((i, j))
    matches.sort(key=lambda ij: (a[ij[0]], ij[0]))
    return matches


def _first_unpaired(rgb: list[tuple[float, str]], depth: list[tuple[float, str]],
                    pairs: list[tuple[int, int]]) -> str:
    """' (first: rgb <t> <file>, depth <t> <file>)' naming the earliest entry of each list
    left without a partner, so that the user can find the gap."""
    parts = []
    for name, entries, used in (("rgb", rgb, {i for i, _ in pairs}), ("depth", depth, {j for _, j in pairs})):
        lone = [k for k in range(len(entries)) if k not in used]
        if lone:
            t, f = entries[min(lone, key=lambda k: entries[k][0])]
            parts.append(f"{name} {t:.6f} {f}")
    return f" (first: {', '.join(parts)})" if parts else ""


# ---------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------
def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (x, y, z, w), shortest arc."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:                      # nearly parallel: lerp is exact to ~1e-7 and stable
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(d, 1.0))
    s = math.sin(theta)
    return (math.sin((1 - alpha) * theta) * q0 + math.sin(alpha * theta) * q1) / s


def tum_pose_to_matrix(t_xyz, q_xyzw) -> np.ndarray:
    """4x4 camera-to-world from TUM's ``tx ty tz qx qy qz qw``."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q_xyzw)
    T[:3, 3] = t_xyz
    return T


def read_groundtruth(path: Path) -> Trajectory:
    """``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``) as camera-to-world poses,
    sorted by time."""
    path = Path(path)
    stamps, poses = [], []
    for n, f in _read_rows(path, 8, "timestamp tx ty tz qx qy qz qw"):
        try:
            v = np.array([float(x) for x in f[:8]])
        except ValueError:
            raise DatasetError(f"{path} line {n}: expected 8 numbers "
                               f"'timestamp tx ty tz qx qy qz qw', got {' '.join(f)!r}") from None
        if not np.all(np.isfinite(v)):
            raise DatasetError(f"{path} line {n}: non-finite value in {' '.join(f[:8])!r}")
        qn = np.linalg.norm(v[4:8])
        if qn < 1e-6:
            raise DatasetError(f"{path} line {n}: quaternion (qx qy qz qw) has zero length")
        stamps.append(v[0])
        poses.append(tum_pose_to_matrix(v[1:4], v[4:8] / qn))
    ts = np.array(stamps)
    order = np.argsort(ts, kind="stable")
    return Trajectory(ts[order], np.stack(poses)[order])


class PoseLookup:
    """Ground-truth pose at an arbitrary timestamp.

    Rule: if the two GT poses bracketing ``t`` are each less than ``max_dt`` away, the pose
    is interpolated between them (translation linearly, rotation by slerp); otherwise the
    nearest GT pose is used if it is less than ``max_dt`` away; otherwise there is none
    (None). A GT pose at exactly ``t`` is returned as is.
    """

    def __init__(self, trajectory: Trajectory, max_dt: float = GT_MAX_DT_S) -> None:
        self.trajectory = trajectory
        self.max_dt = float(max_dt)
        self._quats = np.stack([matrix_to_quat(T[:3, :3]) for T in trajectory.poses_c2w])

    def __call__(self, t: float) -> np.ndarray | None:
        ts, poses = self.trajectory.timestamps, self.trajectory.poses_c2w
        n = ts.size
        k = int(np.searchsorted(ts, t, side="left"))
        if k < n and ts[k] == t:
            return poses[k].copy()
        lo, hi = k - 1, k
        if lo >= 0 and hi < n and t - ts[lo] < self.max_dt and ts[hi] - t < self.max_dt:
            alpha = (t - ts[lo]) / (ts[hi] - ts[lo])
            T = np.eye(4)
            T[:3, :3] = quat_to_matrix(slerp(self._quats[lo], self._quats[hi], alpha))
            T[:3, 3] = (1 - alpha) * poses[lo][:3, 3] + alpha * poses[hi][:3, 3]
            return T
        near = [j for j in (lo, hi) if 0 <= j < n]
        if near:
            j = min(near, key=lambda j: abs(ts[j] - t))
            if abs(ts[j] - t) < self.max_dt:
                return poses[j].copy()
        return None


# ---------------------------------------------------------------------------------------
# intrinsics
# ---------------------------------------------------------------------------------------
def read_intrinsics_file(path: Path) -> tuple[Intrinsics, float | None]:
    """``intrinsics.json`` / ``.yaml``: keys fx, fy, cx, cy, width, height, optional
    distortion (5 numbers, OpenCV k1 k2 p1 p2 k3) and depth_scale. Returns the intrinsics
    and the depth scale (None when absent)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        if path.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml
            data = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - any parse failure is the file's problem
        raise DatasetError(f"{path}: cannot be parsed ({exc}); expected keys {_INTRINSICS_KEYS}") from exc
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a mapping with keys {_INTRINSICS_KEYS}")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
    if missing:
        raise DatasetError(f"{path}: missing key(s) {', '.join(missing)}; expected keys {_INTRINSICS_KEYS}")
    try:
        dist = tuple(float(x) for x in data.get("distortion") or (0.0,) * 5)
        if len(dist) != 5:
            raise ValueError(f"distortion must hold 5 numbers (k1 k2 p1 p2 k3), got {len(dist)}")
        k = Intrinsics(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]),
                       int(data["width"]), int(data["height"]), dist)
        scale = data.get("depth_scale")
        scale = None if scale is None else float(scale)
        if scale is not None and not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"depth_scale must be a positive number, got {scale}")
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: {exc}") from exc
    return k, scale


def tum_intrinsics_for(folder_name: str) -> Intrinsics | None:
    """TUM calibration chosen by the sequence's folder name (freiburg1/2/3), else None."""
    name = folder_name.lower()
    for key, k in TUM_INTRINSICS.items():
        if key in name:
            return k
    return None


def find_intrinsics_file(root: Path) -> Path | None:
    for fname in INTRINSICS_FILES:
        if (root / fname).is_file():
            return root / fname
    return None


# ---------------------------------------------------------------------------------------
# images
# ---------------------------------------------------------------------------------------
def read_rgb(path: Path) -> np.ndarray:
    """uint8 [H, W, 3] RGB. DatasetError naming the file if it is missing or undecodable."""
    if not path.is_file():
        raise DatasetError(f"{path}: rgb image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: rgb image cannot be decoded (corrupt or not an image file)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    """float32 [H, W] metres from a 16-bit PNG, 0 = invalid (non-finite values become 0)."""
    if not path.is_file():
        raise DatasetError(f"{path}: depth image not found")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{path}: depth image cannot be decoded (corrupt or not an image file)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        chans = 1 if raw.ndim == 2 else raw.shape[2]
        raise DatasetError(f"{path}: depth must be a single-channel 16-bit PNG, found dtype "
                           f"{raw.dtype} with {chans} channel(s)")
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    depth[~np.isfinite(depth)] = 0.0
    return depth


# ---------------------------------------------------------------------------------------
# the dataset
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameRecord:
    """One associated rgb/depth pair of the full sequence."""

    t_rgb: float
    rgb_path: Path
    t_depth: float
    depth_path: Path


def missing_folder_error(path: Path, kind: str = "TUM RGB-D", url: str = TUM_DOWNLOAD_URL) -> DatasetError:
    return DatasetError(f"dataset folder not found: {path}. Expected a {kind} sequence folder "
                        f"holding {EXPECTED_LAYOUT}. Download page: {url}")


class TUMDataset(Dataset):
    """A sequence in TUM RGB-D layout.

    Intrinsics: ``intrinsics=`` if given; else ``intrinsics.json``/``.yaml`` beside the
    index files; else by folder name (freiburg1/2/3: TUM's calibration; DatasetError naming
    the file and its keys when neither applies). Distorted cameras (fr1, fr2, any file with
    nonzero distortion) are undistorted with maps computed once (rgb bilinear, depth nearest,
    same camera matrix); frames then carry zero distortion.

    Association: rgb.txt and depth.txt are paired with :func:`associate` (|Δt| < ``max_dt``,
    default 0.02 s, greedy like TUM's associate.py); no pair at all -> DatasetError naming
    both files; unmatched entries are dropped with one warning counting them and naming the
    first of each list. With no rgb.txt/depth.txt an ``associations.txt`` is used as it stands.

    Ground truth: ``groundtruth.txt`` if present (else ``has_ground_truth`` is False and every
    ``gt_pose_c2w`` None); per frame at the rgb timestamp by :class:`PoseLookup` (interpolated
    between the two bracketing poses when both are < ``gt_max_dt`` away, else the nearest one
    within ``gt_max_dt``, else None).

    Bad input: index problems (missing/empty/malformed file, with line number) raise
    DatasetError at construction; listed images that do not exist are dropped at
    construction with a warning counting them (DatasetError if none is left); an image that
    cannot be decoded, a depth PNG that is not 16-bit, or rgb/depth of different sizes raise
    DatasetError naming the file when that frame is read. With ``skip_bad_frames=True``,
    iteration logs such a frame as a warning and skips it instead (``ds[i]`` still raises).
    """

    kind = "TUM RGB-D"
    download_url = TUM_DOWNLOAD_URL

    def __init__(self, root: str | Path, *, start: int = 0, stride: int = 1, max_frames: int = 0,
                 width: int | None = None, height: int | None = None,
                 depth_scale: float | None = None, intrinsics: Intrinsics | None = None,
                 max_dt: float = ASSOC_MAX_DT_S, gt_max_dt: float = GT_MAX_DT_S,
                 skip_bad_frames: bool = False) -> None:
        super().__init__(start=start, stride=stride, max_frames=max_frames, width=width, height=height)
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise missing_folder_error(self.root, self.kind, self.download_url)
        self.name = self.root.resolve().name
        self.max_dt = float(max_dt)
        self.skip_bad_frames = bool(skip_bad_frames)
        self.records = self._read_index()
        raw_k, file_scale = self._choose_intrinsics(intrinsics)
        if depth_scale is not None and not (math.isfinite(depth_scale) and depth_scale > 0):
            raise DatasetError(f"dataset option depth_scale must be a positive number, got {depth_scale!r}")
        self.depth_scale = float(depth_scale or file_scale or self.default_depth_scale)
        self.raw_intrinsics = raw_k
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        gt_path = self.root / "groundtruth.txt"
        self._gt: Trajectory | None = None
        self._lookup: PoseLookup | None = None
        if gt_path.is_file():
            self._gt = self._transform_gt(read_groundtruth(gt_path))
            self._lookup = PoseLookup(self._gt, gt_max_dt)
        else:
            log.info("%s: no groundtruth.txt; frames carry no ground-truth pose", self.root)

    default_depth_scale = DEFAULT_DEPTH_SCALE

    # ---- hooks for variants (BONN) -----------------------------------------------------
    def _transform_gt(self, traj: Trajectory) -> Trajectory:
        return traj

    def _named_intrinsics(self) -> Intrinsics | None:
        return tum_intrinsics_for(self.name)

    # ---- construction ------------------------------------------------------------------
    def _read_index(self) -> list[FrameRecord]:
        rgb_txt, depth_txt, assoc_txt = (self.root / n for n in ("rgb.txt", "depth.txt", "associations.txt"))
        if rgb_txt.is_file() and depth_txt.is_file():
            rgb = read_file_list(rgb_txt)
            depth = read_file_list(depth_txt)
            pairs = associate([t for t, _ in rgb], [t for t, _ in depth], self.max_dt)
            if not pairs:
                raise DatasetError(
                    f"timestamps do not associate: no entry of {rgb_txt} ({len(rgb)} entries, "
                    f"{rgb[0][0]:.6f}..{rgb[-1][0]:.6f}) lies within {self.max_dt} s of one of "
                    f"{depth_txt} ({len(depth)} entries, {depth[0][0]:.6f}..{depth[-1][0]:.6f})")
            if len(pairs) < max(len(rgb), len(depth)):
                log.warning("%s: %d rgb and %d depth entries have no partner within %.3f s; dropped%s",
                            self.root, len(rgb) - len(pairs), len(depth) - len(pairs), self.max_dt,
                            _first_unpaired(rgb, depth, pairs))
            recs = [FrameRecord(rgb[i][0], self.root / rgb[i][1], depth[j][0], self.root / depth[j][1])
                    for i, j in pairs]
        elif assoc_txt.is_file():
            recs = [FrameRecord(t1, self.root / p1, t2, self.root / p2)
                    for t1, p1, t2, p2 in read_associations(assoc_txt)]
            recs.sort(key=lambda r: r.t_rgb)
        else:
            have = [n for n in ("rgb.txt", "depth.txt") if (self.root / n).is_file()]
            lacking = [n for n in ("rgb.txt", "depth.txt") if n not in have]
            raise DatasetError(
                f"{self.root}: no frame index: {' and '.join(lacking)} not found and no "
                f"associations.txt. Expected layout: {EXPECTED_LAYOUT}")
        ok = [r.rgb_path.is_file() and r.depth_path.is_file() for r in recs]
        kept = [r for r, good in zip(recs, ok) if good]
        if len(kept) < len(recs):
            gone = [r for r, good in zip(recs, ok) if not good]
            ex = gone[0].rgb_path if not gone[0].rgb_path.is_file() else gone[0].depth_path
            if not kept:
                raise DatasetError(f"{self.root}: none of the {len(recs)} indexed image pairs exists "
                                   f"(e.g. {ex} is missing)")
            log.warning("%s: %d of %d frames dropped: image file missing (first: %s)",
                        self.root, len(gone), len(recs), ex)
        return kept

    def _choose_intrinsics(self, given: Intrinsics | None) -> tuple[Intrinsics, float | None]:
        if given is not None:
            return given, None
        # A calibration file beside the images is explicit; a folder name is a guess
        # (a user's "bonn_test" recording is not a BONN camera), so the file wins.
        f = find_intrinsics_file(self.root)
        if f is not None:
            return read_intrinsics_file(f)
        named = self._named_intrinsics()
        if named is not None:
            return named, None
        if f is None:
            raise DatasetError(
                f"{self.root}: camera unknown: the folder name names no known camera "
                f"(freiburg1/2/3, bonn) and {self.root / 'intrinsics.json'} (or intrinsics.yaml) "
                f"is missing; it must hold keys {_INTRINSICS_KEYS}")
        return read_intrinsics_file(f)

    # ---- Dataset API -------------------------------------------------------------------
    @property
    def source_intrinsics(self) -> Intrinsics:
        return self.raw_intrinsics.undistorted()

    def gt_trajectory(self) -> Trajectory | None:
        return self._gt

    def gt_pose_at(self, timestamp: float) -> np.ndarray | None:
        """Ground-truth camera-to-world pose at ``timestamp`` (see :class:`PoseLookup`)."""
        return None if self._lookup is None else self._lookup(timestamp)

    def _num_raw(self) -> int:
        return len(self.records)

    def _undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        if self._maps is None:
            k = self.raw_intrinsics
            self._maps = cv2.initUndistortRectifyMap(
                k.K, np.array(k.distortion), None, k.K, (k.width, k.height), cv2.CV_32FC1)
        return self._maps

    def _undistort_labels(self, labels: np.ndarray) -> np.ndarray:
        """A label image of the raw (distorted) rgb in the undistorted frames' geometry;
        one of another size than the raw images is returned as it is (the mask reader then
        checks it against the frame)."""
        k = self.raw_intrinsics
        if labels.shape[:2] != (k.height, k.width):
            return labels
        mx, my = self._undistort_maps()
        return cv2.remap(labels, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def _load_raw(self, raw_index: int) -> Frame:
        rec = self.records[raw_index]
        rgb = read_rgb(rec.rgb_path)
        depth = read_depth(rec.depth_path, self.depth_scale)
        if rgb.shape[:2] != depth.shape:
            raise DatasetError(f"rgb/depth size mismatch: {rec.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}, "
                               f"{rec.depth_path} is {depth.shape[1]}x{depth.shape[0]}")
        k = self.raw_intrinsics
        if depth.shape != (k.height, k.width):
            raise DatasetError(f"{rec.rgb_path}: image is {depth.shape[1]}x{depth.shape[0]} but the "
                               f"camera of {self.name} is {k.width}x{k.height}")
        if k.has_distortion:
            mx, my = self._undistort_maps()
            rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return Frame(index=raw_index, timestamp=rec.t_rgb, rgb=rgb, depth_m=depth,
                     intrinsics=self.source_intrinsics, gt_pose_c2w=self.gt_pose_at(rec.t_rgb),
                     rgb_path=rec.rgb_path, depth_path=rec.depth_path,
                     extras={"depth_timestamp": rec.t_depth, "raw_index": raw_index},
                     undistort_labels=self._undistort_labels if k.has_distortion else None)

    def __iter__(self):
        for i in range(len(self)):
            try:
                frame = self[i]
            except DatasetError as exc:
                if not self.skip_bad_frames:
                    raise
                log.warning("frame %d of %s skipped: %s", i, self.name, exc)
                continue
            yield frame
