"""The per-frame loop (docs/design.md §4-§6): a frame and its instances in, a pose and decisions out.

For each frame: adaptive lambda from the invalid-depth fraction -> coarse tracking on the
background (recording every component's loss flow) -> GMM decision -> lifecycle table ->
fine tracking on the background plus the objects let in -> keyframe test -> mapping on
keyframes. Everything the outside world learns arrives as typed events on the bus
(:mod:`gassidy_core.slam.events`); :meth:`SlamSystem.process` also returns the frame's
:class:`FrameProcessed`.

With ``slam.dynamic: false`` the same code runs as the static (GS-SLAM-style) baseline:
instances are ignored, so there are no masks, no lifecycle and no pruning.

Poses: the first frame defines the world (identity); trajectories are compared with
ground truth after SE(3) alignment.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.config import GassidyConfig
from gassidy_core.data.frame import Frame
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import gaussian_covariances, nearest_rigid, se3_inverse
from gassidy_core.render import RenderOutput, RenderSettings, render, render_map
from gassidy_core.render.culling import ViewSubset
from gassidy_core.segmentation.base import Instance
from gassidy_core.slam.dynamics import (GmmDecision, LifecycleTable, LossFlows, classify, combine_evidence,
                                       depth_conflicts)
from gassidy_core.slam.evidence import EvidenceFilter, frame_evidence
from gassidy_core.slam.free_space import free_space_conflicts
from gassidy_core.slam.events import (
    EventBus,
    FrameImages,
    FrameProcessed,
    KeyframeAdded,
    KeyframePosesRefined,
    MapSnapshot,
    ObjectDecision,
)
from gassidy_core.slam.feature_guess import FeatureGuess
from gassidy_core.slam.keyframes import KeyframeDecision, KeyframeSelector
from gassidy_core.slam.losses import adaptive_lambda, apply_exposure, remove_exposure
from gassidy_core.slam.mapping import UNFITTED_KEYFRAME, Keyframe, Mapper, MappingStats
from gassidy_core.slam.map_worker import MappingResult, MapWorker
from gassidy_core.slam.motion_model import predict_w2c, within_motion_cap
from gassidy_core.slam.threads import ThreadBudget, set_thread_team, thread_team, usable_cores
from gassidy_core.slam.tracking import (PhaseResult, Tracker, TrackingFrame, depth_outliers, make_tracking_frame,
                                       resize_ids, tracking_pyramid, without_depth)

log = logging.getLogger("gassidy.slam")

ATE_EVERY = 10  # frames between running-ATE updates (an SVD over all poses so far)
UNUSABLE_ID = -1     # id-image value of pixels no tracking loss may use (SlamSystem._mask_unusable)
GHOST_ALPHA = 0.1    # rendered weight of excluded objects' Gaussians above which a pixel is a ghost
UNCOVERED_ALPHA = 0.5  # rendered opacity below which the map does not cover a pixel


def depth_evidence(in_front: dict[int, float], free_space: dict[int, float]) -> dict[int, float]:
    """Per object: its free-space share (against the frame ``free_space_gap`` back) where
    that frame saw there, else its share in front of the map (NaN when neither speaks).

    The map's test depends on what the map holds: an object in use is seeded into it at
    every keyframe, so the map follows a person who walks on (BONN crowd 420-569: in use
    for 31 frames at 0.6-0.85 m/s, 1-29 % in front), and a chair revealed where an
    excluded person's Gaussians were pruned stands in front of the wall behind it. The
    earlier frame's raw depth holds neither."""
    out = dict(in_front)
    out.update({oid: share for oid, share in free_space.items() if math.isfinite(share)})
    return out


def keyframe_visible_uids(gmap: GaussianMap, visible: torch.Tensor, excluded: set[int]) -> torch.Tensor:
    """The uids of the Gaussians a view touched (``visible`` bool [N]) that count for the
    keyframe co-visibility: the map proper, not excluded objects' probation Gaussians.
    Those are re-seeded on every keyframe and pruned on the next, so counting them made
    each keyframe's set new to the next frame (BONN crowd: a keyframe on every frame for
    27 frames while people were excluded, each re-seeding them next to where they stood)."""
    counted = visible
    if excluded:
        counted = counted & ~gmap.select_objects(excluded)
    return gmap.uids[counted]


def _pixels_with_depth(observed_depth: torch.Tensor, id_image: np.ndarray, ids: Iterable[int]) -> torch.Tensor:
    """[H, W] bool at ``observed_depth``'s resolution: valid depth and none of ``ids``
    (``id_image`` resized to it, nearest)."""
    counted = observed_depth > 0
    ids = sorted(ids)
    if ids:
        h, w = observed_depth.shape
        counted &= ~torch.as_tensor(np.isin(resize_ids(id_image, w, h), ids))
    return counted


def uncovered_pixels(alpha: torch.Tensor, observed_depth: torch.Tensor, id_image: np.ndarray,
                     ids: Iterable[int]) -> torch.Tensor:
    """[H, W] bool: the pixels with depth, of none of ``ids``, where the map renders (almost)
    nothing (``alpha`` < ``UNCOVERED_ALPHA``); all shapes alike."""
    return _pixels_with_depth(observed_depth, id_image, ids) & (alpha < UNCOVERED_ALPHA)


def uncovered_share(alpha: torch.Tensor, observed_depth: torch.Tensor, id_image: np.ndarray,
                    excluded: set[int]) -> float:
    """Share of the pixels with depth where the map renders (almost) nothing
    (``alpha`` < ``UNCOVERED_ALPHA``), at ``alpha``'s resolution; ``id_image`` is resized to
    it (nearest). Pixels of excluded objects do not count: no keyframe can seed the map
    there, so counting them asked for a keyframe on every frame while a person stood in
    front of a surface the map had not seen. 0 when no pixel counts or shapes disagree."""
    if observed_depth.shape != alpha.shape:
        return 0.0
    counted = _pixels_with_depth(observed_depth, id_image, excluded)
    if not bool(counted.any()):
        return 0.0
    return float((alpha[counted] < UNCOVERED_ALPHA).float().mean())


