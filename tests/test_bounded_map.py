"""Keyframes seed only the pixels the map does not explain (``Mapper.unexplained``: opacity
above ``mapping.explained_alpha`` and depth within 5 %). How far that bounds the map
depends on the threshold (the long run's bound, docs/performance.md): at 0.5 a room seen again and again from a
wobbling camera adds next to nothing after the first frame; at the default 0.95 the
first frame's fitted map leaves many pixels between the two, and keyframes keep filling
them. ``mapping.max_density`` (1.5 by default; 0 = off) stops seeding where
a cell of the view already holds that many times the first frame's density. Each is
asserted, so a change shows."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.config import load_config
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_inverse
from gassidy_core.render import RenderSettings, render_map
from gassidy_core.slam.mapping import EXPLAINED_DEPTH_FRAC, Keyframe, Mapper

W, H = 80, 60
# One Gaussian per 8 pixels at 80x60 (a grid step of 3), as the default factor gives at
# 320x240: the default seeds every pixel at 80x60, which leaves no room between grid points.
COARSE_SEEDING = ["mapping.downsample_first=512"]


def _keyframe(index: int, f) -> Keyframe:
    T = se3_inverse(torch.as_tensor(f.gt_pose_c2w)).float()
    return Keyframe(index, f.index, torch.as_tensor(f.rgb, dtype=torch.float32) / 255, torch.as_tensor(f.depth_m),
                    torch.zeros(H, W, dtype=torch.int64), T, 0.9)


def _static_room(*sets: str) -> tuple[int, list[int], list[int]]:
    """(Gaussians the first frame seeded, Gaussians each of 12 later keyframes added, the
    map's size after each of them): the static synthetic room, keyframes 5 frames apart
    at their ground-truth poses."""
    seq = generate_sequence("static", n_frames=61, width=W, height=H, seed=1)
    cfg = load_config("synthetic", list(sets))
    mapper = Mapper(cfg.mapping, cfg.loss, seq.frames[0].intrinsics, RenderSettings())
    gmap = GaussianMap.empty()
    seeded = mapper.initialize(gmap, _keyframe(0, seq.frames[0])).n_new
    added, sizes = [], []
    for i in range(1, 13):
        added.append(mapper.add_keyframe(gmap, _keyframe(i, seq.frames[5 * i]), set()).n_new)
        sizes.append(len(gmap))
    return seeded, added, sizes


@pytest.fixture(scope="module")
def uncapped_room():
    """Neither the density cap nor the first frame's fill: how the map grew before them."""
    return _static_room("mapping.max_density=0", "mapping.init_fill=false")


def test_a_static_room_seen_again_barely_grows_the_map_at_explained_alpha_half():
    seeded, added, sizes = _static_room("mapping.explained_alpha=0.5")
    assert max(added) < 0.05 * seeded, added
    assert sizes[-1] < 1.25 * seeded, (seeded, added, sizes)


def test_at_the_default_explained_alpha_keyframes_keep_filling_the_fitted_map(uncapped_room):
    """What the long run's growth comes from (docs/performance.md, long runs), without the density cap:
    measured at 80x60, the first keyframe adds half as many as the first frame seeded and
    the map ends 90 % larger. If this stops holding, the threshold alone bounds the map:
    update docs/design.md §5."""
    seeded, added, sizes = uncapped_room
    assert added[0] > 0.3 * seeded and sizes[-1] > 1.5 * seeded, (seeded, added, sizes)


def test_max_density_slows_the_growth_once_the_surface_is_dense(uncapped_room):
    """mapping.max_density 1.5 (the default): measured at 80x60, the last six keyframes
    grow the map by 3.0 % instead of 6.3 %, and it ends 7 % smaller."""
    _, _, free = uncapped_room
    _, _, capped = _static_room("mapping.init_fill=false")
    assert load_config("synthetic").mapping.max_density == 1.5
    late_free, late_capped = free[-1] - free[5], capped[-1] - capped[5]
    assert capped[-1] < 0.97 * free[-1], (capped, free)
    assert late_capped < 0.7 * late_free, (capped, free)


def test_unexplained_is_the_per_pixel_rule_of_one_render():
    """Against the rule written out on the render: a pixel is unexplained unless the map
    renders it more opaque than explained_alpha and within 5 % of the observed depth."""
    K = Intrinsics(60.0, 60.0, 15.5, 11.5, 32, 24)
    g = torch.Generator().manual_seed(3)
    n = 200
    pts = torch.stack([torch.rand(n, generator=g) * 1.2 - 0.6, torch.rand(n, generator=g) * 0.9 - 0.45,
                       2.0 + 0.3 * torch.rand(n, generator=g)], 1)
    gmap = GaussianMap.from_points(pts, torch.full_like(pts, 0.5), torch.full((n,), 0.06), 0, 0, opacity=0.5)
    depth = torch.full((24, 32), 2.1)
    depth[:, :10] = 3.0              # the map is far off the observed depth here
    kf = Keyframe(0, 0, torch.zeros(24, 32, 3), depth, torch.zeros(24, 32, dtype=torch.int64), torch.eye(4), 0.9)
    candidates = torch.ones(24, 32, dtype=torch.bool)
    candidates[0] = False
    out = render_map(gmap, torch.eye(4), K, RenderSettings())   # opacity 0.5 each: overlaps reach 0.75, 0.875...
    for alpha in (0.95, 0.6, 0.3):
        cfg = load_config("base", [f"mapping.explained_alpha={alpha}"])
        got = Mapper(cfg.mapping, cfg.loss, K, RenderSettings()).unexplained(gmap, kf, candidates)
        explained = (out.alpha > alpha) & ((out.depth - depth).abs() < EXPLAINED_DEPTH_FRAC * depth)
        assert torch.equal(got, candidates & ~explained), alpha
        assert 0 < int(got.sum()) < int(candidates.sum())   # the case is not trivial at this alpha


def test_crowded_counts_the_gaussians_on_the_observed_surface_per_cell_as_a_naive_loop():
    K = Intrinsics(50.0, 50.0, 19.5, 14.5, 40, 30)
    cfg = load_config("base", ["mapping.downsample_first=1024", "mapping.max_density=1.5"])
    mapper = Mapper(cfg.mapping, cfg.loss, K, RenderSettings())
    factor = round(1024 * 40 * 30 / (640 * 480))        # 4 pixels per Gaussian here: grid step 2, cells 4x4
    cell, need = 4, 1.5 * 16 / factor                   # 6 Gaussians on the surface make a cell crowded
    depth = torch.full((30, 40), 2.0)
    depth[:, 30:] = 0.0                                 # no depth: nothing counts there
    g = torch.Generator().manual_seed(5)
    n = 900
    u = torch.rand(n, generator=g) * 44 - 2             # some project outside the image
    v = torch.rand(n, generator=g) * 34 - 2
    z = torch.where(torch.rand(n, generator=g) < 0.7, torch.full((n,), 2.0) + 0.05 * torch.randn(n, generator=g),
                    torch.full((n,), 1.0))             # 30 % well in front of the surface
    pts = torch.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], 1)
    gmap = GaussianMap.from_points(pts, torch.full_like(pts, 0.5), torch.full((n,), 0.01), 0, 0)
    kf = Keyframe(0, 0, torch.zeros(30, 40, 3), depth, torch.zeros(30, 40, dtype=torch.int64), torch.eye(4), 0.9)
    got = mapper.crowded(gmap, kf)
    counts: dict[tuple[int, int], int] = {}
    for x, y, d in zip(u.tolist(), v.tolist(), z.tolist()):
        pu, pv = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
        if 0 <= pu < 40 and 0 <= pv < 30 and depth[pv, pu] > 0 and abs(d - float(depth[pv, pu])) < 0.05 * float(depth[pv, pu]):
            counts[(pv // cell, pu // cell)] = counts.get((pv // cell, pu // cell), 0) + 1
    want = torch.tensor([[counts.get((y // cell, x // cell), 0) >= need for x in range(40)] for y in range(30)])
    assert torch.equal(got, want)
    assert 0 < int(want.sum()) < want.numel()
    off = Mapper(load_config("base", ["mapping.max_density=0"]).mapping, cfg.loss, K, RenderSettings())
    assert not bool(off.crowded(gmap, kf).any())       # max_density 0: no limit


def test_the_first_frame_is_filled_where_its_own_fit_leaves_it_unexplained():
    """mapping.init_fill: after the first fit, the frame's unexplained pixels are seeded
    once more, on the grid shifted by half a step (between the first pass's points, none on
    them), and the map then explains much more of its own frame; off, the first frame is
    seeded once."""
    seq = generate_sequence("static", n_frames=2, width=W, height=H, seed=1)
    kf = _keyframe(0, seq.frames[0])
    maps, explained = {}, {}
    for fill in (False, True):
        cfg = load_config("synthetic", [f"mapping.init_fill={str(fill).lower()}"] + COARSE_SEEDING)
        mapper = Mapper(cfg.mapping, cfg.loss, seq.frames[0].intrinsics, RenderSettings())
        gmap = GaussianMap.empty()
        stats = mapper.initialize(gmap, kf)
        maps[fill] = gmap
        usable = mapper.usable_pixels(kf, set())
        explained[fill] = 1.0 - float(mapper.unexplained(gmap, kf, usable).sum()) / float(usable.sum())
        if fill:
            assert stats.iterations == cfg.mapping.init_iters + cfg.mapping.iters
        else:
            assert stats.iterations == cfg.mapping.init_iters
    assert len(maps[True]) > 1.3 * len(maps[False])
    assert explained[True] > explained[False] + 0.2, explained   # measured 0.53 -> 0.83 at 80x60
    # The second pass seeds between the first pass's points: no two Gaussians were seeded
    # from the same pixel (their means start on distinct rays; after the fit they stay apart).
    cfg = load_config("synthetic", COARSE_SEEDING)
    mapper = Mapper(cfg.mapping, cfg.loss, seq.frames[0].intrinsics, RenderSettings())
    everything = torch.ones(H, W, dtype=torch.bool) & (kf.depth_m > 0)
    first = mapper.seed_gaussians(kf, cfg.mapping.downsample_first, everything)
    second = mapper.seed_gaussians(kf, cfg.mapping.downsample_first, everything, half_step=True)
    d = torch.cdist(first.means, second.means)
    assert float(d.min()) > 0.0 and len(second) > 0.5 * len(first)
    # Where the grid holds every pixel (the default factor at 80x60: step 1) there is
    # nothing between its points, and the fill adds nothing.
    fine = load_config("synthetic")
    fine_mapper = Mapper(fine.mapping, fine.loss, seq.frames[0].intrinsics, RenderSettings())
    assert fine_mapper._grid(fine.mapping.downsample_first)[1] == 1
    assert len(fine_mapper.seed_gaussians(kf, fine.mapping.downsample_first, everything, half_step=True)) == 0


def test_the_first_frames_fill_brings_forward_what_the_first_keyframe_added(uncapped_room):
    """With the fill and the cap, measured at 80x60 (grid step 3): the first frame seeds
    630 instead of 309, the first keyframe then adds 80 instead of 308, and twelve
    keyframes later the map is within a few per cent of the unfilled one's size (772
    against 739): the early map is the size the run keeps, not half of it."""
    seeded, added, sizes = _static_room(*COARSE_SEEDING)
    seeded_once, added_once, sizes_once = _static_room("mapping.init_fill=false", *COARSE_SEEDING)
    assert seeded > 1.3 * seeded_once
    assert added[0] < 0.15 * seeded and added_once[0] > 0.3 * seeded_once, (added, added_once)
    assert abs(sizes[-1] - sizes_once[-1]) < 0.08 * sizes_once[-1], (sizes, sizes_once)
