"""Keyframes seed only the pixels the map does not explain (``Mapper.unexplained``: opacity
above ``mapping.explained_alpha`` and depth within 5 %). How far that bounds the map
depends on the threshold (issue 11, target 3): at 0.5 a room seen again and again from a
wobbling camera adds next to nothing after the first frame; at the default 0.95 the
first frame's fitted map leaves many pixels between the two, and keyframes keep filling
them. Both are asserted, so a change in either shows."""
from __future__ import annotations

import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.config import load_config
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_inverse
from gassidy_core.render import RenderSettings, render_map
from gassidy_core.slam.mapping import EXPLAINED_DEPTH_FRAC, Keyframe, Mapper

W, H = 80, 60


def _keyframe(index: int, f) -> Keyframe:
    T = se3_inverse(torch.as_tensor(f.gt_pose_c2w)).float()
    return Keyframe(index, f.index, torch.as_tensor(f.rgb, dtype=torch.float32) / 255, torch.as_tensor(f.depth_m),
                    torch.zeros(H, W, dtype=torch.int64), T, 0.9)


def _static_room(*sets: str) -> tuple[int, list[int], int]:
    """(Gaussians the first frame seeded, Gaussians each of 12 later keyframes added, the
    map's size at the end): the static synthetic room, keyframes 5 frames apart at their
    ground-truth poses."""
    seq = generate_sequence("static", n_frames=61, width=W, height=H, seed=1)
    cfg = load_config("synthetic", list(sets))
    mapper = Mapper(cfg.mapping, cfg.loss, seq.frames[0].intrinsics, RenderSettings())
    gmap = GaussianMap.empty()
    seeded = mapper.initialize(gmap, _keyframe(0, seq.frames[0])).n_new
    added = [mapper.add_keyframe(gmap, _keyframe(i, seq.frames[5 * i]), set()).n_new for i in range(1, 13)]
    return seeded, added, len(gmap)


def test_a_static_room_seen_again_barely_grows_the_map_at_explained_alpha_half():
    seeded, added, n_end = _static_room("mapping.explained_alpha=0.5")
    assert max(added) < 0.05 * seeded, added
    assert n_end < 1.25 * seeded, (seeded, added, n_end)


def test_at_the_default_explained_alpha_keyframes_keep_filling_the_fitted_map():
    """What the long run's growth comes from (README, long run): measured at 80x60, the
    first keyframe adds half as many as the first frame seeded and the map ends 90 %
    larger. If this stops holding, the default has become bounded: update the README."""
    seeded, added, n_end = _static_room()
    assert added[0] > 0.3 * seeded and n_end > 1.5 * seeded, (seeded, added, n_end)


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
