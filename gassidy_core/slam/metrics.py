"""The content of a run's ``metrics.json`` (docs/design.md §7), collected frame by frame.

:class:`RunMetrics` is fed each processed frame (``add_frame``) and assembles the summary
at the end; its parts work on their own too, so the viewer can keep a live table:

- trajectory — ATE over *all* processed frames (not keyframes only) against the
  dataset's ground truth, SE(3) Umeyama, association within 0.02 s
  (:func:`gassidy_core.eval.compute_ate`): RMSE / std / mean / median / max in cm, pairs;
- images (:class:`ImageMetrics`) — PSNR and SSIM of the map rendered at the estimated
  pose with the frame's estimated exposure against the input, every :data:`IMAGE_EVERY`
  frames, right after the frame is processed (the map as it stood then), on all pixels and
  on *static* pixels; LPIPS when the package and its weights are present, else null with
  the reason; the static pixels with depth also without the exposure (the map's own colour)
  and averaged apart over keyframes (scored after the map was fitted to them) and the other
  frames (views the map was never fitted to);
- decisions (:class:`DecisionMetrics`) — where ground-truth labels exist, per-frame and
  micro-averaged precision / recall of the ``excluded`` ids against the moving ids
  (:func:`gassidy_core.eval.score_frame` conventions), and per-object counts;
- motion_labels (:class:`MotionLabelMetrics`) — where the sequence has a ground-truth
  trajectory and the run had masks: each (frame, object) labelled moving or still from
  the ground-truth poses and depth (:mod:`gassidy_core.eval.motion_labels`; each frame
  reduced to one point per object as it is processed, labelled at the end) and the
  decisions scored against them (:mod:`gassidy_core.eval.motion_scores`); else a string
  saying why there are none;
- speed (:class:`StageTimes`) — fps (processed frames / wall time) and the mean and total
  of every ``timing_ms`` stage.

Static pixels: pixels of no object that moves in this frame according to the labels
(when the frame has labels), else of no object the run excluded in this frame. The first
is the same pixel set for Gassidy and the baseline, so their static-pixel figures compare.
"""
from __future__ import annotations

import importlib.util
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterable, Mapping

import cv2
import numpy as np

from gassidy_core.errors import DatasetError
from gassidy_core.eval.decisions import FrameLabels, score_frame
from gassidy_core.eval.images import lpips_or_none, psnr, ssim
from gassidy_core.eval.motion_labels import MotionLabeller
from gassidy_core.eval.motion_scores import motion_labels_summary
from gassidy_core.eval.trajectory import Trajectory as EvalTrajectory
from gassidy_core.eval.trajectory import compute_ate
from gassidy_core.segmentation.base import Instance
from gassidy_core.slam.events import FrameProcessed
from gassidy_core.slam.losses import apply_exposure

__all__ = [
    "IMAGE_EVERY", "ImageScores", "ImageMetrics", "DecisionMetrics", "ExclusionByClass", "MotionLabelMetrics",
    "StageTimes", "RunMetrics",
    "static_pixel_mask", "ghost_fraction", "trajectory_metrics", "as_eval_trajectory", "lpips_unavailable_reason",
]

IMAGE_EVERY = 5  # frames between image-quality evaluations (docs/design.md §7)


# ----------------------------------------------------------------------------- helpers


