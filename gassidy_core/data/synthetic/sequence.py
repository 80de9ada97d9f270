"""Synthetic dynamic RGB-D sequences: the four variants, the frame generator and the
in-memory sequence used by tests.

    gen = SyntheticGenerator("walking", n_frames=300, width=640, height=480, seed=0)
    for sf in gen:            # streams: one SyntheticFrame at a time
        ...
    seq = generate_sequence("walking", n_frames=30)   # short sequences, in memory
    seq.write("out/walking")                           # TUM layout (writer.py)
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.data.frame import Frame
from gassidy_core.data.synthetic import layout, motion
from gassidy_core.data.synthetic.scene import Primitive, render
from gassidy_core.data.synthetic.sensor import KinectModel, apply_depth_model, apply_rgb_model
from gassidy_core.errors import ConfigError
from gassidy_core.segmentation.base import Instance

GENERATOR_VERSION = "gassidy-synth 1.1"  # 1.1: the crowd camera at TUM walking speed
VARIANTS = ("walking", "moved_box", "static", "crowd")
# TUM freiburg3 (Kinect) colour intrinsics at 640x480
TUM_FR3_INTRINSICS = Intrinsics(fx=535.4, fy=539.2, cx=320.1, cy=247.6, width=640, height=480)
FIRST_TIMESTAMP = 1_000_000_000.0
DEPTH_TIME_OFFSET = 0.0005  # depth is stamped slightly after rgb, as in TUM
DEFAULT_EYE = (0.0, -1.5, 1.35)
CROWD_ORBIT_PERIOD_S = 20.0  # the crowd camera's to-and-fro period: 0.3-0.4 m/s, as TUM walking_*
DEFAULT_TARGET = (0.0, 0.7, 0.85)


@dataclass
class SceneObject:
    """An instance: ``prims_at(k)`` its primitives in frame k, ``poses_at(k)`` the world
    poses of its rigid parts (compared between frames to label motion)."""

    id: int
    class_name: str
    prims_at: Callable[[int], list[Primitive]]
    poses_at: Callable[[int], list[np.ndarray]]


@dataclass
class SyntheticFrame:
    """One generated frame: the Frame, the instance-id image uint16 [H, W] (0 = none),
    its label entry {"present": [...], "moving": [...]} and the depth timestamp."""

    frame: Frame
    ids: np.ndarray
    label: dict
    depth_timestamp: float


def _rigid(obj_id: int, cls: str, prims: list[Primitive]) -> SceneObject:
    poses = [p.pose for p in prims]
    return SceneObject(obj_id, cls, lambda k: prims, lambda k: poses)


def _walker(obj_id: int, track: motion.WalkerTrack, look) -> SceneObject:
    def poses(k):
        return motion.walker_part_poses(track.xy[k], track.heading[k], track.phase[k], track.amp[k])

    return SceneObject(obj_id, "person", lambda k: layout.person_primitives(poses(k), look, obj_id),
                       lambda k: list(poses(k).values()))


def _moved(obj_id: int, cls: str, parts, offsets, track: np.ndarray) -> SceneObject:
    """A rigid object following ``track`` [N, 3] of (x, y, yaw) on the floor."""
    def world(k):
        x, y, yaw = track[k]
        return motion.make_pose(motion.rot_z(yaw), [x, y, 0.0])

    def prims(k):
        T = world(k)
        return [Primitive(p.kind, p.size, T @ off, p.material, p.object_id, p.name) for p, off in zip(parts, offsets)]

    return SceneObject(obj_id, cls, prims, lambda k: [world(k)])


class SyntheticGenerator:
    """Builds a variant's scene and yields its frames one by one (bounded memory).

    ``n_frames`` None: 300 frames, or as many as ``camera_path`` covers. Attributes:
    ``intrinsics``, ``cameras`` [N, 4, 4] camera-to-world, ``objects``,
    ``instances_classes`` {id: class}, ``meta`` (what sequence.json records).
    """

    def __init__(self, variant: str = "walking", n_frames: int | None = 30, width: int = 320, height: int = 240,
                 seed: int = 0, camera_path: str | Path | None = None, fps: float = 30.0,
                 sensor: KinectModel = KinectModel()):
        if variant not in VARIANTS:
            raise ConfigError(f"synthetic variant {variant!r} is unknown; choose one of {', '.join(VARIANTS)}")
        if n_frames is not None and n_frames < 1:
            raise ConfigError(f"synthetic frames must be >= 1, got {n_frames}")
        if not fps > 0:
            raise ConfigError(f"synthetic fps must be > 0, got {fps}")
        if width < 8 or height < 8:
            raise ConfigError(f"synthetic image size must be at least 8x8, got {width}x{height}")
        self.variant, self.seed, self.fps, self.sensor = variant, int(seed), float(fps), sensor
        self.intrinsics = TUM_FR3_INTRINSICS.scaled(width, height)
        if camera_path is not None:
            anchor = motion.look_at(DEFAULT_EYE, DEFAULT_TARGET)
            self.cameras = motion.replay_path(camera_path, n_frames, self.fps, anchor)
        else:
            n = 300 if n_frames is None else int(n_frames)
            self.cameras = self._camera_path(n)
        self.n_frames = len(self.cameras)
        self.camera_path = str(camera_path) if camera_path is not None else None
        bank = layout.MaterialBank(self.seed)
        self.background = layout.room_and_furniture(bank)
        self.objects = self._objects(bank)
        self.instances_classes = {o.id: o.class_name for o in self.objects}

    # ------------------------------------------------------------------ variants
    def _rng(self, tag: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, tag])

    def _camera_path(self, n: int) -> np.ndarray:
        rng = self._rng(1)
        if self.variant == "crowd":  # like walking_halfsphere, at its camera speed (~0.3 m/s)
            return motion.orbit_path(n, self.fps, rng, centre=(0.0, 0.4, 1.0), radius=2.0, height=1.35,
                                     period_s=CROWD_ORBIT_PERIOD_S)
        if self.variant == "static":  # like walking_static: the camera is almost still
            return motion.handheld_path(n, self.fps, rng, DEFAULT_EYE, DEFAULT_TARGET, trans_amp=(0.03, 0.02, 0.02),
                                        target_amp=(0.03, 0.02, 0.02), roll_amp=0.01)
        return motion.handheld_path(n, self.fps, rng, DEFAULT_EYE, DEFAULT_TARGET)  # like walking_xyz

    def _objects(self, bank: layout.MaterialBank) -> list[SceneObject]:
        n, fps, v = self.n_frames, self.fps, self.variant
        chair_xy, chair_yaw = (0.15, 0.15), -np.pi / 2 + 0.35
        if v == "walking":
            track = motion.simulate_walker(n, fps, self._rng(2), region=(-1.7, 1.7, 0.65, 0.95), start_xy=(-1.5, 0.8))
            return [_walker(1, track, layout.person_look(bank, self._rng(3))),
                    _rigid(2, "chair", layout.chair(bank, chair_xy, chair_yaw, 2))]
        if v == "static":
            return [_rigid(1, "chair", layout.chair(bank, chair_xy, chair_yaw, 1))]
        if v == "moved_box":
            parts, offsets = layout.box_object(bank, 1)
            duration = n / fps
            track = motion.moved_object_track(n, fps, (-1.0, 0.6), (0.5, 0.9), 0.2, 0.9,
                                              0.3 * duration, 0.6 * duration, self._rng(4))
            return [_moved(1, "box", parts, offsets, track),
                    _rigid(2, "chair", layout.chair(bank, (1.0, 0.1), chair_yaw - 0.5, 2))]
        # crowd: three people on separate depth lanes (so they never collide), close to
        # the camera, plus a chair at the side
        objs = []
        lanes = ((-0.35, -0.15), (0.35, 0.55), (1.0, 1.2))
        for i, (y0, y1) in enumerate(lanes):
            rng = self._rng(10 + i)
            start = (rng.uniform(-1.4, 1.2), rng.uniform(y0, y1))
            track = motion.simulate_walker(n, fps, rng, region=(-1.5, 1.3, y0, y1), start_xy=start, first_pause=i == 0)
            objs.append(_walker(i + 1, track, layout.person_look(bank, self._rng(20 + i))))
        objs.append(_rigid(4, "chair", layout.chair(bank, (1.85, -0.9), np.pi, 4)))
        return objs

    # ------------------------------------------------------------------ frames
    @property
    def meta(self) -> dict:
        K = self.intrinsics
        return {"generator": GENERATOR_VERSION, "variant": self.variant, "seed": self.seed, "frames": self.n_frames,
                "fps": self.fps, "width": K.width, "height": K.height, "camera_path": self.camera_path,
                "first_timestamp": FIRST_TIMESTAMP, "depth_time_offset": DEPTH_TIME_OFFSET}

    def timestamp(self, k: int) -> float:
        # rounded to the 6 decimals the file names carry, so names and values agree
        return round(FIRST_TIMESTAMP + k / self.fps, 6)

    def moving_ids(self, k: int) -> list[int]:
        """Ids whose pose changed since frame k-1 (frame 0: towards frame 1)."""
        if self.n_frames < 2:
            return []
        j = k - 1 if k > 0 else 1
        return [o.id for o in self.objects
                if any(motion.pose_changed(a, b) for a, b in zip(o.poses_at(k), o.poses_at(j)))]

    def render_frame(self, k: int) -> SyntheticFrame:
        K = self.intrinsics
        prims = list(self.background)
        for o in self.objects:
            prims.extend(o.prims_at(k))
        out = render(prims, self.cameras[k], K)
        rng = np.random.default_rng([self.seed, k, 7])
        depth = apply_depth_model(out.depth, out.cos_incidence, K.width, rng, self.sensor)
        rgb = apply_rgb_model(out.rgb, rng, self.sensor)
        ids = out.ids.astype(np.uint16)
        present = sorted(int(i) for i in np.unique(ids) if i != 0)
        instances = [Instance(i, self.instances_classes[i], 1.0, ids == i) for i in present]
        ts = self.timestamp(k)
        frame = Frame(index=k, timestamp=ts, rgb=rgb, depth_m=depth, intrinsics=K,
                      gt_pose_c2w=self.cameras[k].copy(),
                      extras={"instances": instances,
                              "depth_true_m": np.where(np.isfinite(out.depth), out.depth, 0).astype(np.float32),
                              "instance_ids": ids})
        label = {"present": present, "moving": self.moving_ids(k)}
        return SyntheticFrame(frame, ids, label, round(ts + DEPTH_TIME_OFFSET, 6))

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[SyntheticFrame]:
        for k in range(self.n_frames):
            yield self.render_frame(k)


@dataclass
class SyntheticSequence:
    """A short generated sequence held in memory. ``frames``: list of Frame;
    ``instances_classes``: {id: class}; ``labels``: {rgb stem: {"present", "moving"}}."""

    generator: SyntheticGenerator
    items: list[SyntheticFrame] = field(default_factory=list)

    @property
    def frames(self) -> list[Frame]:
        return [it.frame for it in self.items]

    @property
    def instances_classes(self) -> dict[int, str]:
        return dict(self.generator.instances_classes)

    @property
    def labels(self) -> dict[str, dict]:
        return {it.frame.stem: it.label for it in self.items}

    def write(self, out_dir: str | Path) -> Path:
        """Write the TUM-layout folder (see writer.py); returns its path."""
        from gassidy_core.data.synthetic.writer import write_sequence
        return write_sequence(out_dir, self.generator, self.items)


def generate_sequence(variant: str = "walking", n_frames: int | None = 30, width: int = 320, height: int = 240,
                      seed: int = 0, camera_path: str | Path | None = None, fps: float = 30.0) -> SyntheticSequence:
    """Generate a whole (short) sequence in memory; deterministic for a given seed."""
    gen = SyntheticGenerator(variant, n_frames, width, height, seed, camera_path, fps)
    return SyntheticSequence(gen, list(gen))