def id_image_from_instances(instances: Iterable[Instance], shape: tuple[int, int]) -> np.ndarray:
    """[H, W] int64 instance ids, 0 = background; later instances win where masks overlap."""
    ids = np.zeros(shape, np.int64)
    for inst in instances:
        if inst.mask.shape != shape:
            raise ValueError(f"instance {inst.id} mask has shape {inst.mask.shape}, the frame {shape}")
        ids[inst.mask] = inst.id
    return ids


def _resize(image: np.ndarray, width: int, interpolation: int) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    if w <= width:
        return image
    return cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=interpolation)


def frame_thumbnails(rgb: np.ndarray, rendered: RenderOutput | None, id_image: np.ndarray, width: int,
                     exposure: tuple[float, float] = (0.0, 0.0)) -> FrameImages:
    """Small uint8 copies of the frame, its render (with the frame's ``exposure`` (a, b), so
    it shows what the map predicts the camera saw) and its object ids for a viewer."""
    import cv2

    images = FrameImages(rgb=_resize(np.ascontiguousarray(rgb), width, cv2.INTER_AREA).copy(),
                         mask_ids=_resize((id_image % 256).astype(np.uint8), width, cv2.INTER_NEAREST).copy())
    if rendered is not None:
        shown = apply_exposure(rendered.color.detach(), float(exposure[0]), float(exposure[1]))
        color = (shown.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        images.rendered = _resize(color, width, cv2.INTER_AREA)
        depth = rendered.depth.detach().numpy()
        valid = depth > 0
        top = float(np.percentile(depth[valid], 99)) if valid.any() else 1.0
        scaled = np.where(valid, 255.0 - np.clip(depth / max(top, 1e-6), 0, 1) * 230.0, 0.0)  # near = bright
        images.depth = _resize(scaled.astype(np.uint8), width, cv2.INTER_AREA)
    return images


@dataclass
class _FrameWork:
    """What one frame's steps (:meth:`SlamSystem.process`) hand each other."""

    frame: Frame
    id_image: np.ndarray            # int32 [H, W] instance ids, 0 = background
    present: list[int]              # the ids with a non-empty mask in this frame
    depth: np.ndarray               # float32 [H, W] metres, 0 = invalid
    has_depth: bool
    lam: float                      # the adaptive lambda (colour against depth)
    flags: list[str]
    timing: dict[str, float]        # ms per stage
    first: bool = False             # the frame seeded the map
    T: torch.Tensor | None = None   # [4, 4] world-to-camera pose
    tf: TrackingFrame | None = None           # the fine phase's level
    fine_level: TrackingFrame | None = None   # the finest level as observed (free-space history)
    last_render: RenderOutput | None = None
    decision: GmmDecision | None = None
    flows: LossFlows | None = None
    conflicts: dict[int, float] = field(default_factory=dict)   # share of pixels off the map's depth
    free: dict[int, float] = field(default_factory=dict)        # free-space shares (evidence filter only)
    dynamic_by: dict[int, str] = field(default_factory=dict)    # why each object is dynamic now
    excluded: set[int] = field(default_factory=set)             # out of tracking and mapping from now on
    moved_on: set[int] = field(default_factory=set)             # excluded and moved on from their probation copy
    iters: tuple[int, int] = (0, 0)  # coarse, fine iterations
    feature_T: torch.Tensor | None = None     # [4, 4] world-to-camera, where the features put the frame
    seed_keyframe: Keyframe | None = None
    seed_stats: MappingStats | None = None

    @property
    def lost(self) -> bool:
        """Tracking was rejected: the pose is the last tracked frame's, a guess."""
        return "tracking_rejected" in self.flags


class SlamSystem:
    def __init__(self, cfg: GassidyConfig, intrinsics: Intrinsics, bus: EventBus | None = None, gt_trajectory=None):
        self.bus = bus or EventBus()
        self.intrinsics = intrinsics
        self.gt_trajectory = gt_trajectory
        self.gaussians = GaussianMap.empty()
        self.poses_c2w: list[np.ndarray] = []
        self._pose_slot: dict[int, int] = {}   # frame index -> its entry in poses_c2w
        self.timestamps: list[float] = []
        self.class_names: dict[int, str] = {}
        self.n_keyframes = 0
        self._ate_cm: float | None = None
        # What a live consumer (the viewer) asked the events to carry; off for headless runs.
        self.thumbnail_width = 0      # > 0: FrameProcessed.images at most this wide
        self.map_snapshots = False    # MapSnapshot after each keyframe's mapping
        self.apply_config(cfg)
        self.lifecycle = LifecycleTable(cfg.dynamics.static_frames_to_return)
        d = cfg.dynamics
        self.evidence = EvidenceFilter(d.evidence_decay, d.p_static, d.evidence_frames)
        self.selector = KeyframeSelector.from_config(cfg.keyframes)
        self.mapper = Mapper(cfg.mapping, cfg.loss, intrinsics, self.render_settings, seed=cfg.dynamics.seed)
        # Threaded, the worker maps on its own copy and self.gaussians is the tracker's.
        self.threads = ThreadBudget(cfg.slam.threads)
        self.map_worker = MapWorker(self.mapper, self.gaussians, cfg.mapping.threaded,
                                    team_threads=self._mapper_team(),
                                    waiting_threads=self._mapper_team(tracker_waiting=True))
        self.n_frames = 0                       # frames processed so far
        self._map_job_frame: int | None = None  # n_frames when the job being mapped was submitted
        self.mapping_wall_ms = 0.0              # the mapping thread's time on finished jobs
        self.n_keyframes_mapped = 0             # keyframes whose Gaussians are in self.gaussians
        self.exposure = (0.0, 0.0)  # the last tracked frame's (log gain, bias), tracking.exposure
        # Frames in a row whose tracking was rejected (their pose is the last good one's): the
        # camera went on moving meanwhile, so the next frame may be that many steps away.
        self._frames_lost = 0
        self._flows_streak: dict[int, int] = {}  # per object: its frames in a row the flows called dynamic
        self._excluded_at_keyframe: dict[int, int] = {}  # per object: keyframe count when it was last excluded
        # The last frames' depth and ids at tracking resolution and their poses (free-space evidence).
        self._depth_history: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(
            maxlen=max(1, cfg.dynamics.free_space_gap))

    def apply_config(self, cfg: GassidyConfig) -> None:
        """Use ``cfg`` from the next frame on (theta, lambda range, iteration counts...)."""
        self.cfg = cfg
        self.render_settings = RenderSettings.from_config(cfg.render)
        self.tracker = Tracker(cfg.tracking, self.render_settings)
        if not cfg.tracking.feature_guess:
            self.feature_guess = None
        elif getattr(self, "feature_guess", None) is None:   # its reference comes with the next tracked frame
            self.feature_guess = FeatureGuess()
        if hasattr(self, "lifecycle"):
            d = cfg.dynamics
            self.lifecycle.static_frames_to_return = d.static_frames_to_return
            self.evidence.decay, self.evidence.p_static, self.evidence.min_frames = \
                d.evidence_decay, d.p_static, d.evidence_frames

    @property
    def accumulates_evidence(self) -> bool:
        """Objects are decided by the evidence filter (``dynamics.filter: evidence``), not
        the paper's lifecycle table."""
        return self.cfg.dynamics.filter == "evidence"

    def _excluded_now(self) -> set[int]:
        if not self.cfg.slam.dynamic:
            return set()
        return self.evidence.excluded_ids() if self.accumulates_evidence else self.lifecycle.excluded_ids()

    # ------------------------------------------------------------------ threads and mapping

    def _mapper_team(self, tracker_waiting: bool = False) -> int:
        """OpenMP threads of mapping: ``slam.threads``, else half the cores on the mapping
        thread, all of them while the tracker waits for it (``tracker_waiting``) and all of
        them inline. Like tracking's, mapping's result does not depend on the team size
        (tested)."""
        if self.cfg.slam.threads > 0:
            return self.cfg.slam.threads
        cores = usable_cores()
        return max(1, cores // 2) if self.cfg.mapping.threaded and not tracker_waiting else cores

    def _tracker_team(self) -> int:
        """OpenMP threads of the tracking thread for the next frame (:mod:`.threads`): the
        cores the machine leaves free, less the mapping thread's while it maps. Tracking's
        result does not depend on it (the kernel's pose gradient is summed in fixed chunks,
        the loss sums too; tested), so this follows the load in every mode."""
        if self.cfg.slam.threads > 0:
            return self.cfg.slam.threads
        reserved = self._mapper_team() if self.map_worker.threaded and self.map_worker.running else 0
        return self.threads.tracker_threads(reserved)

    def _take_map(self, timing: dict[str, float]) -> None:
        """Between frames, threaded: install the map of the keyframe being mapped once it is
        done; in the deterministic mode exactly ``mapping.join_frames`` frames after it was
        handed over (waiting for it if need be), so every run tracks on the same maps."""
        if self._map_job_frame is None:
            return
        wait = self.cfg.slam.deterministic
        if wait and self.n_frames < self._map_job_frame + self.cfg.mapping.join_frames:
            return
        t0 = time.perf_counter()
        result = self.map_worker.take(wait=wait)
        if wait:
            timing["map_wait"] = (time.perf_counter() - t0) * 1e3
        if result is not None:
            self._install_map(result)

    def _install_map(self, result: MappingResult) -> None:
        kf = result.keyframe
        self.gaussians = result.gmap
        self._map_job_frame = None
        self.mapping_wall_ms += result.stats.time_ms
        self._publish_keyframe(kf, result.stats)

    def _publish_keyframe(self, kf: Keyframe, stats: MappingStats) -> None:
        self._take_refined_poses(stats.refined_poses)
        self.n_keyframes_mapped = kf.index + 1
        pose_c2w = se3_inverse(kf.T_w2c.to(torch.float64)).numpy()
        self.bus.publish(KeyframeAdded(kf.frame, kf.index, pose_c2w, stats.n_new, stats.n_pruned_dynamic,
                                       mapping_ms=stats.time_ms))
        if self.map_snapshots:
            self.bus.publish(self.map_snapshot(kf.frame, kf.excluded_ids))

    def _take_refined_poses(self, refined: dict[int, torch.Tensor]) -> None:
        """Mapping's refined keyframe poses replace those their frames were tracked at (the
        constant-velocity guess reads the last two), and go out as one event."""
        frames, poses = [], []
        for frame_index, T_w2c in sorted(refined.items()):
            slot = self._pose_slot.get(frame_index)
            if slot is None:
                continue
            pose_c2w = se3_inverse(T_w2c.to(torch.float64)).numpy()
            self.poses_c2w[slot] = pose_c2w
            frames.append(frame_index)
            poses.append(pose_c2w)
        if frames:
            self.bus.publish(KeyframePosesRefined(frames, poses))

    def finish(self) -> None:
        """Wait for the keyframe being mapped, install its map and stop the mapping thread
        (the end of a run: the written map has every keyframe)."""
        try:
            if self._map_job_frame is not None:
                result = self.map_worker.take(wait=True)
                if result is not None:
                    self._install_map(result)
        finally:
            self.map_worker.close()

    # ------------------------------------------------------------------ helpers

    def render_view(self, pose_c2w: np.ndarray, intrinsics: Intrinsics | None = None) -> RenderOutput:
        """The map seen from ``pose_c2w`` (processing resolution unless told otherwise)."""
        T_w2c = se3_inverse(torch.as_tensor(pose_c2w, dtype=torch.float64)).to(torch.float32)
        with torch.no_grad():
            return render_map(self.gaussians, T_w2c, intrinsics or self.intrinsics, self.render_settings)

    def _initial_pose(self, w: _FrameWork) -> torch.Tensor:
        """World-to-camera start of tracking: the features' step from the last tracked
        frame (``tracking.feature_guess``), else the motion model's guess."""
        guess = predict_w2c(self.poses_c2w, self.cfg.tracking.motion_model)
        if self.feature_guess is None:
            return guess
        t0 = time.perf_counter()
        step = self._feature_step(w)
        w.timing["features"] = (time.perf_counter() - t0) * 1e3
        if step is None:
            return guess
        step = torch.as_tensor(step, dtype=torch.float64)
        if not within_motion_cap(step):
            return guess
        w.feature_T = step @ self._last_pose_w2c()
        return w.feature_T

    def _feature_step(self, w: _FrameWork) -> np.ndarray | None:
        """The features' step to this frame from their reference, on the sensor's images
        where the frame carries them (keypoints at 320x240 are too few and too coarse)."""
        src = w.frame.extras.get("source")
        if src is None:
            return self.feature_guess.step(w.frame.rgb, w.depth, w.id_image == 0, self.intrinsics)
        return self.feature_guess.step(src.rgb, src.depth_m, w.id_image == 0, src.intrinsics)

    def _mask_unusable(self, id_image: np.ndarray, excluded: set[int], T_w2c: torch.Tensor,
                       depth: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Mark the pixels no tracking loss should use, from one render at the start pose.

        - uncovered: the map renders (almost) nothing there (a region never seen, or the
          background a pruned dynamic object hid): black rendered colour says nothing
          about the pose (MonoGS weights its photometric term by opacity likewise);
        - ghosts: an object judged dynamic keeps its Gaussians until the next keyframe
          prunes them; until then they draw it where it used to be, over background it
          no longer hides;
        - unfitted: drawn by Gaussians a frame seeded between keyframes that no mapping job
          has fitted yet (``mapping.fill_frames``).
        """
        if not len(self.gaussians):
            return id_image, None
        g = self.gaussians
        sel = g.select_objects(excluded) if excluded else torch.zeros(len(g), dtype=torch.bool)
        unfitted = g.keyframe_ids == UNFITTED_KEYFRAME
        indicator = torch.stack([sel, unfitted, sel], 1).to(g.colors.dtype)
        with torch.no_grad():
            view = ViewSubset(g, T_w2c.to(torch.float32), self.intrinsics)
            means, quats, log_scales, _, opacity_logits = view.params
            out = render(means, quats, log_scales, view.take(indicator), opacity_logits, T_w2c.to(torch.float32),
                         self.intrinsics, self.render_settings)
        unusable = (out.alpha < UNCOVERED_ALPHA).numpy()
        unusable |= (out.color[..., 0] > GHOST_ALPHA).numpy() & (id_image == 0)
        unusable |= (out.color[..., 1] > GHOST_ALPHA).numpy()
        outliers = None
        factor = self.cfg.tracking.depth_outlier_factor
        if depth is not None and factor > 0:
            outliers = depth_outliers(out.depth.numpy(), depth, (id_image == 0) & ~unusable, factor)
        if not unusable.any():
            return id_image, outliers
        masked = id_image.copy()
        masked[unusable] = UNUSABLE_ID
        return masked, outliers

    @property
    def _wants_free_space(self) -> bool:
        return self.cfg.slam.dynamic and self.cfg.dynamics.free_space_gap > 0

    def _free_space_shares(self, id_image: np.ndarray, level, T_w2c: torch.Tensor,
                           present: list[int]) -> dict[int, float]:
        """Each present object's free-space conflict with the frame ``free_space_gap`` frames
        back (:func:`gassidy_core.slam.free_space.free_space_conflicts`), at the fine tracking
        level, from this frame's coarse pose; {} until that frame exists."""
        gap = self.cfg.dynamics.free_space_gap
        if not self._wants_free_space or len(self._depth_history) < gap or not present:
            return {}
        depth_ref, T_ref, ids_ref = self._depth_history[-gap]
        if depth_ref.shape != tuple(level.depth_m.shape):
            return {}
        width = level.depth_m.shape[1]
        ids = resize_ids(id_image, width, level.depth_m.shape[0])
        return free_space_conflicts(level.depth_m.numpy(), ids, T_w2c.to(torch.float64).numpy(), depth_ref, T_ref,
                                    level.intrinsics, present, self.cfg.dynamics.depth_margin_m,
                                    # The evidence filter's vote stays one-sided: its even point
                                    # (free_space_even) was set on that share.
                                    ids_ref=None if self.accumulates_evidence else ids_ref,
                                    tolerance_px=int(round(self.cfg.dynamics.free_space_tolerance * width)))

    def _frame_votes(self, present: list[int], decision: GmmDecision | None, conflicts: dict[int, float],
                     free_space: dict[int, float] | None = None) -> dict[int, tuple[float, float]]:
        """Each present object's evidence of this frame, (llr_depth, llr_flows)
        (:func:`gassidy_core.slam.evidence.frame_evidence`; NaN = none): the depth vote from
        its free-space share where the frame ``free_space_gap`` back saw there, else from its
        share in front of the map; the GMM speaks of an object only when it found two groups
        and the object had samples."""
        d = self.cfg.dynamics
        free_space = free_space or {}
        votes = {}
        for oid in present:
            p = None
            if decision is not None and decision.n_components == 2 and decision.n_samples.get(oid, 0) > 0:
                p = decision.p_dynamic.get(oid)
            share, even = free_space.get(oid, float("nan")), d.free_space_even
            if not math.isfinite(share):
                share, even = conflicts.get(oid, float("nan")), d.depth_conflict
            votes[oid] = frame_evidence(share, p, even, d.depth_weight, d.flows_weight)
        return votes

    @staticmethod
    def _vote_reasons(votes: dict[int, tuple[float, float]]) -> dict[int, tuple[str, float]]:
        """Per object: which parts voted dynamic ("depth", "flows", "flows+depth", "") and the vote's sum."""
        out = {}
        for oid, (dv, fv) in votes.items():
            parts = [name for name, v in (("flows", fv), ("depth", dv)) if math.isfinite(v) and v > 0]
            total = sum(v for v in (dv, fv) if math.isfinite(v))
            out[oid] = ("+".join(parts), total)
        return out

    def _object_decision(self, oid: int, decision: GmmDecision | None, flows, conflicts: dict[int, float],
                         free_space: dict[int, float], dynamic_by: dict[int, str],
                         excluded: set[int]) -> ObjectDecision:
        """One object's row of this frame: the frame's verdicts and the accumulated state."""
        p = decision.p_dynamic.get(oid, float("nan")) if decision is not None else float("nan")
        row = dict(id=oid, class_name=self.class_names.get(oid, "object"), p_dynamic=float(p),
                   dynamic_now=bool(dynamic_by.get(oid)), excluded=oid in excluded,
                   loss_flow=[float(v) for v in flows.flow(oid)] if flows is not None else [],
                   depth_conflict=float(conflicts.get(oid, float("nan"))), dynamic_by=dynamic_by.get(oid, ""),
                   free_space=float(free_space.get(oid, float("nan"))))
        if self.cfg.slam.dynamic and self.accumulates_evidence and oid in self.evidence:
            ev = self.evidence.state(oid)
            return ObjectDecision(**row, static_streak=0, frames_until_return=ev.frames_to_use, state=ev.state,
                                  p_moving=ev.p_moving, llr_depth=ev.llr_depth, llr_flows=ev.llr_flows,
                                  evidence_frames=ev.frames_with_evidence)
        st = self.lifecycle.state(oid) if oid in self.lifecycle else None
        state = ("dynamic" if st.excluded else "static") if st else ""
        return ObjectDecision(**row, static_streak=st.static_streak if st else 0,
                              frames_until_return=st.frames_until_return if st else 0, state=state)

    def _plausible_step(self, T: torch.Tensor, T_prev: torch.Tensor, tf, exposure: tuple[float, float]) -> bool:
        """Is ``T`` a believable pose after ``T_prev`` (the last tracked frame's): within the
        cap of motion per frame since then, and no worse explained by the map than ``T_prev``?"""
        if not within_motion_cap(T.to(torch.float64) @ se3_inverse(T_prev), 1 + self._frames_lost):
            return False
        here = self.tracker.background_loss(self.gaussians, T, tf, exposure)
        before = self.tracker.background_loss(self.gaussians, T_prev, tf, exposure)
        return not (np.isfinite(before) and (not np.isfinite(here) or here > before))

    def _depth_conflicts(self, rendered: RenderOutput, tf, present: list[int]) -> dict[int, float]:
        """Each object's share of pixels off the map's depth at the coarse pose
        (:func:`gassidy_core.slam.dynamics.depth_conflicts`), at tracking resolution."""
        return depth_conflicts(rendered.depth.detach().numpy(), rendered.alpha.detach().numpy(),
                               tf.depth_m.numpy(), tf.id_image.numpy(), present, self.cfg.dynamics.depth_margin_m)

    def _update_ate(self) -> None:
        if self.gt_trajectory is None or len(self.poses_c2w) % ATE_EVERY:
            return
        from gassidy_core.eval import ate_so_far

        try:
            self._ate_cm = ate_so_far(np.asarray(self.timestamps), np.stack(self.poses_c2w), self.gt_trajectory)
        except Exception as exc:  # a progress figure must never stop the run, but say why it is missing
            if not getattr(self, "_ate_warned", False):
                self._ate_warned = True
                log.warning("running ATE unavailable: %s: %s", type(exc).__name__, exc)

    def map_snapshot(self, frame_index: int, excluded: Iterable[int] = ()) -> MapSnapshot:
        """A display copy of the map (activated parameters, world covariances)."""
        g = self.gaussians
        with torch.no_grad():
            cov = gaussian_covariances(g.quats, g.log_scales)
            return MapSnapshot(
                frame=frame_index, means=g.means.numpy().astype(np.float32).copy(),
                covariances=cov.numpy().astype(np.float32), colors=g.colors.clamp(0, 1).numpy().astype(np.float32).copy(),
                opacities=torch.sigmoid(g.opacity_logits).reshape(-1).numpy().astype(np.float32),
                object_ids=g.object_ids.numpy().astype(np.int32), excluded_ids=sorted(int(i) for i in excluded))

    # ------------------------------------------------------------------ the frame

    def process(self, frame: Frame, instances: list[Instance] | None, *, flags: Iterable[str] = (),
                timing_ms: dict[str, float] | None = None, params_changed: Iterable[str] = ()) -> FrameProcessed:
        """One frame through the steps: prepare, seed the first map or track (with the
        decisions), record the pose, keyframe and map, prune what moved on, publish."""
        t_start = time.perf_counter()
        timing = dict(timing_ms or {})
        self._take_map(timing)
        threads = self._tracker_team()
        set_thread_team(threads)
        w = self._prepare(frame, instances, list(flags), timing)
        if len(self.gaussians):
            self._track(w)
        elif w.has_depth:
            self._seed_map(w)
        else:   # nothing to track against yet: the pose stays (identity at the start)
            w.T = self._last_pose_w2c()
        pose_c2w = self._record_pose(w)
        if self.feature_guess is not None and not w.lost:
            self.feature_guess.keep()   # this frame (seeded or tracked) is the features' next reference
        kdec = self._keyframe(w, pose_c2w, threads)
        self._prune_moved_on(w, kdec)
        self._fill_frame(w, kdec)
        # poses_c2w[-1]: mapping inline with optimise_poses may have refined this very frame's pose.
        return self._publish(w, self.poses_c2w[-1], kdec, threads, params_changed, t_start)

    # ------------------------------------------------------------------ the frame's steps

    def _last_pose_w2c(self) -> torch.Tensor:
        """The last frame's world-to-camera pose; identity before the first."""
        return se3_inverse(torch.as_tensor(self.poses_c2w[-1])) if self.poses_c2w else torch.eye(4, dtype=torch.float64)

    def _prepare(self, frame: Frame, instances: list[Instance] | None, flags: list[str],
                 timing: dict[str, float]) -> _FrameWork:
        """The frame's id image, depth (invalid = 0) and lambda; its tensors for a keyframe."""
        cfg = self.cfg
        instances = [i for i in (instances or []) if i.mask.any()] if cfg.slam.dynamic else []
        for inst in instances:
            self.class_names[inst.id] = inst.class_name
        id_image = id_image_from_instances(instances, frame.depth_m.shape)
        depth = np.nan_to_num(frame.depth_m.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        has_depth = bool((depth > 0).any())
        if not has_depth:
            lam = 1.0
            flags.append("no_valid_depth")
            log.warning("frame %d (%s): no valid depth; tracking on colour only", frame.index, frame.stem)
        else:
            lam = adaptive_lambda(depth, cfg.loss.lambda_lo, cfg.loss.lambda_up)
        return _FrameWork(frame=frame, id_image=id_image, present=sorted({i.id for i in instances}), depth=depth,
                          has_depth=has_depth, lam=lam, flags=flags, timing=timing)

    def _keyframe_of(self, w: _FrameWork, index: int, exposure: tuple[float, float] | None = None) -> Keyframe:
        rgb = torch.as_tensor(w.frame.rgb, dtype=torch.float32) / 255.0
        args = (index, w.frame.index, rgb, torch.as_tensor(w.depth), torch.as_tensor(w.id_image),
                w.T.to(torch.float32), w.lam, set(w.excluded))
        return Keyframe(*args) if exposure is None else Keyframe(*args, exposure)

    def _seed_map(self, w: _FrameWork) -> None:
        """The first frame with valid depth seeds the map and is the first keyframe."""
        cfg, frame = self.cfg, w.frame
        w.first = True
        w.T = self._last_pose_w2c()
        if self.poses_c2w:
            log.warning("frame %d (%s): the first frame with valid depth; the map starts here", frame.index, frame.stem)
            self.selector.reset()  # the seeding frame is the first keyframe
        if cfg.slam.dynamic and self.accumulates_evidence:
            # Every object is new: undecided, so not background of the first map (its own
            # probation copy is seeded instead), until its frames show it static.
            w.excluded = self.evidence.update(frame.index, w.present, {})
        w.seed_keyframe = self._keyframe_of(w, 0)
        if self.feature_guess is not None:
            self.feature_guess.reset()
            self._feature_step(w)
        t0 = time.perf_counter()
        with thread_team(self._mapper_team()):
            self.gaussians, w.seed_stats = self.map_worker.initialize(w.seed_keyframe, cfg.mapping, cfg.loss)
        w.timing["mapping"] = (time.perf_counter() - t0) * 1e3
        w.last_render = self.render_view(se3_inverse(w.T).numpy())
        if self._wants_free_space:
            w.tf = w.fine_level = make_tracking_frame(frame.rgb, w.depth, w.id_image, [], self.intrinsics, w.lam,
                                                      cfg.tracking.resolution_scale)

    def _track(self, w: _FrameWork) -> None:
        """Coarse phase (its loss flows are the evidence), the objects' decisions, fine phase,
        and the checks that the pose is believable."""
        cfg, frame = self.cfg, w.frame
        # Both phases start from the motion model's guess (tracking.motion_model), or the
        # features' (tracking.feature_guess); the coarse phase's loss flows are the evidence,
        # measured from wherever it starts.
        T_init = self._initial_pose(w)
        excluded_before = self._excluded_now()
        ids_coarse, outliers = self._mask_unusable(w.id_image, excluded_before, T_init, w.depth)
        # The coarse phase runs on the pyramid's coarsest level, the fine phase on its finest
        # (tracking.pyramid_levels; 1 = both at resolution_scale). Running the fine phase
        # through the levels as well was measured slower on crowd (62 iterations in all
        # against 33 at the finest alone) and is not done.
        pyramid = tracking_pyramid(frame.rgb, w.depth, ids_coarse, w.present, self.intrinsics, w.lam,
                                   cfg.tracking.resolution_scale, cfg.tracking.pyramid_levels)
        w.fine_level = pyramid[0]
        coarse_level = without_depth(pyramid[-1], outliers)
        coarse, w.flows = self.tracker.coarse(self.gaussians, T_init, coarse_level, self.exposure)
        w.timing["coarse"] = coarse.time_ms
        t0 = time.perf_counter()
        self._decide(w, coarse, pyramid, excluded_before)
        w.timing["gmm"] = (time.perf_counter() - t0) * 1e3
        # The fine phase's level; remade when newly excluded objects may leave ghosts too.
        if w.excluded != excluded_before:
            ids_fine, outliers = self._mask_unusable(w.id_image, w.excluded, coarse.T_w2c, w.depth)
            w.tf = make_tracking_frame(frame.rgb, w.depth, ids_fine, w.present, self.intrinsics, w.lam,
                                       cfg.tracking.resolution_scale)
        else:
            w.tf = pyramid[0]
        tf = without_depth(w.tf, outliers)
        included = set(w.present) - w.excluded
        fine = self.tracker.fine(self.gaussians, coarse.T_w2c, tf, included, coarse.exposure, coarse)
        if cfg.tracking.centre_prior > 0:
            # The features' centre where they gave one (the camera's motion measured), else the last one.
            centre = (se3_inverse(w.feature_T).numpy() if w.feature_T is not None else self.poses_c2w[-1])[:3, 3]
            fine = self.tracker.with_centre_prior(self.gaussians, fine, tf, included, centre)
        w.timing["fine"] = fine.time_ms
        w.last_render = fine.last_render or coarse.last_render
        self._accept_pose(w, coarse, fine, tf,
                          lambda T_prev: self._retry_from(T_prev, T_init, coarse_level, tf, included, w))
        w.iters = (coarse.iterations, fine.iterations)
        if coarse.nonfinite or fine.nonfinite:
            w.flags.append("nonfinite_loss")
            log.warning("frame %d (%s): non-finite loss, pose update rejected", frame.index, frame.stem)
        if cfg.tracking.fine_max_iters and not fine.converged and not fine.nonfinite:
            w.flags.append("tracking_not_converged")

    def _retry_from(self, T_prev: torch.Tensor, T_start: torch.Tensor, coarse_level, tf, included: set[int],
                    w: _FrameWork) -> PhaseResult | None:
        """Both phases again from the last tracked pose, when tracking started elsewhere
        (``T_start``): the fine result, or else the coarse one, if plausible; else None.
        Its own coarse phase matters: a fine phase alone, its rate decaying, stops part of
        the way to a pose beyond the motion cap, and that part would pass as plausible."""
        if torch.equal(T_start.to(torch.float64), T_prev):
            return None
        coarse, _ = self.tracker.coarse(self.gaussians, T_prev, coarse_level, self.exposure)
        fine = self.tracker.fine(self.gaussians, coarse.T_w2c, tf, included, coarse.exposure, coarse)
        w.timing["retry"] = coarse.time_ms + fine.time_ms
        for phase in (fine, coarse):
            if self._plausible_step(phase.T_w2c, T_prev, tf, phase.exposure):
                return phase
        return None

    def _decide(self, w: _FrameWork, coarse: PhaseResult, pyramid: list, excluded_before: set[int]) -> None:
        """Each present object's decision this frame, and the set excluded from now on."""
        d, frame, present = self.cfg.dynamics, w.frame, w.present
        dynamic = self.cfg.slam.dynamic
        if dynamic and present and w.flows is not None:
            w.decision = classify(w.flows, d.theta, d.aic_rule, d.gmm_max_components, d.seed)
        flows_dynamic = set(w.decision.dynamic_now) if w.decision is not None else set()
        if dynamic and present and coarse.last_render is not None:
            # Logged in both readings; part of the decision only with evidence = flows_and_depth.
            w.conflicts = self._depth_conflicts(coarse.last_render, pyramid[-1], present)
        # Against the frame free_space_gap back; {} without one (or with no objects).
        w.free = self._free_space_shares(w.id_image, pyramid[0], coarse.T_w2c, present)
        if self.accumulates_evidence:
            votes = self._frame_votes(present, w.decision, w.conflicts, w.free)
            w.dynamic_by = {oid: by for oid, (by, total) in self._vote_reasons(votes).items() if total > 0}
            w.excluded = self.evidence.update(frame.index, present, votes) if dynamic else set()
            # Moved on: voted dynamic now and more likely moving than not.
            dyn_now = {oid for oid in w.dynamic_by if self.evidence.state(oid).state == "dynamic"}
        else:
            for oid in present:
                self._flows_streak[oid] = self._flows_streak.get(oid, 0) + 1 if oid in flows_dynamic else 0
            w.dynamic_by = combine_evidence(flows_dynamic, depth_evidence(w.conflicts, w.free), d.evidence,
                                            d.depth_conflict, self._flows_streak, d.flows_frames,
                                            held=excluded_before)
            dyn_now = set(w.dynamic_by)
            w.excluded = self.lifecycle.update(frame.index, present, dyn_now) if dynamic else set()
        for oid in w.excluded - excluded_before:
            self._excluded_at_keyframe[oid] = self.n_keyframes
        # Only probation copies (re-seeded at a keyframe after the exclusion): the
        # Gaussians an object had before it was excluded go on the next keyframe, as
        # pruning them at once left a hole where a person stood in the first map.
        w.moved_on = {oid for oid in dyn_now & w.excluded
                      if self.n_keyframes_mapped > self._excluded_at_keyframe.get(oid, 0)}

    def _accept_pose(self, w: _FrameWork, coarse: PhaseResult, fine: PhaseResult, tf,
                     retry: Callable[[torch.Tensor], PhaseResult | None]) -> None:
        """The fine pose, or the coarse one, or ``retry``'s from the last tracked pose, or
        that pose itself (the frame is lost)."""
        frame = w.frame
        T = fine.T_w2c
        T_prev = se3_inverse(torch.as_tensor(self.poses_c2w[-1], dtype=torch.float64))
        exposure = fine.exposure
        if not self._plausible_step(T, T_prev, tf, fine.exposure):
            # More motion than a hand-held camera makes between frames, or a pose the map
            # explains worse than the last one. The fine phase also fits the objects let
            # in, so its optimum can sit off the background's: then the coarse phase's
            # pose (the background's alone) stands in. If that fails too, the frame is
            # lost; keeping it would poison the velocity guess and the map (measured:
            # fr1/rpy frame 43 ran away to metres), so the previous pose stays.
            if not torch.equal(coarse.T_w2c, T) and self._plausible_step(coarse.T_w2c, T_prev, tf, coarse.exposure):
                T, exposure = coarse.T_w2c, coarse.exposure
                w.flags.append("fine_rejected")
            elif (again := retry(T_prev)) is not None:
                # The guess led both phases astray (a turn that stopped, say): the map may
                # still explain the frame from the last tracked pose.
                T, exposure = again.T_w2c, again.exposure
                w.flags.append("retried_from_previous")
                w.last_render = again.last_render
            else:
                T, exposure = T_prev, self.exposure
                w.flags.append("tracking_rejected")
                log.warning("frame %d (%s): tracking result rejected (implausible motion); kept the previous "
                            "pose", frame.index, frame.stem)
        if "tracking_rejected" in w.flags:
            self._frames_lost += 1
        elif self._frames_lost:
            w.flags.append("recovered")
            log.info("frame %d (%s): tracked again after %d lost frame(s)", frame.index, frame.stem,
                     self._frames_lost)
            self._frames_lost = 0
        if self.cfg.tracking.exposure:
            self.exposure = exposure
        w.T = T

    def _record_pose(self, w: _FrameWork) -> np.ndarray:
        """Append the frame's pose (camera-to-world) and what later frames compare with."""
        w.T = nearest_rigid(w.T.to(torch.float64))
        pose_c2w = se3_inverse(w.T).numpy()
        self._pose_slot[w.frame.index] = len(self.poses_c2w)
        self.poses_c2w.append(pose_c2w)
        if self._wants_free_space and w.fine_level is not None and not w.lost:
            h, wd = w.fine_level.depth_m.shape
            self._depth_history.append((w.fine_level.depth_m.numpy(), w.T.numpy(), resize_ids(w.id_image, wd, h)))
        self.timestamps.append(w.frame.timestamp)
        return pose_c2w

    def _keyframe(self, w: _FrameWork, pose_c2w: np.ndarray, threads: int) -> KeyframeDecision:
        """Is the frame a keyframe (co-visibility of the map proper this view touched vs the
        last keyframe's)? If so, map it: inline, or handed to the mapping thread."""
        cfg = self.cfg
        visible_uids = keyframe_visible_uids(self.gaussians, w.last_render.visible, w.excluded) \
            if w.last_render is not None and len(self.gaussians) else torch.zeros(0, dtype=torch.int64)
        valid_depth = w.depth[w.depth > 0]
        median_depth = float(np.median(valid_depth)) if valid_depth.size else 1.0
        uncovered = 0.0
        if w.last_render is not None and not w.first and w.tf is not None:
            uncovered = uncovered_share(w.last_render.alpha.detach(), w.tf.depth_m, w.id_image, w.excluded)
        if w.lost:   # never mapped at a guessed pose
            kdec = KeyframeDecision(False, "tracking_lost", float("nan"), float("nan"), 0.0)
        elif self._map_job_frame is not None:   # threaded: no new keyframe until its map is in
            kdec = KeyframeDecision(False, "mapping_busy", float("nan"), float("nan"), 0.0)
        elif w.first or len(self.gaussians):
            kdec = self.selector.decide(w.frame.index, visible_uids, pose_c2w, median_depth, uncovered=uncovered)
        else:
            kdec = KeyframeDecision(False, "none", float("nan"), float("nan"), 0.0)
        if kdec.is_keyframe and w.first:
            self.n_keyframes = 1
            self._publish_keyframe(w.seed_keyframe, w.seed_stats)
        elif kdec.is_keyframe:
            t0 = time.perf_counter()
            self.n_keyframes += 1
            kf = self._keyframe_of(w, self.n_keyframes - 1, self.exposure)
            # Inline, mapping runs here on the mapping team.
            with thread_team(self._mapper_team() if not self.map_worker.threaded else threads):
                result = self.map_worker.submit(kf, set(w.excluded), cfg.mapping, cfg.loss)
            if result is None:   # threaded: mapped while the next frames are tracked
                self._map_job_frame = self.n_frames
                w.timing["mapping_handoff"] = (time.perf_counter() - t0) * 1e3
            else:
                w.timing["mapping"] = (time.perf_counter() - t0) * 1e3
                self._publish_keyframe(kf, result.stats)
        return kdec

    def _prune_moved_on(self, w: _FrameWork, kdec: KeyframeDecision) -> None:
        """An excluded object judged dynamic again has moved on from its probation copy: it
        would stand in the map as a ghost until the next keyframe, which re-seeds it."""
        if not (w.moved_on and not kdec.is_keyframe and self.cfg.mapping.prune_moved_on):
            return
        stale = self.gaussians.select_objects(w.moved_on)
        self.map_worker.edit_prune(self.gaussians.uids[stale])
        if self.map_worker.threaded:   # (inline, the edit pruned this very map)
            self.gaussians.prune(stale)

    def _fill_frame(self, w: _FrameWork, kdec: KeyframeDecision) -> None:
        """``mapping.fill_frames``: between keyframes, Gaussians where the tracked frame shows
        surface the map renders nothing at (the new edge of a fast turn, background a person
        has uncovered), so the map explains it before the next keyframe is mapped. Pixels of
        objects are left to the keyframes, which decide them; a rejected frame adds nothing."""
        if not self.cfg.mapping.fill_frames or kdec.is_keyframe or w.first or w.lost or not w.has_depth \
                or not len(self.gaussians):
            return
        t0 = time.perf_counter()
        out = self.render_view(se3_inverse(w.T.to(torch.float64)).numpy())
        depth = torch.as_tensor(w.depth)
        uncovered = uncovered_pixels(out.alpha.reshape(depth.shape), depth, w.id_image, w.present)
        if bool(uncovered.any()):
            frame = self._keyframe_of(w, UNFITTED_KEYFRAME)
            frame.rgb = remove_exposure(frame.rgb, *self.exposure).clamp(0.0, 1.0)  # the map's brightness
            new = self.mapper.seed_uncovered(self.gaussians, frame, uncovered)
            if len(new):
                if self.map_worker.threaded:   # (inline, the edit adds them to this very map)
                    self.gaussians.add(new)
                self.map_worker.edit_add(new)
        w.timing["fill"] = (time.perf_counter() - t0) * 1e3

    def _publish(self, w: _FrameWork, pose_c2w: np.ndarray, kdec: KeyframeDecision, threads: int,
                 params_changed: Iterable[str], t_start: float) -> FrameProcessed:
        """The frame's event, with its objects' decisions and (optionally) thumbnails."""
        objects = [self._object_decision(oid, w.decision, w.flows, w.conflicts, w.free, w.dynamic_by, w.excluded)
                   for oid in w.present]
        self._update_ate()
        timing = w.timing
        timing["total"] = (time.perf_counter() - t_start) * 1e3 + timing.get("segmentation", 0.0)
        event = FrameProcessed(
            frame=w.frame.index, timestamp=w.frame.timestamp, pose_c2w=pose_c2w, keyframe=kdec.is_keyframe,
            lambda_a=w.lam, theta=self.cfg.dynamics.theta, objects=objects,
            background_loss_flow=[float(v) for v in w.flows.flow(0)] if w.flows is not None else [],
            iterations=w.iters, timing_ms=timing, flags=w.flags, ate_cm_so_far=self._ate_cm,
            n_gaussians=len(self.gaussians), n_keyframes=self.n_keyframes, params_changed=list(params_changed),
            threads=threads, exposure=(float(self.exposure[0]), float(self.exposure[1])),
        )
        if self.thumbnail_width > 0:
            t0 = time.perf_counter()
            event.images = frame_thumbnails(w.frame.rgb, w.last_render, w.id_image, self.thumbnail_width,
                                            event.exposure)
            timing["thumbnails"] = (time.perf_counter() - t0) * 1e3
        self.n_frames += 1
        self.bus.publish(event)
        return event