def _mean(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def as_eval_trajectory(traj, name: str = "ground truth") -> EvalTrajectory | None:
    """Any object with ``timestamps`` [N] and ``poses_c2w`` [N, 4, 4] (the data layer's
    Trajectory) as the evaluation Trajectory; None stays None."""
    if traj is None or isinstance(traj, EvalTrajectory):
        return traj
    return EvalTrajectory(np.asarray(traj.timestamps), np.asarray(traj.poses_c2w), name)


def static_pixel_mask(shape_hw: tuple[int, int], instances: Iterable[Instance] | None,
                      dynamic_ids: Iterable[int]) -> np.ndarray:
    """bool [H, W]: True where no instance whose id is in ``dynamic_ids`` covers the pixel.

    Masks of another size than ``shape_hw`` (a render at another resolution) are resized
    nearest-neighbour."""
    h, w = shape_hw
    keep = np.ones((h, w), dtype=bool)
    dyn = {int(i) for i in dynamic_ids}
    for inst in instances or ():
        if int(inst.id) not in dyn:
            continue
        mask = np.asarray(inst.mask, dtype=bool)
        if mask.shape != (h, w):
            mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
        keep &= ~mask
    return keep


def lpips_unavailable_reason() -> str:
    """Why :func:`gassidy_core.eval.lpips_or_none` gives None on this machine."""
    if importlib.util.find_spec("lpips") is None:
        return "the 'lpips' package is not installed (pip install lpips)"
    return ("the LPIPS weights (its linear layers and the torchvision backbone in the torch hub cache) "
            "are not on disk; they are never downloaded during a run")


def trajectory_metrics(timestamps: Iterable[float], poses_c2w: Iterable[np.ndarray], gt) -> dict[str, Any]:
    """ATE of the estimated poses (timestamps [N] s, poses [N, 4, 4] camera-to-world)
    against ``gt`` (any trajectory with timestamps / poses_c2w, or None).

    Keys: ate_rmse_cm, ate_std_cm, ate_mean_cm, ate_median_cm, ate_max_cm, pairs (None
    each when there is no ATE), frames (estimated poses) and note (why there is no ATE,
    else None)."""
    ts = np.asarray(list(timestamps), dtype=np.float64)
    poses = [np.asarray(p, dtype=np.float64) for p in poses_c2w]
    out: dict[str, Any] = {k: None for k in ("ate_rmse_cm", "ate_std_cm", "ate_mean_cm", "ate_median_cm",
                                             "ate_max_cm", "pairs")}
    out["frames"] = int(ts.shape[0])
    out["note"] = None
    gt = as_eval_trajectory(gt)
    finite = [bool(np.all(np.isfinite(p))) for p in poses]
    if gt is None:
        out["note"] = "the sequence has no ground-truth trajectory"
        return out
    if not all(finite):
        # the writer leaves such poses out of trajectory.txt; the ATE matches that file
        ts = ts[np.array(finite, dtype=bool)]
        poses = [p for p, ok in zip(poses, finite) if ok]
    est = EvalTrajectory(ts, np.stack(poses) if poses else np.zeros((0, 4, 4)), "estimate")
    try:
        result = compute_ate(gt, est)
    except DatasetError as exc:
        out["note"] = str(exc)
        return out
    out.update(result.to_dict())
    return out


# ----------------------------------------------------------------------------- images


@dataclass
class ImageScores:
    """Image quality of one evaluated frame (None: nothing to score, or LPIPS unavailable)."""

    frame: int
    psnr_db: float | None
    psnr_static_db: float | None
    ssim: float | None
    ssim_static: float | None
    lpips: float | None
    static_from: str          # "labels" or "excluded": how the static pixels were chosen
    static_fraction: float    # share of the pixels that count as static
    psnr_static_depth_db: float | None = None  # static pixels with valid observed depth
    ghost_fraction: float | None = None  # see ghost_fraction(); None without depth or render depth
    exposure: tuple[float, float] = (0.0, 0.0)  # the (a, b) the render was shown with: exp(a) * colour + b
    psnr_static_depth_without_exposure_db: float | None = None  # the same pixels, the map's own colour
    keyframe: bool | None = None  # the frame is a keyframe: the map was fitted to it before it was scored


#: Rendered depth this far in front of the observed surface is a ghost (metres).
GHOST_MARGIN_M = 0.3
#: Rendered opacity below which a pixel shows no map and cannot be a ghost.
GHOST_MIN_ALPHA = 0.5


def ghost_fraction(rendered_depth: np.ndarray, rendered_alpha: np.ndarray, observed_depth: np.ndarray,
                   object_pixels: np.ndarray) -> float | None:
    """Share of the static pixels (no object's mask, valid observed depth) whose rendered
    depth lies more than ``GHOST_MARGIN_M`` in front of the observed depth: the map draws
    something there that the sensor sees through, e.g. a person who has walked on.

    All arrays [H, W] at one resolution; None when no pixel is static."""
    obs = np.nan_to_num(np.asarray(observed_depth, dtype=np.float64), nan=0.0)
    static = (obs > 0) & ~np.asarray(object_pixels, dtype=bool)
    n = int(static.sum())
    if n == 0:
        return None
    rd = np.asarray(rendered_depth, dtype=np.float64)
    ghost = static & (np.asarray(rendered_alpha) > GHOST_MIN_ALPHA) & (rd > 0) & (rd < obs - GHOST_MARGIN_M)
    return float(ghost.sum()) / n


class ImageMetrics:
    """Rendered-vs-input quality every ``every`` frames (frame indices 0, every, 2 every ...)."""

    def __init__(self, every: int = IMAGE_EVERY, use_lpips: bool = True) -> None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"ImageMetrics: every must be an integer >= 1, got {every!r}")
        self.every = every
        self.use_lpips = use_lpips
        self.rows: list[ImageScores] = []
        self._lpips_note: str | None = None if use_lpips else "LPIPS was switched off for this run"

    def due(self, frame_index: int) -> bool:
        return frame_index % self.every == 0

    def add(self, frame_index: int, rendered, observed, static_mask: np.ndarray | None = None,
            static_from: str = "excluded", valid_depth: np.ndarray | None = None,
            ghosts: float | None = None, exposure: tuple[float, float] = (0.0, 0.0),
            keyframe: bool | None = None) -> ImageScores:
        """Score one frame. rendered: [H, W, 3] float (numpy or torch), the map's own colour,
        or uint8; observed: the input [H, W, 3] (uint8); static_mask: bool [H, W] or None (=
        all); valid_depth: bool [H, W] where the input has depth (None: not scored); ghosts:
        the frame's :func:`ghost_fraction`, recorded as given; exposure: the frame's tracked
        (log gain a, bias b): every score but ``psnr_static_depth_without_exposure_db`` is of
        ``exp(a) * rendered + b`` (clipped to [0, 1]), what the map predicts the camera saw
        (the map's colours are the first frame's brightness; an auto-exposure camera's frames
        differ from it by that affine change, which tracking estimates); keyframe: whether the
        frame is a keyframe (recorded, and the summary's means split by it)."""
        if hasattr(rendered, "detach"):
            rendered = rendered.detach().cpu().numpy()
        rendered = np.asarray(rendered)
        own_colour = rendered
        a, b = float(exposure[0]), float(exposure[1])
        if (a, b) != (0.0, 0.0):
            scale = 255.0 if rendered.dtype == np.uint8 else 1.0
            rendered = np.clip(apply_exposure(rendered.astype(np.float64) / scale, a, b), 0.0, 1.0)
        observed = np.asarray(observed)
        h, w = rendered.shape[:2]
        if observed.shape[:2] != (h, w):  # a render at another resolution than the input
            observed = cv2.resize(observed, (w, h), interpolation=cv2.INTER_AREA)
        if static_mask is not None and static_mask.shape != (h, w):
            static_mask = cv2.resize(static_mask.astype(np.uint8), (w, h),
                                     interpolation=cv2.INTER_NEAREST).astype(bool)
        if valid_depth is not None and valid_depth.shape != (h, w):
            valid_depth = cv2.resize(valid_depth.astype(np.uint8), (w, h),
                                     interpolation=cv2.INTER_NEAREST).astype(bool)
        static_depth = None
        if valid_depth is not None:
            static_depth = valid_depth if static_mask is None else (valid_depth & static_mask)
        lp = None
        if self._lpips_note is None:
            lp = lpips_or_none(rendered, observed)
            if lp is None:
                self._lpips_note = lpips_unavailable_reason()
        row = ImageScores(
            frame=int(frame_index),
            psnr_db=psnr(rendered, observed),
            psnr_static_db=psnr(rendered, observed, static_mask) if static_mask is not None else psnr(rendered, observed),
            ssim=ssim(rendered, observed),
            ssim_static=ssim(rendered, observed, static_mask) if static_mask is not None else ssim(rendered, observed),
            lpips=lp,
            static_from=static_from,
            static_fraction=float(static_mask.mean()) if static_mask is not None else 1.0,
            psnr_static_depth_db=psnr(rendered, observed, static_depth) if static_depth is not None else None,
            ghost_fraction=ghosts,
            exposure=(a, b),
            psnr_static_depth_without_exposure_db=(psnr(own_colour, observed, static_depth)
                                                   if static_depth is not None else None),
            keyframe=None if keyframe is None else bool(keyframe),
        )
        self.rows.append(row)
        return row

    def summary(self) -> dict[str, Any]:
        rows = self.rows
        return {
            "every_n_frames": self.every,
            "frames": len(rows),
            "psnr_db": _mean(r.psnr_db for r in rows),
            "psnr_static_db": _mean(r.psnr_static_db for r in rows),
            "ssim": _mean(r.ssim for r in rows),
            "ssim_static": _mean(r.ssim_static for r in rows),
            "lpips": _mean(r.lpips for r in rows),
            "lpips_note": self._lpips_note if rows else None,
            "psnr_static_depth_db": _mean(r.psnr_static_depth_db for r in rows),
            "psnr_static_depth_without_exposure_db": _mean(r.psnr_static_depth_without_exposure_db for r in rows),
            # a keyframe is scored after the map was fitted to it, another frame is a view the map
            # was never fitted to: which of the scored frames are keyframes moves the mean above
            "psnr_static_depth_db_keyframes": _mean(r.psnr_static_depth_db for r in rows if r.keyframe is True),
            "psnr_static_depth_db_other_frames": _mean(r.psnr_static_depth_db for r in rows if r.keyframe is False),
            "ghost_fraction": _mean(r.ghost_fraction for r in rows),
            "ghost_fraction_max": max((r.ghost_fraction for r in rows if r.ghost_fraction is not None), default=None),
            "per_frame": [asdict(r) for r in rows],
        }


