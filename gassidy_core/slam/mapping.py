"""Mapping: seeding Gaussians from keyframes and optimising them over a window (docs/design.md §3, §5).

- :meth:`Mapper.initialize`: the first frame's valid pixels, down-sampled, become
  isotropic Gaussians (scale from the point spacing at the median depth, identity
  rotation, opacity 0.5), carrying the object id of their pixel; then
  ``mapping.init_iters`` iterations on that frame.
- :meth:`Mapper.add_keyframe`: prune every Gaussian whose object id is excluded now;
  add Gaussians from the keyframe's valid, non-excluded pixels (1 in
  ``downsample_keyframe``), and more densely (1 in ``downsample_first``) where the map
  does not explain the view yet, so regions a dynamic object hid are filled in once
  visible; optimise over
  the window of recent keyframes with the loss of every excluded object's pixels masked
  out, plus the scale regulariser; drop Gaussians whose opacity fell below
  ``mapping.opacity_prune``; then (``mapping.reseed_excluded``) re-seed every excluded
  object from this keyframe's pixels as *probation* Gaussians fitted to those pixels
  alone. Tracking keeps them out of every loss but the object's own, so the next
  frames test whether the object still moves: if it stopped, its loss behaves like the
  background's, it is classified static and returns after the lifecycle's static frames.
  Without them an object pruned while moving could never look static again.

Camera poses are fixed here (tracking owns them) unless ``mapping.optimise_poses``: then the
window's keyframes but its oldest are refined with the map (:mod:`.window_poses`), and the
refined poses go back in :attr:`MappingStats.refined_poses`. Deterministic: pixel sampling and the
keyframe order use a generator seeded from the keyframe index.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.config import LossConfig, MappingConfig
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import backproject_depth, se3_inverse
from gassidy_core.render import RenderSettings, render, render_map
from gassidy_core.render.culling import ViewSubset, in_view, reaches_boxes
from gassidy_core.slam.adam import TensorAdam
from gassidy_core.slam.losses import apply_exposure, isotropic_scale_regulariser, masked_loss
from gassidy_core.slam.threads import set_thread_team
from gassidy_core.slam.window_poses import WindowPoses

# The paper's seeding factors (32 / 128 on TUM) are for 640x480 frames; at another
# processing resolution the same number of Gaussians is seeded (see seed_gaussians).
REFERENCE_PIXELS = 640 * 480

# Free-space carving compares a Gaussian with the nearest observed depth in this window.
CARVE_WINDOW = 5
# Seeded sigma as a fraction of the grid spacing (0.5 left visible gaps between splats).
SEED_SIGMA_SPACING = 0.6
# A pixel is "explained" by the map when it renders opaque (mapping.explained_alpha) and
# within this fraction of its observed depth.
EXPLAINED_DEPTH_FRAC = 0.05
# Mapping's poses are fixed, so its view culling needs a margin only for the means' drift
# during a fit: 2 cm and no rotation. (Adam moves a mean by at most lr_means per iteration;
# one that drifts into the view from further out is fitted by the next job that sees it.)
MAP_VIEW_TRANSLATION_M = 0.02
#: ``keyframe_ids`` of the Gaussians a tracked frame seeds between keyframes
#: (``mapping.fill_frames``) until a keyframe's mapping job fits them: tracking does not
#: use them before then (a seed's colour and depth come from one frame no fit has checked).
UNFITTED_KEYFRAME = -1
#: The probation fit renders only the Gaussians that can draw in the fitted objects' pixel
#: boxes (the same fit, bit for bit); set False to render every one in view (the tests
#: compare the two).
PROBATION_BOXES = True


@dataclass
class Keyframe:
    """What mapping keeps of a keyframe (processing resolution)."""

    index: int                  # 0-based keyframe count
    frame: int                  # frame index in the sequence
    rgb: Tensor                 # [H, W, 3] float in [0, 1]
    depth_m: Tensor             # [H, W], 0 = invalid
    id_image: Tensor            # [H, W] int64 object ids, 0 = background
    T_w2c: Tensor               # [4, 4] float32 as tracked (refined here with mapping.optimise_poses)
    lam: float
    excluded_ids: set[int] = field(default_factory=set)  # excluded when it was taken
    exposure: tuple[float, float] = (0.0, 0.0)  # (log gain, bias) tracking found for it


@dataclass
class MappingStats:
    n_new: int = 0
    n_pruned_dynamic: int = 0
    n_pruned_opacity: int = 0
    iterations: int = 0
    final_loss: float = float("nan")
    time_ms: float = 0.0
    n_carved: int = 0           # seen through by the keyframe (carve_free_space)
    # mapping.optimise_poses: {frame index: refined world-to-camera pose [4, 4] float64}
    refined_poses: dict[int, Tensor] = field(default_factory=dict)


class Mapper:
    def __init__(self, cfg: MappingConfig, loss_cfg: LossConfig, intrinsics: Intrinsics,
                 render_settings: RenderSettings, seed: int = 0):
        self.cfg = cfg
        self.loss_cfg = loss_cfg
        self.intrinsics = intrinsics
        self.render_settings = render_settings
        self.seed = seed
        self.window: list[Keyframe] = []
        # Called between optimisation iterations for the OpenMP team to use (the mapping
        # thread's team grows while the tracker waits for it); None = keep the caller's.
        self.team: Callable[[], int] | None = None

    # ------------------------------------------------------------------ seeding

    def seed_gaussians(self, kf: Keyframe, factor: int, candidates: Tensor, half_step: bool = False,
                       grid_key: int | None = None) -> GaussianMap:
        """Gaussians at about 1/``factor`` of the candidate pixels (at least one), with
        ``factor`` meant for a 640x480 frame: at a smaller processing resolution the
        effective factor shrinks with the pixel count, so the map gets the paper's density.

        The pixels lie on a grid of step ``sqrt(factor)`` with a random offset per keyframe:
        random picks leave gaps and clumps that a short fit cannot close (seen on TUM fr1 as
        black speckles in the render of the seeding frame itself); a grid covers evenly.

        candidates: Tensor  # [H, W] bool
        half_step           # the keyframe's grid shifted by half a step both ways (between its
                            # points: the first frame's second pass); none where the step is 1
        grid_key            # what picks the grid's random offset (default: the keyframe's index)
        """
        intr = self.intrinsics
        factor, step = self._grid(factor)
        h, w = candidates.shape
        if not bool(candidates.any()):
            return GaussianMap.empty()
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + (kf.index if grid_key is None else grid_key))
        oy, ox = (int(v) for v in torch.randint(step, (2,), generator=g))
        if half_step:
            if step < 2:   # the grid holds every pixel: there is none between its points
                return GaussianMap.empty()
            oy, ox = (oy + step // 2) % step, (ox + step // 2) % step
        on_grid = torch.zeros(h, w, dtype=torch.bool)
        on_grid[oy::step, ox::step] = True
        idx = (candidates & on_grid).reshape(-1).nonzero().squeeze(1)
        if idx.numel() == 0:  # a region smaller than the grid step: one pixel of it
            all_idx = candidates.reshape(-1).nonzero().squeeze(1)
            idx = all_idx[torch.randint(all_idx.numel(), (1,), generator=g)]
        pick = idx
        points_cam, _ = backproject_depth(kf.depth_m, intr)
        pts_cam = points_cam[pick]
        c2w = se3_inverse(kf.T_w2c.to(torch.float64)).to(torch.float32)
        pts = pts_cam @ c2w[:3, :3].T + c2w[:3, 3]
        colors = kf.rgb.reshape(-1, 3)[pick]
        # Neighbours lie ``step`` pixels apart, i.e. step * z / f metres at their depth;
        # sigma = SEED_SIGMA_SPACING of that spacing closes the gaps between them.
        z = pts_cam[:, 2]
        scales = SEED_SIGMA_SPACING * step * z / intr.fx
        return GaussianMap.from_points(pts, colors, scales, kf.id_image.reshape(-1)[pick], keyframe_id=kf.index)

    def _grid(self, factor: int) -> tuple[int, int]:
        """(pixels per seeded Gaussian at the processing size, the seeding grid's step) of a
        ``factor`` meant for a 640x480 frame."""
        intr = self.intrinsics
        pixels = max(1, int(round(factor * intr.width * intr.height / REFERENCE_PIXELS)))
        return pixels, max(1, int(round(np.sqrt(pixels))))

    @staticmethod
    def usable_pixels(kf: Keyframe, excluded_ids: set[int]) -> Tensor:
        """[H, W] bool: pixels with valid depth that belong to none of ``excluded_ids``."""
        excluded = torch.tensor(sorted(excluded_ids), dtype=torch.int64)
        return (kf.depth_m > 0) & ~torch.isin(kf.id_image, excluded)

    def crowded(self, gmap: GaussianMap, kf: Keyframe) -> Tensor:
        """[H, W] bool: pixels whose cell already holds ``mapping.max_density`` times the
        first frame's seeding density of Gaussians on the observed surface (all False when
        the limit is 0).

        Cells are squares of twice the first frame's grid step; a Gaussian counts for the
        cell its mean projects into when its camera depth is within 5 % of the depth
        observed there. A surface seen again from about the same distance therefore stops
        taking new Gaussians once it is that dense in this view, however many pixels the
        render leaves less than opaque; seen from closer (finer detail) it takes more.
        """
        h, w = kf.depth_m.shape
        limit = float(self.cfg.max_density)
        if limit <= 0 or not len(gmap):
            return torch.zeros(h, w, dtype=torch.bool)
        factor, step = self._grid(self.cfg.downsample_first)
        cell = 2 * step
        u, v, z, inside = self._pixels_of_means(gmap, kf)
        u, v, z = u[inside], v[inside], z[inside]
        obs = kf.depth_m[v, u]
        on_surface = (obs > 0) & ((z - obs).abs() < EXPLAINED_DEPTH_FRAC * obs)
        cols = (w + cell - 1) // cell
        n_cells = ((h + cell - 1) // cell) * cols
        counts = torch.bincount((v[on_surface] // cell) * cols + u[on_surface] // cell, minlength=n_cells)
        pixel_cell = (torch.arange(h) // cell)[:, None] * cols + (torch.arange(w) // cell)[None, :]
        return counts[pixel_cell] >= limit * cell * cell / factor

    def fill_pixels(self, gmap: GaussianMap, kf: Keyframe, candidates: Tensor) -> Tensor:
        """[H, W] bool: the ``candidates`` a keyframe seeds at the first frame's density: those
        the map does not explain and whose cell is not yet crowded (``mapping.max_density``)."""
        return self.unexplained(gmap, kf, candidates) & ~self.crowded(gmap, kf)

    def seed_uncovered(self, gmap: GaussianMap, frame: Keyframe, uncovered: Tensor) -> GaussianMap:
        """Gaussians for a tracked frame between keyframes (``mapping.fill_frames``): at the
        first frame's density on its ``uncovered`` pixels ([H, W] bool) whose cell is not yet
        crowded, unfitted (``keyframe_ids`` = :data:`UNFITTED_KEYFRAME`; the next keyframe's
        job fits them and takes them as its own). ``frame``: the frame as a
        :class:`Keyframe` whose ``rgb`` is in the map's brightness; the grid's offset is drawn
        from its frame index."""
        todo = uncovered & ~self.crowded(gmap, frame)
        if not bool(todo.any()):
            return GaussianMap.empty()
        new = self.seed_gaussians(frame, self.cfg.downsample_first, todo, grid_key=frame.frame)
        new.keyframe_ids.fill_(UNFITTED_KEYFRAME)
        return new

    def _pixels_of_means(self, gmap: GaussianMap, kf: Keyframe) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(u, v, z, inside), each [N]: the pixel each Gaussian's mean projects to (rounded),
        its camera depth, and whether it lies in front of the keyframe's camera and in its
        image."""
        h, w = kf.depth_m.shape
        intr = self.intrinsics
        with torch.no_grad():
            T = kf.T_w2c.to(gmap.means.dtype)
            p = gmap.means @ T[:3, :3].T + T[:3, 3]
            z = p[:, 2]
            u = torch.round(intr.fx * p[:, 0] / z.clamp(min=1e-3) + intr.cx).long()
            v = torch.round(intr.fy * p[:, 1] / z.clamp(min=1e-3) + intr.cy).long()
        inside = (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return u, v, z, inside

    def unexplained(self, gmap: GaussianMap, kf: Keyframe, candidates: Tensor) -> Tensor:
        """[H, W] bool: the ``candidates`` pixels the map does not render well yet (not
        opaque, or not at the observed depth), from one render at the keyframe's pose."""
        if len(gmap) == 0:
            return candidates
        with torch.no_grad():
            view = ViewSubset(gmap, kf.T_w2c, self.intrinsics, rotation_rad=0.0,
                              translation_m=MAP_VIEW_TRANSLATION_M)
            out = render(*view.params, kf.T_w2c, self.intrinsics, self.render_settings)
        explained = (out.alpha > self.cfg.explained_alpha) & ((out.depth - kf.depth_m).abs() < EXPLAINED_DEPTH_FRAC * kf.depth_m)
        return candidates & ~explained

    # ------------------------------------------------------------------ optimisation

    def _optimise(self, gmap: GaussianMap, keyframes: list[Keyframe], iters: int, excluded_now: set[int],
                  rng: torch.Generator, only_ids: set[int] | None = None, trainable: Tensor | None = None,
                  boxes: list[tuple[int, int, int, int]] | None = None,
                  poses: WindowPoses | None = None) -> float:
        """Adam on ``keyframes`` (the newest every other iteration) over the Gaussians that
        can reach one of their views (:func:`~gassidy_core.render.culling.in_view`); the
        rest of the map would draw nothing there and keeps its state, so the cost follows
        the window, not the map's size.

        trainable: Tensor  # [N] bool: the only Gaussians that get updates (None = all)
        only_ids           # fit only the pixels of these objects (probation fit) instead of
                           # all pixels but the excluded objects'
        boxes              # with only_ids and trainable: the pixel boxes of those objects in the
                           # one keyframe; the frozen Gaussians that cannot draw in them are left
                           # out of the renders (the same fit, bit for bit, on a smaller map)
        poses              # the keyframes' pose and exposure updates, fitted with the map
        """
        if iters == 0 or len(gmap) == 0:
            return float("nan")
        seen = torch.zeros(len(gmap), dtype=torch.bool)
        for kf in keyframes:
            seen |= in_view(gmap.means, gmap.log_scales, kf.T_w2c, self.intrinsics, rotation_rad=0.0,
                            translation_m=MAP_VIEW_TRANSLATION_M)
        n_seen = int(seen.sum())   # the regulariser averages over these (frozen rows add constants)
        dropped = None
        if boxes is not None and trainable is not None and len(keyframes) == 1:
            reach = reaches_boxes(gmap.means, gmap.log_scales, keyframes[0].T_w2c, self.intrinsics, boxes) | trainable
            dropped = seen & ~reach
            seen &= reach
        if not bool(seen.all()):
            index = seen.nonzero().squeeze(1)
            part = gmap.select(seen)
            loss = self._optimise_all(part, keyframes, iters, excluded_now, rng, only_ids,
                                      None if trainable is None else trainable[index], n_seen, poses)
            with torch.no_grad():
                for name, t in gmap.parameters().items():
                    t.index_copy_(0, index, getattr(part, name))
                if dropped is not None and bool(dropped.any()):
                    # As if they had been in the fit: its end renormalises every quaternion.
                    gmap.quats[dropped] = torch.nn.functional.normalize(gmap.quats[dropped], dim=1)
            return loss
        return self._optimise_all(gmap, keyframes, iters, excluded_now, rng, only_ids, trainable, n_seen, poses)

    def _optimise_all(self, gmap: GaussianMap, keyframes: list[Keyframe], iters: int, excluded_now: set[int],
                      rng: torch.Generator, only_ids: set[int] | None, trainable: Tensor | None,
                      reg_count: int | None = None, poses: WindowPoses | None = None) -> float:
        """:meth:`_optimise` on every Gaussian of ``gmap`` (the regulariser averaged as over
        ``reg_count`` Gaussians, default all of them)."""
        frozen = None if trainable is None else ~trainable
        if len(gmap) == 0:
            return float("nan")
        c = self.cfg
        params = gmap.parameters()
        for t in params.values():
            t.requires_grad_(True)
        optim = TensorAdam([(params["means"], c.lr_means), (params["colors"], c.lr_colors),
                            (params["opacity_logits"], c.lr_opacity), (params["log_scales"], c.lr_scales),
                            (params["quats"], c.lr_rotations)] + (poses.groups() if poses is not None else []))
        newest = keyframes[-1]
        loss_value = float("nan")
        wanted = None if only_ids is None else torch.tensor(sorted(only_ids))
        fit_ids: dict[int, Tensor] = {}   # per keyframe: 1 on the pixels of only_ids (made once)
        for it in range(iters):
            if self.team is not None:
                set_thread_team(self.team())
            # Alternate the newest keyframe with a random one of the window: the new
            # region gets most updates, older views keep it consistent.
            kf = newest if (it % 2 == 0 or len(keyframes) == 1) else keyframes[
                int(torch.randint(len(keyframes) - 1, (1,), generator=rng))]
            T_w2c, exposure = (kf.T_w2c, kf.exposure) if poses is None else (poses.pose(kf), poses.exposure(kf))
            out = render_map(gmap, T_w2c, self.intrinsics, self.render_settings)
            color = apply_exposure(out.color, *exposure)
            if wanted is not None:
                if kf.index not in fit_ids:
                    fit_ids[kf.index] = torch.isin(kf.id_image, wanted).to(torch.int64)
                ids, excl = fit_ids[kf.index], {0}
            else:
                ids, excl = kf.id_image, excluded_now | kf.excluded_ids
            loss = masked_loss(color, out.depth, kf.rgb, kf.depth_m, kf.lam, ids, exclude_ids=excl)
            loss = loss + c.scale_reg * isotropic_scale_regulariser(gmap.log_scales, reg_count)
            if not torch.isfinite(loss):
                break  # keep the last finite state; the next keyframe tries again
            optim.zero_grad()
            loss.backward()
            if frozen is not None:
                for t in params.values():
                    if t.grad is not None:
                        t.grad[frozen] = 0.0
            optim.step()
            loss_value = float(loss.detach())
        for t in params.values():
            t.requires_grad_(False)
        with torch.no_grad():
            gmap.quats.copy_(torch.nn.functional.normalize(gmap.quats, dim=1))
        return loss_value

    def _seed_probation(self, gmap: GaussianMap, kf: Keyframe, excluded_now: set[int]) -> int:
        """Excluded objects, re-seeded from this keyframe's pixels and fitted to them alone.

        The fit renders the whole map on the whole frame (what lies behind an object still
        shows at its edges) and updates only the new Gaussians, all objects in one fit on
        the union of their pixels: each object's Gaussians reach only its own pixels, and
        Adam's steps do not depend on the scale of a parameter's gradient, so one joint fit
        does what one fit per object did at 1/k of the cost (the mapping thread's largest
        item on crowd, with two or three people excluded). Rendering only the objects'
        bounding box was tried: the projection's guard band depends on the image size, so
        the result differed enough to keep a stopped box excluded (tests/test_slam_e2e.py).
        """
        first_new = len(gmap)
        fitted: set[int] = set()
        boxes: list[tuple[int, int, int, int]] = []   # each fitted object's pixel box
        for oid in sorted(excluded_now):
            pixels = kf.id_image == oid
            candidates = pixels & (kf.depth_m > 0)
            if not bool(candidates.any()):
                continue
            gmap.add(self.seed_gaussians(kf, self.cfg.probation_factor, candidates))
            fitted.add(oid)
            ys, xs = pixels.nonzero(as_tuple=True)
            boxes.append((int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())))
        n_new = len(gmap) - first_new
        if n_new:
            trainable = torch.zeros(len(gmap), dtype=torch.bool)
            trainable[first_new:] = True
            rng = torch.Generator().manual_seed(self.seed * 104729 + kf.index * 31)
            self._optimise(gmap, [kf], self.cfg.iters, set(), rng, only_ids=fitted, trainable=trainable,
                           boxes=boxes if PROBATION_BOXES else None)
        return n_new

    # ------------------------------------------------------------------ entry points

    def initialize(self, gmap: GaussianMap, kf: Keyframe) -> MappingStats:
        """Seed the empty map from the first frame and fit it (``init_iters``)."""
        t0 = time.perf_counter()
        self.window = [kf]
        new = self.seed_gaussians(kf, self.cfg.downsample_first, self.usable_pixels(kf, kf.excluded_ids))
        gmap.add(new)
        rng = torch.Generator().manual_seed(self.seed)
        loss = self._optimise(gmap, self.window, self.cfg.init_iters, kf.excluded_ids, rng)
        pruned = self._prune_transparent(gmap)
        n_new, iters = len(new), self.cfg.init_iters
        if self.cfg.init_fill:
            # The fitted first map renders 0.9 opaque on average but above explained_alpha on
            # few pixels (synthetic walking: 2.6 %), so the first keyframe used to seed nearly
            # everywhere and double the map 30 frames in. The same rule on the first frame
            # itself: the map starts at the density keyframes lead it to.
            todo = self.fill_pixels(gmap, kf, self.usable_pixels(kf, kf.excluded_ids))
            fill = self.seed_gaussians(kf, self.cfg.downsample_first, todo, half_step=True)
            if len(fill):
                gmap.add(fill)
                n_new += len(fill)
                loss = self._optimise(gmap, self.window, self.cfg.iters, kf.excluded_ids, rng)
                pruned += self._prune_transparent(gmap)
                iters += self.cfg.iters
        if self.cfg.reseed_excluded and kf.excluded_ids:
            # Objects not yet known to be static: their own probation copies, not background.
            n_new += self._seed_probation(gmap, kf, kf.excluded_ids)
        return MappingStats(n_new, 0, pruned, iters, loss, (time.perf_counter() - t0) * 1e3)

    def add_keyframe(self, gmap: GaussianMap, kf: Keyframe, excluded_now: set[int]) -> MappingStats:
        """Prune excluded objects, add new Gaussians, optimise the window (docs/design.md §5)."""
        t0 = time.perf_counter()
        gmap.keyframe_ids[gmap.keyframe_ids == UNFITTED_KEYFRAME] = kf.index   # fitted from this job on
        n_dyn = gmap.prune(gmap.select_objects(excluded_now)) if excluded_now else 0
        n_carved = self.carve_free_space(gmap, kf)
        # docs/design.md §5: Gaussians from the keyframe's valid, non-dynamic pixels (1 in
        # downsample_keyframe; mapping.seed_explained); plus, where the map does not explain
        # the view yet (new or disoccluded surface), the first frame's density, so such
        # regions are covered. Without seed_explained only the latter: the map grows with
        # new surface, not with every keyframe of a surface seen many times. (Also seeding
        # explained pixels whose colour is off by > 0.1 was tried: crowd 3.74 against 3.42
        # cm, synthetic walking no better; not kept.)
        keep = self.usable_pixels(kf, excluded_now | kf.excluded_ids)
        todo = self.fill_pixels(gmap, kf, keep)
        n_new = 0
        passes = [(todo, self.cfg.downsample_first)]
        if self.cfg.seed_explained:
            passes.insert(0, (keep, self.cfg.downsample_keyframe))
        for candidates, factor in passes:
            if bool(candidates.any()):
                new = self.seed_gaussians(kf, factor, candidates)
                gmap.add(new)
                n_new += len(new)
        self.window = (self.window + [kf])[-self.cfg.window_size:]
        rng = torch.Generator().manual_seed(self.seed * 7919 + kf.index)
        poses = None
        if self.cfg.optimise_poses and len(self.window) > 1:
            poses = WindowPoses(self.window, self.cfg.lr_pose_translation, self.cfg.lr_pose_rotation)
        loss = self._optimise(gmap, self.window, self.cfg.iters, excluded_now, rng, poses=poses)
        refined = poses.write_back() if poses is not None else {}
        if self.cfg.reseed_excluded and excluded_now:
            n_new += self._seed_probation(gmap, kf, excluded_now)
        pruned = self._prune_transparent(gmap, protect=gmap.select_objects(excluded_now))
        return MappingStats(n_new, n_dyn, pruned, self.cfg.iters, loss, (time.perf_counter() - t0) * 1e3, n_carved,
                            refined)

    def carve_free_space(self, gmap: GaussianMap, kf: Keyframe) -> int:
        """Remove the Gaussians this keyframe sees through (free-space carving, as
        volumetric fusion does): a Gaussian whose mean projects into the view with camera
        depth more than ``carve_margin_m`` in front of *every* observed depth in the
        ``CARVE_WINDOW`` x ``CARVE_WINDOW`` pixels around it. The sensor measured a surface
        behind it, so nothing is there any more: a person who walked on, under any id.
        Taking the nearest depth of the window spares Gaussians on a foreground edge that
        project onto the background next to it; any hole in the window spares the Gaussian
        (no evidence). Returns the number removed."""
        margin = float(self.cfg.carve_margin_m)
        if margin <= 0 or not len(gmap):
            return 0
        d = torch.where(kf.depth_m > 0, kf.depth_m, torch.zeros_like(kf.depth_m))
        # Nearest observed depth around each pixel, 0 where any pixel of the window is a hole.
        big = torch.where(d > 0, d, torch.full_like(d, float("inf")))
        pad = CARVE_WINDOW // 2
        nearest = -torch.nn.functional.max_pool2d(-big[None, None], CARVE_WINDOW, stride=1, padding=pad)[0, 0]
        has_hole = torch.nn.functional.max_pool2d((d <= 0).float()[None, None], CARVE_WINDOW, stride=1,
                                                  padding=pad)[0, 0] > 0
        nearest = torch.where(has_hole | ~torch.isfinite(nearest), torch.zeros_like(nearest), nearest)
        u, v, z, inside = self._pixels_of_means(gmap, kf)
        obs = torch.zeros_like(z)
        obs[inside] = nearest[v[inside], u[inside]]
        seen_through = inside & (obs > 0) & (z < obs - margin)
        return gmap.prune(seen_through) if bool(seen_through.any()) else 0

    def _prune_transparent(self, gmap: GaussianMap, protect: Tensor | None = None) -> int:
        if not len(gmap):
            return 0
        low = gmap.opacities < self.cfg.opacity_prune
        return gmap.prune(low & ~protect if protect is not None else low)
