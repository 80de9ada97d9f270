"""How things move: walking people (path + gait articulation), moved objects, cameras.

All motion is precomputed per frame as small arrays (a few numbers per frame), so long
sequences cost little memory and every frame can be rendered on its own. Poses are
4x4 float64 local-to-world (camera poses: camera-to-world, OpenCV camera axes).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from gassidy_core.errors import DatasetError


# ----------------------------------------------------------------------------- basics
def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def make_pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """Camera-to-world 4x4 with OpenCV axes (x right, y down, z forward) at ``eye``
    looking at ``target``; ``roll`` (rad) turns the camera about its optical axis."""
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1) @ rot_z(roll)
    return make_pose(R, eye)


def pose_changed(a: np.ndarray, b: np.ndarray, trans_m: float = 1e-3, rot_deg: float = 0.05) -> bool:
    """Whether two 4x4 poses differ by more than ``trans_m`` or ``rot_deg``."""
    if np.linalg.norm(a[:3, 3] - b[:3, 3]) > trans_m:
        return True
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) > rot_deg


def _smooth_wobble(rng: np.random.Generator, times: np.ndarray, amp, freqs=(0.07, 0.4), n_terms: int = 3) -> np.ndarray:
    """Sum of ``n_terms`` random sinusoids per axis: [len(times), len(amp)], each axis
    with amplitude about amp[k] (a smooth, hand-held-like drift)."""
    amp = np.asarray(amp, np.float64)
    out = np.zeros((len(times), len(amp)))
    for k in range(len(amp)):
        f = rng.uniform(freqs[0], freqs[1], n_terms)
        ph = rng.uniform(0, 2 * np.pi, n_terms)
        w = rng.uniform(0.5, 1.0, n_terms)
        w /= w.sum()
        out[:, k] = amp[k] * (w[None, :] * np.sin(2 * np.pi * f[None, :] * times[:, None] + ph[None, :])).sum(1)
    return out


# ----------------------------------------------------------------------------- people
# body dimensions of the walking figure (metres); shared by the articulation here and the
# primitives built from it (layout.py)
BODY = {
    "hip_width": 0.095, "thigh": 0.44, "shin": 0.43, "thigh_r": 0.075, "shin_r": 0.055,
    "ankle_h": 0.075, "shoulder_width": 0.2, "shoulder_h": 0.5, "upper_arm": 0.29,
    "forearm": 0.27, "upper_arm_r": 0.05, "forearm_r": 0.042,
}


@dataclass
class WalkerTrack:
    """Per-frame state of one walker: ``xy`` [N, 2] floor position, ``heading`` [N] rad
    (direction of travel, 0 = +x), ``phase`` [N] gait phase (rad), ``amp`` [N] gait
    amplitude in [0, 1] (0 = standing still: limbs at rest)."""

    xy: np.ndarray
    heading: np.ndarray
    phase: np.ndarray
    amp: np.ndarray

    def paused(self, k: int) -> bool:
        return self.amp[k] == 0.0


def simulate_walker(n_frames: int, fps: float, rng: np.random.Generator,
                    region: tuple[float, float, float, float], start_xy=None,
                    first_pause: bool = True) -> WalkerTrack:
    """An irregular walk inside ``region`` = (xmin, xmax, ymin, ymax): trips to random
    waypoints on alternating sides, speed varying within a trip, turns rate-limited,
    and pauses at some waypoints (the first one always when ``first_pause``), during
    which the figure stands exactly still."""
    xmin, xmax, ymin, ymax = region
    dt = 1.0 / fps
    xy = np.array(start_xy if start_xy is not None else [rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)], float)
    side = 1.0 if xy[0] < (xmin + xmax) / 2 else -1.0
    cx = (xmin + xmax) / 2
    halfw = (xmax - xmin) / 2

    def pick_waypoint():
        nonlocal side
        if rng.random() < 0.25:  # sometimes a short trip on the same side
            x = xy[0] + rng.uniform(-0.6, 0.6)
        else:
            x = cx + side * rng.uniform(0.35, 1.0) * halfw
            side = -side
        return np.array([np.clip(x, xmin, xmax), rng.uniform(ymin, ymax)])

    wp = pick_waypoint()
    heading = float(np.arctan2(*(wp - xy)[::-1]))
    v = 0.0
    v_trip = rng.uniform(0.55, 1.3)
    will_pause = first_pause
    mode = "walk"
    pause_left = 0.0
    phase = rng.uniform(0, 2 * np.pi)
    wobble_f, wobble_ph = rng.uniform(0.2, 0.5), rng.uniform(0, 2 * np.pi)
    out_xy = np.zeros((n_frames, 2))
    out_h = np.zeros(n_frames)
    out_ph = np.zeros(n_frames)
    out_amp = np.zeros(n_frames)
    accel = 1.2
    for k in range(n_frames):
        out_xy[k], out_h[k], out_ph[k] = xy, heading, phase
        out_amp[k] = 0.0 if v == 0.0 else min(1.0, (v / 1.1) ** 0.6)
        time = k * dt
        if mode == "pause":
            pause_left -= dt
            if pause_left <= 0:
                mode = "walk"
                wp = pick_waypoint()
                v_trip = rng.uniform(0.55, 1.3)
                will_pause = rng.random() < 0.45
            continue
        if mode == "stopping":
            v = max(0.0, v - accel * dt)
        else:
            to = wp - xy
            dist = float(np.linalg.norm(to))
            err = (np.arctan2(to[1], to[0]) - heading + np.pi) % (2 * np.pi) - np.pi
            heading += float(np.clip(err, -2.5 * dt * (0.4 + v), 2.5 * dt * (0.4 + v)))
            # speed varies within a trip; slow down while turning hard
            v_des = v_trip * (1.0 + 0.3 * np.sin(2 * np.pi * wobble_f * time + wobble_ph))
            v_des *= max(0.25, np.cos(err))
            v = v + float(np.clip(v_des - v, -accel * dt, accel * dt))
            if will_pause and dist < max(0.05, v * v / (2 * accel)):
                mode = "stopping"
            elif not will_pause and dist < 0.35:
                wp = pick_waypoint()
                v_trip = rng.uniform(0.55, 1.3)
                will_pause = rng.random() < 0.45
        if mode == "stopping" and v == 0.0:
            mode = "pause"
            pause_left = rng.uniform(1.0, 2.5)
            continue
        stride = 0.8 + 0.5 * v  # metres per gait cycle (two steps)
        phase = (phase + 2 * np.pi * v * dt / stride) % (2 * np.pi)
        xy = xy + v * dt * np.array([np.cos(heading), np.sin(heading)])
        xy = np.clip(xy, [xmin - 0.1, ymin - 0.1], [xmax + 0.1, ymax + 0.1])
    return WalkerTrack(out_xy, out_h, out_ph, out_amp)


def walker_part_poses(xy, heading: float, phase: float, amp: float) -> dict[str, np.ndarray]:
    """Local-to-world poses of the figure's parts. Limb frames have their local +z
    along the limb (capsule axis from the joint outwards); body parts (pelvis, torso,
    head...) are centred frames. Body frame: x forward, y left, z up."""
    b = BODY
    hip_sw = 0.42 * amp       # thigh swing amplitude (rad)
    knee_max = 0.25 + 0.55 * amp
    legs = {}
    lowest = []
    for side, off in (("l", 0.0), ("r", np.pi)):
        ph = phase + off
        th = hip_sw * np.sin(ph)                        # thigh pitch (+ = forward)
        kn = knee_max * (0.5 - 0.5 * np.cos(ph + 0.9)) if amp > 0 else 0.08  # knee bend
        legs[side] = (th, kn)
        # vertical reach of the leg from hip to ankle: thigh down at angle th, shin at th-kn
        lowest.append(b["thigh"] * np.cos(th) + b["shin"] * np.cos(th - kn))
    pelvis_h = max(lowest) + b["ankle_h"]  # the lower foot touches the floor (gait bob)
    R_body = rot_z(heading)
    lean = 0.06 * amp
    T_body = make_pose(R_body, [xy[0], xy[1], pelvis_h])
    poses: dict[str, np.ndarray] = {}
    poses["pelvis"] = T_body @ make_pose(np.eye(3), [0, 0, 0.02])
    T_torso = T_body @ make_pose(rot_y(lean) @ rot_z(0.08 * amp * np.sin(phase)), [0, 0, 0.0])
    poses["torso"] = T_torso @ make_pose(np.eye(3), [0, 0, 0.27])
    poses["neck"] = T_torso @ make_pose(np.eye(3), [0, 0, b["shoulder_h"] - 0.02])
    poses["head"] = T_torso @ make_pose(np.eye(3), [0.01, 0, b["shoulder_h"] + 0.2])
    poses["hair"] = poses["head"] @ make_pose(np.eye(3), [-0.03, 0, 0.025])
    down = rot_x(np.pi)  # limb local +z points down in the body frame
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        th, kn = legs[side]
        T_hip = T_body @ make_pose(rot_y(-th) @ down, [0, sgn * b["hip_width"], 0])
        poses[f"thigh_{side}"] = T_hip
        T_knee = T_hip @ make_pose(rot_y(-kn), [0, 0, b["thigh"]])
        poses[f"shin_{side}"] = T_knee
        # foot: centred ahead of the ankle, kept level with the shin's pitch
        T_ankle = T_knee @ make_pose(np.eye(3), [0, 0, b["shin"]])
        poses[f"foot_{side}"] = T_ankle @ make_pose(down @ rot_y(th - kn), [0.0, 0, 0.0]) @ make_pose(np.eye(3), [0.06, 0, -0.035])
        # arms swing against the same-side leg; elbows bend more when walking fast
        arm = -0.35 * amp * np.sin(phase + (0.0 if side == "l" else np.pi))
        T_sh = T_torso @ make_pose(rot_x(sgn * 0.12) @ rot_y(-arm) @ down, [0, sgn * b["shoulder_width"], b["shoulder_h"] - 0.04])
        poses[f"upper_arm_{side}"] = T_sh
        poses[f"forearm_{side}"] = T_sh @ make_pose(rot_y(0.25 + 0.35 * amp), [0, 0, b["upper_arm"]])
    return poses


# ----------------------------------------------------------------------------- objects
def moved_object_track(n_frames: int, fps: float, start_xy, end_xy, start_yaw: float, end_yaw: float,
                       t_start: float, t_end: float, rng: np.random.Generator) -> np.ndarray:
    """[N, 3] (x, y, yaw) of an object that is still until ``t_start`` seconds, moves
    along a gentle curve with a smooth (minimum-jerk) speed profile until ``t_end``,
    then is still again."""
    times = np.arange(n_frames) / fps
    s = np.clip((times - t_start) / max(t_end - t_start, 1e-6), 0.0, 1.0)
    s = s * s * s * (10 - 15 * s + 6 * s * s)  # minimum-jerk: exactly 0 / 1 outside
    p0, p1 = np.asarray(start_xy, float), np.asarray(end_xy, float)
    normal = np.array([-(p1 - p0)[1], (p1 - p0)[0]])
    bow = rng.uniform(0.1, 0.25) * np.sin(np.pi * s)[:, None] * normal / max(np.linalg.norm(normal), 1e-9)
    xy = p0 + s[:, None] * (p1 - p0) + bow
    yaw = start_yaw + s * (end_yaw - start_yaw)
    return np.column_stack([xy, yaw])


# ----------------------------------------------------------------------------- cameras
def handheld_path(n_frames: int, fps: float, rng: np.random.Generator, eye, target,
                  trans_amp=(0.35, 0.12, 0.15), target_amp=(0.25, 0.1, 0.15), roll_amp: float = 0.04,
                  jitter_m: float = 0.002, jitter_rad: float = 0.002) -> np.ndarray:
    """[N, 4, 4] camera-to-world poses of a hand-held camera: smooth drift of position
    and look-at target (slow random sinusoids), a little roll, and small fast jitter
    (2-6 Hz), as a person holding a Kinect would produce."""
    times = np.arange(n_frames) / fps
    eye_t = np.asarray(eye, float) + _smooth_wobble(rng, times, trans_amp)
    tgt_t = np.asarray(target, float) + _smooth_wobble(rng, times, target_amp, freqs=(0.05, 0.3))
    roll = _smooth_wobble(rng, times, [roll_amp])[:, 0]
    jit_t = _smooth_wobble(rng, times, [jitter_m] * 3, freqs=(2.0, 6.0))
    jit_r = _smooth_wobble(rng, times, [jitter_rad] * 3, freqs=(2.0, 6.0))
    poses = np.empty((n_frames, 4, 4))
    for k in range(n_frames):
        T = look_at(eye_t[k] + jit_t[k], tgt_t[k], roll=roll[k])
        T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(jit_r[k]).as_matrix()
        poses[k] = T
    return poses


def orbit_path(n_frames: int, fps: float, rng: np.random.Generator, centre, radius: float,
               height: float, sweep_rad: float = 0.6, period_s: float = 14.0) -> np.ndarray:
    """[N, 4, 4] hand-held camera moving to and fro on a half-sphere-like arc around
    ``centre`` (the camera is at -y of the centre at the arc's middle), looking at it."""
    times = np.arange(n_frames) / fps
    phase0 = rng.uniform(0, 2 * np.pi)
    ang = sweep_rad * np.sin(2 * np.pi * times / period_s + phase0)
    h = height + 0.2 * np.sin(2 * np.pi * times / (period_s * 0.7) + phase0 * 1.3)
    c = np.asarray(centre, float)
    eyes = np.column_stack([c[0] + radius * np.sin(ang), c[1] - radius * np.cos(ang), h])
    eyes += _smooth_wobble(rng, times, [0.05, 0.05, 0.03], freqs=(0.1, 0.5))
    tgt = c + _smooth_wobble(rng, times, [0.15, 0.1, 0.1], freqs=(0.05, 0.3))
    roll = _smooth_wobble(rng, times, [0.04])[:, 0]
    jit = _smooth_wobble(rng, times, [0.002] * 3, freqs=(2.0, 6.0))
    return np.stack([look_at(eyes[k] + jit[k], tgt[k], roll=roll[k]) for k in range(n_frames)])


def load_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps [M] and camera-to-world poses [M, 4, 4] of a TUM trajectory file
    (``timestamp tx ty tz qx qy qz qw`` per line, '#' comments), sorted by time."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"camera path {path}: no such file (expected a TUM trajectory: "
                           "'timestamp tx ty tz qx qy qz qw' per line)")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise DatasetError(f"camera path {path}:{lineno}: expected 8 numbers "
                               f"(timestamp tx ty tz qx qy qz qw), got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise DatasetError(f"camera path {path}:{lineno}: not a number in {line!r}") from None
    if len(rows) < 2:
        raise DatasetError(f"camera path {path}: needs at least 2 poses, found {len(rows)}")
    arr = np.array(rows)
    arr = arr[np.argsort(arr[:, 0], kind="stable")]
    quat = arr[:, 4:8]
    norms = np.linalg.norm(quat, axis=1)
    if not np.all(np.isfinite(arr)) or np.any(norms < 1e-6):
        raise DatasetError(f"camera path {path}: non-finite values or zero quaternions")
    poses = np.tile(np.eye(4), (len(arr), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(quat / norms[:, None]).as_matrix()
    poses[:, :3, 3] = arr[:, 1:4]
    return arr[:, 0], poses


def resample_trajectory(times: np.ndarray, poses: np.ndarray, n_frames: int, fps: float) -> np.ndarray:
    """[n_frames, 4, 4] poses at times[0] + k / fps (linear translation, slerp rotation)."""
    query = times[0] + np.arange(n_frames) / fps
    if query[-1] > times[-1] + 1e-9:
        raise DatasetError(f"camera path lasts {times[-1] - times[0]:.2f} s: too short for "
                           f"{n_frames} frames at {fps:g} fps (at most {available_frames(times, fps)})")
    slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.tile(np.eye(4), (n_frames, 1, 1))
    out[:, :3, :3] = slerp(query).as_matrix()
    for a in range(3):
        out[:, a, 3] = np.interp(query, times, poses[:, a, 3])
    return out


def available_frames(times: np.ndarray, fps: float) -> int:
    """How many frames at ``fps`` a trajectory spanning ``times`` can provide."""
    return int(np.floor((times[-1] - times[0]) * fps + 1e-6)) + 1


def replay_path(path: str | Path, n_frames: int | None, fps: float, anchor_c2w: np.ndarray) -> np.ndarray:
    """A recorded TUM trajectory re-anchored in the room: [N, 4, 4] poses
    ``anchor @ inv(P_0) @ P_k`` of the source resampled at ``fps`` (so relative motion
    between frames is the source's). ``n_frames`` None = as many as the file covers."""
    times, poses = load_tum_trajectory(path)
    if n_frames is None:
        n_frames = available_frames(times, fps)
    src = resample_trajectory(times, poses, n_frames, fps)
    rel = np.linalg.inv(src[0])[None] @ src
    return anchor_c2w[None] @ rel