# ----------------------------------------------------------------------------- decisions


class DecisionMetrics:
    """Precision / recall of the excluded ids against ground-truth motion labels."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []
        self.unlabelled = 0
        self.objects: dict[int, dict[str, Any]] = {}

    def add(self, frame_index: int, stem: str, objects: Iterable, labels: FrameLabels | None) -> None:
        """``objects``: the frame's ObjectDecisions (id, class_name, excluded)."""
        objects = list(objects)
        excluded = {int(o.id) for o in objects if o.excluded}
        if labels is None:
            self.unlabelled += 1
            return
        moving_in_view = labels.moving & labels.present
        for o in objects:
            rec = self.objects.setdefault(int(o.id), {"class": o.class_name, "frames_seen": 0, "frames_excluded": 0,
                                                      "frames_moving": 0, "frames_excluded_while_moving": 0})
            rec["frames_seen"] += 1
            rec["frames_excluded"] += int(o.excluded)
            rec["frames_moving"] += int(o.id in moving_in_view)
            rec["frames_excluded_while_moving"] += int(o.excluded and o.id in moving_in_view)
        s = score_frame(stem, excluded, labels)
        self.rows.append({"frame": int(frame_index), "stem": stem, "true_positives": s.true_positives,
                          "false_positives": s.false_positives, "false_negatives": s.false_negatives,
                          "precision": s.precision, "recall": s.recall})

    def summary(self) -> dict[str, Any] | None:
        """None when no processed frame had labels."""
        if not self.rows:
            return None
        tp = sum(r["true_positives"] for r in self.rows)
        fp = sum(r["false_positives"] for r in self.rows)
        fn = sum(r["false_negatives"] for r in self.rows)
        return {
            "frames": len(self.rows),
            "frames_without_labels": self.unlabelled,
            "true_positives": tp, "false_positives": fp, "false_negatives": fn,
            "precision": tp / (tp + fp) if tp + fp else None,   # micro-averaged over frames
            "recall": tp / (tp + fn) if tp + fn else None,
            "objects": {str(k): v for k, v in sorted(self.objects.items())},
            "per_frame": list(self.rows),
        }


