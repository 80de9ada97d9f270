"""View culling (gassidy_core/render/culling.py) and its use by tracking and mapping: what
is culled draws nothing, from the pose and from poses within the margin, so the renders
and the fits are those of the whole map."""
from __future__ import annotations

import numpy as np
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.config import load_config
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_exp
from gassidy_core.render import RenderSettings, render, render_map
from gassidy_core.render.culling import ViewSubset, in_view
from gassidy_core.slam.mapping import Keyframe, Mapper

K = Intrinsics(fx=60.0, fy=60.0, cx=39.5, cy=29.5, width=80, height=60)


def scattered_map(n: int = 3000, seed: int = 0) -> GaussianMap:
    """Gaussians all around the camera (at the origin, looking down +z), many behind it or
    outside the view, some straddling the image plane."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([8.0, 6.0, 8.0])
    scales = torch.exp(torch.empty(n).uniform_(-4.0, -1.5, generator=g))
    colors = torch.rand(n, 3, generator=g)
    gmap = GaussianMap.from_points(means, colors, scales, torch.zeros(n, dtype=torch.int64), keyframe_id=0)
    gmap.opacity_logits.fill_(4.0)   # nearly opaque: the largest footprints
    return gmap


def test_culled_gaussians_draw_nothing_from_any_pose_within_the_margin():
    gmap = scattered_map()
    T = torch.eye(4)
    keep = in_view(gmap.means, gmap.log_scales, T, K)
    assert 0.1 < float(keep.float().mean()) < 0.9          # the test culls something and keeps something
    culled = gmap.select(~keep)
    rng = np.random.default_rng(1)
    # Poses up to 10 degrees and 5 cm away: the most a frame may move before tracking rejects it.
    for _ in range(6):
        xi = torch.tensor(np.concatenate([rng.normal(size=3) * 0.03, rng.normal(size=3) * 0.1]), dtype=torch.float64)
        xi[3:] *= min(1.0, np.radians(10) / float(xi[3:].norm()))
        xi[:3] *= min(1.0, 0.05 / float(xi[:3].norm()))
        out = render_map(culled, (se3_exp(xi) @ T.double()).float(), K)
        assert float(out.alpha.max()) == 0.0


def test_a_view_subset_renders_the_whole_map_exactly():
    gmap = scattered_map(seed=2)
    T = torch.eye(4)
    view = ViewSubset(gmap, T, K)
    assert len(view) < len(gmap)
    whole = render_map(gmap, T, K)
    part = view.whole_map_output(render(*view.params, T, K))
    assert torch.equal(whole.color, part.color) and torch.equal(whole.depth, part.depth)
    assert torch.equal(whole.visible_counts, part.visible_counts)   # counts indexed like the whole map


def test_mapping_fits_the_window_s_gaussians_and_leaves_the_rest_alone():
    gmap = scattered_map(seed=3)
    T = torch.eye(4)
    target = render_map(gmap, T, K)
    rgb = (target.color.detach() * 0.5 + 0.25).clamp(0, 1)   # a different colour: the fit moves something
    kf = Keyframe(0, 0, rgb, target.depth.detach(), torch.zeros(K.height, K.width, dtype=torch.int64), T, 0.9)
    cfg = load_config("base", ["mapping.scale_reg=0"])
    mapper = Mapper(cfg.mapping, cfg.loss, K, RenderSettings())
    before = gmap.clone()
    seen = in_view(gmap.means, gmap.log_scales, T, K, rotation_rad=0.0, translation_m=0.02)
    mapper._optimise(gmap, [kf], 5, set(), torch.Generator().manual_seed(0))
    for name in ("means", "colors", "opacity_logits", "log_scales"):
        a, b = getattr(before, name), getattr(gmap, name)
        assert torch.equal(a[~seen], b[~seen]), name              # out of every view: untouched
    assert not torch.equal(before.colors[seen], gmap.colors[seen])
    # The same fit on the seen Gaussians alone gives the same Gaussians.
    alone = before.select(seen)
    mapper._optimise_all(alone, [kf], 5, set(), torch.Generator().manual_seed(0), None, None)
    assert torch.equal(alone.colors, gmap.colors[seen]) and torch.equal(alone.means, gmap.means[seen])
