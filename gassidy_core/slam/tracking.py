"""Camera tracking with rendering loss flows (docs/design.md §4 steps 1 and 4).

The pose is a world-to-camera transform ``T``; each phase optimises a tangent vector
``xi = (rho, phi)`` applied on the left, ``exp(xi) @ T_start`` (Adam, separate learning
rates for translation and rotation, as MonoGS). Map tensors are not optimised here.

- :meth:`Tracker.coarse`: K iterations on the background loss only; the loss of every
  component (background and each object) is recorded at every iteration — the rendering
  loss flows the dynamics decision reads.
- :meth:`Tracker.fine`: the background plus the objects the lifecycle table lets in,
  until its loss has reached no new minimum for ``fine_patience`` iterations (or
  ``fine_max_iters``); the pose of the lowest loss is its result. Adam's step length is
  bounded by its learning rate, not by the distance to the optimum, so a stop on the step
  norm ended the phase wherever the decayed rate fell below the tolerance, converged or not.

A non-finite loss or pose stops the phase (flagged); it keeps the last finite pose, the
fine phase the finite one of lowest loss.
Pixels the map does not cover (rendered opacity below 0.5) take no part in the depth
term: their rendered depth is not a measurement of the pose.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.config import TrackingConfig
from gassidy_core.data.resize import downscale_depth
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_exp_np
from gassidy_core.render import RenderOutput, RenderSettings
from gassidy_core.render.culling import ViewSubset, within_cull_margin
from gassidy_core.slam.adam import Adam
from gassidy_core.slam.centre_prior import fuse_centre_prior, loss_curvature
from gassidy_core.slam.dynamics import LossFlows
from gassidy_core.slam.losses import PixelSets, pixel_sets
from gassidy_core.slam.pose_loss import pose_loss
EXPOSURE_LR = 0.01  # Adam rate of the exposure (a, b), as MonoGS's tracking


@dataclass
class TrackingFrame:
    """One frame at tracking resolution, prepared once and reused by every iteration."""

    rgb: Tensor                 # [H, W, 3] float in [0, 1]
    depth_m: Tensor             # [H, W] metres, 0 = invalid
    intrinsics: Intrinsics      # at this resolution
    sets: PixelSets             # background + one set per object, in ``object_ids`` order
    object_ids: list[int]       # objects present in the frame
    lam: float                  # lambda_a of the frame
    id_image: Tensor | None = None  # [H, W] int64 ids at this resolution (-1 = unusable)


def resize_ids(id_image: np.ndarray, width: int, height: int) -> np.ndarray:
    """An instance-id image [H, W] at another size (nearest, so ids stay integers), int32."""
    import cv2

    return cv2.resize(np.asarray(id_image, np.int32), (width, height), interpolation=cv2.INTER_NEAREST)


def fine_weights(sets: PixelSets, object_weight: str) -> np.ndarray:
    """Each set's weight [1 + M] in the fine phase's loss, the background's 1
    (``tracking.object_weight``): ``equal`` gives every object 1, as the paper's
    ``L_B + sum_j L_O(j)``; ``pixels`` gives it its pixels over the background's, so the
    weighted sum of the sets' mean losses is the background's scale times the mean over
    all their pixels, and a small object counts as little as its pixels do."""
    if object_weight == "equal":
        return np.ones(1 + sets.n_objects)
    counts = sets.pixel_counts()
    return counts / max(counts[0], 1.0)


def make_tracking_frame(rgb_u8: np.ndarray, depth_m: np.ndarray, id_image: np.ndarray, object_ids: list[int],
                        intrinsics: Intrinsics, lam: float, scale: float) -> TrackingFrame:
    """Downscale a frame for tracking (area for colour; block means of agreeing valid
    depth at the same pixel centres, so no hole or edge is averaged into a surface; nearest
    for ids, so masks keep integer ids)."""
    import cv2

    w = max(8, int(round(intrinsics.width * scale)))
    h = max(8, int(round(intrinsics.height * scale)))
    if (w, h) != (intrinsics.width, intrinsics.height):
        rgb_u8 = cv2.resize(rgb_u8, (w, h), interpolation=cv2.INTER_AREA)
        depth_m = downscale_depth(depth_m, w, h)
        id_image = resize_ids(id_image, w, h)
        intrinsics = intrinsics.scaled(w, h)
    ids_t = torch.as_tensor(id_image.astype(np.int64))
    return TrackingFrame(
        rgb=torch.as_tensor(rgb_u8, dtype=torch.float32) / 255.0,
        depth_m=torch.as_tensor(np.nan_to_num(depth_m, nan=0.0), dtype=torch.float32),
        intrinsics=intrinsics,
        sets=pixel_sets(ids_t, object_ids),
        object_ids=list(object_ids),
        lam=lam,
        id_image=ids_t,
    )


def tracking_pyramid(rgb_u8: np.ndarray, depth_m: np.ndarray, id_image: np.ndarray, object_ids: list[int],
                     intrinsics: Intrinsics, lam: float, scale: float, levels: int) -> list[TrackingFrame]:
    """The frame at ``scale`` and ``levels - 1`` halvings below it, finest first; each
    level is downscaled from the processing-resolution frame itself. The coarse phase runs
    on the last (its cost is mostly per pixel: 8.7 -> 6.4 ms per iteration at 80x60 against
    160x120 on two cores), the fine phase on the first."""
    return [make_tracking_frame(rgb_u8, depth_m, id_image, object_ids, intrinsics, lam, scale / 2 ** k)
            for k in range(levels)]


def depth_outliers(rendered_depth: np.ndarray, observed_depth: np.ndarray, usable: np.ndarray,
                   factor: float) -> np.ndarray:
    """The usable pixels whose depth the map contradicts by more than ``factor`` times the
    median disagreement of the usable pixels with valid depth (as SplaTAM's tracking).

    rendered_depth, observed_depth: np.ndarray  # [H, W] metres (observed 0 = invalid)
    usable: np.ndarray                           # [H, W] bool, the pixels judged
    returns: np.ndarray                          # [H, W] bool
    """
    judged = usable & (observed_depth > 0) & (rendered_depth > 0)
    if not judged.any():
        return np.zeros_like(judged)
    err = np.abs(rendered_depth - observed_depth)
    return judged & (err > factor * float(np.median(err[judged])))


def without_depth(frame: TrackingFrame, outliers: np.ndarray | None) -> TrackingFrame:
    """``frame`` with the observed depth of ``outliers`` (processing size, bool [H, W])
    removed: those pixels keep their colour term and lose their depth term."""
    if outliers is None or not outliers.any():
        return frame
    h, w = frame.depth_m.shape
    drop = torch.from_numpy(resize_ids(outliers.astype(np.int32), w, h) > 0)
    return replace(frame, depth_m=frame.depth_m.masked_fill(drop, 0.0))


@dataclass
class PhaseResult:
    T_w2c: Tensor                       # [4, 4] float64, the pose after the phase
    iterations: int
    losses: np.ndarray                  # [iterations, 1 + M] every component's loss per iteration
    converged: bool = False
    nonfinite: bool = False
    last_render: RenderOutput | None = field(default=None, repr=False)
    time_ms: float = 0.0
    exposure: tuple[float, float] = (0.0, 0.0)  # (log gain a, bias b) after the phase
    optimizer: "Adam | None" = field(default=None, repr=False)  # its state after the phase


class Tracker:
    def __init__(self, cfg: TrackingConfig, render_settings: RenderSettings):
        self.cfg = cfg
        self.render_settings = render_settings

    def _optimise(self, gmap: GaussianMap, T_start: Tensor, frame: TrackingFrame, weights: np.ndarray,
                  max_iters: int, patience: int | None, lr_decay: float = 1.0,
                  exposure: tuple[float, float] = (0.0, 0.0), lr_scale: float = 1.0,
                  warm: Adam | None = None, keep_lowest: bool | None = None) -> PhaseResult:
        """Minimise ``sum_c weights[c] * L_c`` over the pose; record every L_c per iteration.

        weights: np.ndarray  # [1 + M] 1 for the components that drive the pose, 0 otherwise
        patience         # stop once the driving loss has made no new minimum for this many
                         # iterations and return the pose of the minimum (None: run all
                         # ``max_iters``, as the coarse phase does)
        exposure         # (a, b) to start from; optimised with the pose when tracking.exposure
        warm             # an earlier phase's optimizer whose moment estimates this one goes on from
        keep_lowest      # return the iterate of the lowest driving loss rather than the last
                         # step (default: when there is a patience)
        """
        t0 = time.perf_counter()
        T_start = T_start.to(torch.float64)
        T_start_np = T_start.numpy()
        # xi = (rho, phi) and the exposure (a, b) in one vector, each with its own Adam rate.
        lr = np.array([self.cfg.lr_translation] * 3 + [self.cfg.lr_rotation] * 3, dtype=np.float64) * lr_scale
        lr = np.concatenate([lr, [EXPOSURE_LR if self.cfg.exposure else 0.0] * 2])
        state = np.concatenate([np.zeros(6), np.asarray(exposure, dtype=np.float64)])
        optim = Adam(lr) if warm is None else warm.continued(lr)
        history: list[np.ndarray] = []
        good, good_start = state.copy(), T_start_np  # last pose (and exposure) whose loss was finite
        best, best_start, best_loss, best_it = state.copy(), T_start_np, np.inf, 0  # lowest driving loss
        best_view = None
        converged = nonfinite = False
        # The Gaussians that can reach the view from around the start pose, once per phase.
        subset, objective = self._objective(gmap, T_start_np, frame)
        used = weights > 0
        if keep_lowest is None:
            keep_lowest = patience is not None

        it = 0
        for it in range(1, max_iters + 1):
            # Pixel counts (co-visibility) only where the phase may end: every iteration of a
            # phase that keeps its lowest, else the last (objective.output renders them if it
            # ends early).
            comp = objective.evaluate(state[:6], T_start_np, (float(state[6]), float(state[7])),
                                      counts=keep_lowest or it == max_iters)
            history.append(comp)
            driving = comp[used]
            # NaN = an empty pixel set (no evidence, contributes nothing); inf = broken.
            if np.isinf(driving).any():
                nonfinite = True  # keep the last pose that gave a finite loss
                break
            if np.isnan(driving).all():
                break  # no pixel of the driving components: nothing to optimise on
            good, good_start = state.copy(), T_start_np
            if keep_lowest:
                total = float(np.nansum(driving))
                if total < best_loss:
                    best, best_start, best_loss, best_it = state.copy(), T_start_np, total, it
                    best_view = (subset, objective.output)   # its render, for the co-visibility
                elif patience is not None and it - best_it >= patience:
                    converged = True
                    break
            g_xi, g_expo = objective.gradient(weights)
            grad = np.concatenate([g_xi, g_expo])
            if not np.isfinite(grad).all():
                nonfinite = True
                break
            state = optim.step(state, grad)
            if lr_decay != 1.0:
                # Adam's steps stay near the learning rate however close the optimum is;
                # shrinking it lets the fine phase settle instead of jittering around it.
                optim.lr *= lr_decay
            if not within_cull_margin(state[:6]):
                # The pose left the margin the subset was culled for: cull again around it,
                # so the Gaussians at the image's edge that it now sees are drawn.
                T_start_np = se3_exp_np(state[:6]) @ T_start_np
                state[:6] = 0.0
                subset, objective = self._objective(gmap, T_start_np, frame)
        # A phase that keeps its lowest loss returns that iterate; one that does not keeps its
        # last step; one that hit a non-finite loss falls back to the last pose with a finite loss.
        if keep_lowest and best_loss < np.inf:
            final, start = best, best_start
        elif nonfinite or not history:
            final, start = good, good_start
        else:
            final, start = state, T_start_np
        T = torch.from_numpy(se3_exp_np(final[:6]) @ start)
        losses = np.stack(history) if history else np.zeros((0, weights.size))
        if final is best and best_view is not None:
            subset, last_render = best_view
        else:
            last_render = objective.output
        if last_render is not None:
            last_render = subset.whole_map_output(last_render)
        return PhaseResult(T, it, losses, converged, nonfinite, last_render,
                           (time.perf_counter() - t0) * 1e3, (float(final[6]), float(final[7])), optim)

    def _objective(self, gmap: GaussianMap, T_start_np: np.ndarray, frame: TrackingFrame):
        """(subset, pose loss): the Gaussians that can reach the view from around
        ``T_start_np`` (world-to-camera) and the loss over poses relative to it."""
        subset = ViewSubset(gmap, torch.from_numpy(T_start_np).to(torch.float32), frame.intrinsics)
        return subset, pose_loss(subset.params, frame.rgb, frame.depth_m, frame.sets, frame.lam, frame.intrinsics,
                                 self.render_settings, self.cfg.exposure)

    def background_loss(self, gmap: GaussianMap, T_w2c: Tensor, frame: TrackingFrame,
                        exposure: tuple[float, float] = (0.0, 0.0)) -> float:
        """The background loss L_B at one pose (no gradient): how well the map explains
        the frame from there. NaN when no background pixel is usable."""
        with torch.no_grad():
            T_np = T_w2c.to(torch.float64).numpy()
            _, objective = self._objective(gmap, T_np, frame)
            return float(objective.evaluate(np.zeros(6), T_np, exposure, counts=False)[0])

    def coarse(self, gmap: GaussianMap, T_start: Tensor, frame: TrackingFrame,
               exposure: tuple[float, float] = (0.0, 0.0)) -> tuple[PhaseResult, LossFlows]:
        """K iterations on the background loss; returns the phase (its pose: the iterate of
        the lowest loss, or the last step, ``tracking.coarse_pose``) and the loss flows."""
        weights = np.zeros(1 + len(frame.object_ids))
        weights[0] = 1.0
        res = self._optimise(gmap, T_start, frame, weights, self.cfg.coarse_iters, patience=None,
                             exposure=exposure, keep_lowest=self.cfg.coarse_pose == "lowest")
        flows = None
        if res.losses.shape[0] >= 2:
            flows = LossFlows(
                background=res.losses[:, 0].copy(),
                objects={oid: res.losses[:, 1 + k].copy() for k, oid in enumerate(frame.object_ids)},
            )
        return res, flows

    def _fine_weights(self, frame: TrackingFrame, included_ids: set[int]) -> np.ndarray:
        used = np.array([1.0] + [1.0 if oid in included_ids else 0.0 for oid in frame.object_ids])
        return used * fine_weights(frame.sets, self.cfg.object_weight)

    def fine(self, gmap: GaussianMap, T_start: Tensor, frame: TrackingFrame, included_ids: set[int],
             exposure: tuple[float, float] = (0.0, 0.0), coarse: PhaseResult | None = None) -> PhaseResult:
        """``L_B + sum_{j included} L_O(j)`` until it has made no new minimum for
        ``fine_patience`` iterations; the pose of its minimum. With
        ``tracking.fine_warm_start``, Adam goes on from ``coarse``'s moments."""
        weights = self._fine_weights(frame, included_ids)
        return self._optimise(gmap, T_start, frame, weights, self.cfg.fine_max_iters,
                              patience=self.cfg.fine_patience,
                              lr_decay=self.cfg.fine_lr_decay, exposure=exposure, lr_scale=self.cfg.fine_lr_scale,
                              warm=coarse.optimizer if (self.cfg.fine_warm_start and coarse is not None) else None)

    def with_centre_prior(self, gmap: GaussianMap, fine: PhaseResult, frame: TrackingFrame, included_ids: set[int],
                          centre_prev: np.ndarray) -> PhaseResult:
        """``fine`` with its pose fused with the last camera centre ``centre_prev`` (world,
        [3]) by the fine loss's own curvature (``tracking.centre_prior``;
        :mod:`gassidy_core.slam.centre_prior`); its render stays the fine phase's."""
        t0 = time.perf_counter()
        T = fine.T_w2c.to(torch.float64).numpy()
        _, objective = self._objective(gmap, T, frame)
        H, level = loss_curvature(objective, T, self._fine_weights(frame, included_ids), fine.exposure)
        step = fuse_centre_prior(T, H, level, centre_prev, self.cfg.centre_prior)
        return replace(fine, T_w2c=torch.from_numpy(step.T_w2c),
                       time_ms=fine.time_ms + (time.perf_counter() - t0) * 1e3)