class ExclusionByClass:
    """How often the objects of each class were excluded, without any labels (real data).

    Per class: ``pairs`` (frame, object) pairs in view and how many were ``excluded``;
    the same from each object's third frame in view on (``pairs_settled`` /
    ``excluded_settled``: the lifecycle needs a frame or two to decide); ``ids``, the
    distinct instance ids of the class (id churn: compare with the real count); and
    ``dynamic_by`` ({"flows": n, "depth": n, "flows+depth": n}), what made them dynamic."""

    SETTLE_FRAMES = 2  # frames in view before an object's pairs count as settled

    def __init__(self) -> None:
        self._frames_in_view: dict[int, int] = {}
        self._classes: dict[str, dict[str, Any]] = {}

    def add(self, objects: Iterable) -> None:
        for o in objects:
            oid = int(o.id)
            k = self._frames_in_view.get(oid, 0)
            self._frames_in_view[oid] = k + 1
            c = self._classes.setdefault(str(o.class_name), {
                "pairs": 0, "excluded": 0, "pairs_settled": 0, "excluded_settled": 0, "ids": set(), "dynamic_by": {}})
            c["pairs"] += 1
            c["excluded"] += int(bool(o.excluded))
            c["ids"].add(oid)
            if k >= self.SETTLE_FRAMES:
                c["pairs_settled"] += 1
                c["excluded_settled"] += int(bool(o.excluded))
            by = getattr(o, "dynamic_by", "")
            if by:
                c["dynamic_by"][by] = c["dynamic_by"].get(by, 0) + 1

    def summary(self) -> dict[str, Any]:
        out = {}
        for name, c in sorted(self._classes.items()):
            out[name] = {
                "pairs": c["pairs"], "excluded": c["excluded"],
                "share_excluded": c["excluded"] / c["pairs"] if c["pairs"] else None,
                "pairs_settled": c["pairs_settled"], "excluded_settled": c["excluded_settled"],
                "share_excluded_settled": c["excluded_settled"] / c["pairs_settled"] if c["pairs_settled"] else None,
                "ids": len(c["ids"]),
                "ids_in_view_3_frames": sum(1 for i in c["ids"] if self._frames_in_view[i] >= 3),
                "dynamic_by": dict(sorted(c["dynamic_by"].items())),
            }
        return out


class MotionLabelMetrics:
    """The decisions against moving / still labels made from the ground truth (real
    sequences have no labels of their own). Each frame's objects are reduced to one world
    point each as the frame is processed (:meth:`add`: an erosion and a median per object,
    milliseconds); labelling needs the frames after each one too, so it happens in
    :meth:`summary`. Anything that goes wrong here is reported in the summary, never
    raised into the run."""

    def __init__(self, **options) -> None:
        self.labeller = MotionLabeller(**options)
        self.records: list[dict[str, Any]] = []   # the decisions, as decisions.jsonl has them (fields used)
        self.frames_with_masks = 0
        self.error: str | None = None

    def add(self, frame, event: FrameProcessed, instances: list[Instance] | None) -> None:
        self.records.append({"frame": int(event.frame), "objects": [
            {"id": int(o.id), "class": str(o.class_name), "excluded": bool(o.excluded),
             "state": getattr(o, "state", "") or None} for o in event.objects]})
        if instances is None:
            return
        self.frames_with_masks += 1
        if self.error is not None:
            return
        try:
            self.labeller.add(event.frame, frame.timestamp, frame.gt_pose_c2w, frame.depth_m, frame.intrinsics,
                              instances)
        except Exception as exc:  # noqa: BLE001 - a metric must never stop the run
            self.error = f"frame {event.frame}: {type(exc).__name__}: {exc}"

    def summary(self, has_ground_truth: bool) -> dict[str, Any] | str:
        """The ``motion_labels`` object of metrics.json, or why there is none."""
        if not has_ground_truth:
            return "no labels: the sequence has no ground-truth trajectory"
        if self.frames_with_masks == 0:
            return ("no labels: the run had no object masks (no segmenter, or the baseline on a sequence "
                    "without labels of its own, which is not segmented)")
        if self.error is not None:
            return f"no labels: {self.error}"
        if not any(r["objects"] for r in self.records):
            return "no decisions to score: no object reached the run's decisions (the baseline uses none)"
        return motion_labels_summary(self.records, self.labeller.labels(), self.labeller.options())


# ----------------------------------------------------------------------------- speed


class StageTimes:
    """Mean and total milliseconds of every ``timing_ms`` key seen."""

    def __init__(self) -> None:
        self._total: dict[str, float] = {}
        self._count: dict[str, int] = {}

    def add(self, timing_ms: Mapping[str, float]) -> None:
        for key, ms in timing_ms.items():
            self._total[key] = self._total.get(key, 0.0) + float(ms)
            self._count[key] = self._count.get(key, 0) + 1

    def summary(self) -> dict[str, dict[str, float]]:
        """{stage: {"mean_ms", "total_ms", "frames"}}; the mean is over the frames that ran it."""
        return {k: {"mean_ms": self._total[k] / self._count[k], "total_ms": self._total[k], "frames": self._count[k]}
                for k in self._total}


# ----------------------------------------------------------------------------- the run


class RunMetrics:
    """Everything metrics.json holds, fed one processed frame at a time.

    ``gt_trajectory``: the dataset's ground truth (or None); ``info``: extra keys copied to
    the top of the summary (sequence name, mode).
    """

    def __init__(self, gt_trajectory=None, *, every: int = IMAGE_EVERY, use_lpips: bool = True,
                 info: Mapping[str, Any] | None = None) -> None:
        self.gt = as_eval_trajectory(gt_trajectory)
        self.info = dict(info or {})
        self.images = ImageMetrics(every, use_lpips)
        self.decisions = DecisionMetrics()
        self.exclusion = ExclusionByClass()
        self.motion = MotionLabelMetrics()
        self.stages = StageTimes()
        self.timestamps: list[float] = []
        self.poses_c2w: list[np.ndarray] = []
        self._pose_slot: dict[int, int] = {}   # frame index -> its entry in poses_c2w
        self.flag_counts: dict[str, int] = {}

    def refine_poses(self, event) -> None:
        """Keyframes' refined poses (``KeyframePosesRefined``) replace the tracked ones of
        frames already added; the trajectory scores use the refined ones."""
        for frame, pose in zip(event.frames, event.poses_c2w):
            if frame in self._pose_slot:
                self.poses_c2w[self._pose_slot[frame]] = np.asarray(pose, dtype=np.float64).copy()

    @property
    def n_frames(self) -> int:
        return len(self.timestamps)

    def add_frame(self, frame, event: FrameProcessed, labels: FrameLabels | None = None,
                  instances: list[Instance] | None = None) -> None:
        """One processed frame: its input (``frame``: gassidy_core.data.Frame), the core's
        ``event``, its ground-truth labels and the segmenter's ``instances`` (None: the
        frame was not segmented). The image scores of a due frame
        (:meth:`images_due`) come separately, from :meth:`add_images`, once the map holds
        the frame's keyframes."""
        self._pose_slot[event.frame] = len(self.poses_c2w)
        self.timestamps.append(float(event.timestamp))
        self.poses_c2w.append(np.asarray(event.pose_c2w, dtype=np.float64).copy())
        self.stages.add(event.timing_ms)
        for flag in event.flags:
            self.flag_counts[flag] = self.flag_counts.get(flag, 0) + 1
        self.decisions.add(event.frame, frame.stem, event.objects, labels)
        self.exclusion.add(event.objects)
        self.motion.add(frame, event, instances)

    def tracking_counts(self) -> dict[str, int]:
        """Frames ``tracked`` (a pose was accepted), ``lost`` (rejected: the last good pose
        stands and the frame is neither a keyframe nor mapped) and ``recovered`` (tracked
        again after lost ones)."""
        lost = self.flag_counts.get("tracking_rejected", 0)
        return {"tracked": self.n_frames - lost, "lost": lost, "recovered": self.flag_counts.get("recovered", 0)}

    def images_due(self, frame_index: int) -> bool:
        """Is this frame one of those the image scores are taken on (every ``every``-th)?"""
        return self.images.due(frame_index)

    def add_images(self, frame, event: FrameProcessed, instances: list[Instance] | None,
                   labels: FrameLabels | None, render_view: Callable[[np.ndarray], Any]) -> ImageScores:
        """The image scores of a due frame: ``instances`` as the segmenter gave them (None:
        none), ``render_view(pose_c2w) -> RenderOutput`` of a map that holds every keyframe
        up to that frame."""
        if labels is not None:
            dynamic, source = labels.moving & labels.present, "labels"
        else:
            dynamic, source = {o.id for o in event.objects if o.excluded}, "excluded"
        out = render_view(event.pose_c2w)
        rendered = out.color
        h, w = rendered.shape[:2]
        mask = static_pixel_mask((int(h), int(w)), instances, dynamic)
        depth = np.nan_to_num(np.asarray(frame.depth_m, dtype=np.float32), nan=0.0)
        if depth.shape != (h, w):
            depth = cv2.resize(depth, (int(w), int(h)), interpolation=cv2.INTER_NEAREST)
        objects = ~static_pixel_mask((int(h), int(w)), instances, {int(i.id) for i in instances or ()})
        # a render without depth (a colour-only stand-in) has no ghost share to report
        ghosts = ghost_fraction(out.depth.detach().cpu().numpy(), out.alpha.detach().cpu().numpy(), depth, objects) \
            if getattr(out, "depth", None) is not None and getattr(out, "alpha", None) is not None else None
        return self.images.add(event.frame, rendered, frame.rgb, mask, source, valid_depth=depth > 0, ghosts=ghosts,
                               exposure=event.exposure, keyframe=event.keyframe)

    def _motion_labels(self) -> dict[str, Any] | str:
        try:
            return self.motion.summary(self.gt is not None)
        except Exception as exc:  # noqa: BLE001 - the other metrics still matter
            return f"no labels: they could not be computed ({type(exc).__name__}: {exc})"

    def summary(self, wall_s: float) -> dict[str, Any]:
        """The metrics.json ``metrics`` object. ``wall_s``: seconds the frame loop took."""
        n = self.n_frames
        decisions = self.decisions.summary()
        return {
            **self.info,
            "frames": n,
            "trajectory": trajectory_metrics(self.timestamps, self.poses_c2w, self.gt),
            "images": self.images.summary(),
            "decisions": decisions,
            "decisions_note": None if decisions is not None else "no processed frame has ground-truth motion labels",
            "exclusion_by_class": self.exclusion.summary(),
            "motion_labels": self._motion_labels(),
            "flags": dict(self.flag_counts),
            "tracking": self.tracking_counts(),
            "speed": {
                "fps": n / wall_s if wall_s > 0 and n else None,
                "wall_s": float(wall_s),
                "stages_ms": self.stages.summary(),
            },
        }
