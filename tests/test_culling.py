"""View culling (gassidy_core/render/culling.py) and its use by tracking and mapping: what
is culled draws nothing, from the pose and from poses within the margin, so the renders
and the fits are those of the whole map."""
from __future__ import annotations

import math

import numpy as np
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.config import load_config
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_exp
from gassidy_core.render import RenderSettings, render, render_map
from gassidy_core.render.culling import ViewSubset, in_view, reaches_boxes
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


BOXES = [(4, 6, 21, 25), (47, 33, 71, 52)]   # (x0, y0, x1, y1), inclusive pixel indices


def _in_boxes(shape) -> torch.Tensor:
    inside = torch.zeros(shape, dtype=torch.bool)
    for x0, y0, x1, y1 in BOXES:
        inside[y0:y1 + 1, x0:x1 + 1] = True
    return inside


def test_gaussians_kept_out_of_the_boxes_draw_nothing_in_them():
    gmap = scattered_map(seed=4)
    T = torch.eye(4)
    keep = reaches_boxes(gmap.means, gmap.log_scales, T, K, BOXES)
    seen = in_view(gmap.means, gmap.log_scales, T, K, rotation_rad=0.0, translation_m=0.0)
    assert 0.05 < float(keep[seen].float().mean()) < 0.8   # of those in view, some are kept and many are not
    inside = _in_boxes((K.height, K.width))
    dropped = render_map(gmap.select(~keep), T, K)
    assert float(dropped.alpha[inside].max()) == 0.0
    assert float(dropped.alpha[~inside].max()) > 0.5      # ... while they do draw elsewhere
    whole = render_map(gmap, T, K)
    part = render_map(gmap.select(keep), T, K)
    assert torch.equal(whole.color[inside], part.color[inside]) and torch.equal(whole.depth[inside], part.depth[inside])


def test_the_probation_fit_on_the_boxes_is_the_fit_on_the_whole_view(monkeypatch):
    """The probation fit renders only what can draw in the objects' boxes: the same
    Gaussians to the last bit as when it renders every one in view, on fewer of them."""
    import gassidy_core.slam.mapping as mapping

    gmap = scattered_map(seed=5)
    T = torch.eye(4)
    target = render_map(gmap, T, K)
    ids = torch.zeros(K.height, K.width, dtype=torch.int64)
    for k, (x0, y0, x1, y1) in enumerate(BOXES):
        ids[y0:y1 + 1, x0:x1 + 1] = 5 + k
    rgb = (target.color.detach() * 0.6 + 0.2).clamp(0, 1)
    depth = torch.where(target.alpha.detach() > 0.5, target.depth.detach(), torch.zeros_like(target.depth))
    kf = Keyframe(1, 3, rgb, depth, ids, T, 0.9)
    cfg = load_config("base")
    assert cfg.mapping.scale_reg > 0                       # the regulariser's average is part of the test
    sizes: list[int] = []
    real = mapping.render_map
    monkeypatch.setattr(mapping, "render_map", lambda g, *a, **k: sizes.append(len(g)) or real(g, *a, **k))
    maps = {}
    for boxes in (False, True):
        monkeypatch.setattr(mapping, "PROBATION_BOXES", boxes)
        sizes.clear()
        g = gmap.clone()
        n_new = Mapper(cfg.mapping, cfg.loss, K, RenderSettings())._seed_probation(g, kf, {5, 6})
        assert n_new > 0 and len(g) == len(gmap) + n_new
        maps[boxes] = (g, max(sizes))
    (whole, n_whole), (boxed, n_boxed) = maps[False], maps[True]
    assert n_boxed < 0.9 * n_whole                         # the fit rendered fewer Gaussians ...
    for name, t in whole.parameters().items():             # ... and gave the same map
        assert torch.equal(t, getattr(boxed, name)), name
    assert not torch.equal(whole.colors[len(gmap):], whole.colors[len(gmap):].mean(0).expand(n_new, 3))


def test_a_phase_that_leaves_the_margin_culls_again_and_draws_the_whole_map():
    """The frame was seen turned 15 degrees from the start pose, beyond the 12 the start's
    subset is good for: as the phase turns there it must cull again, so that Gaussians the
    start's subset left out (they reach the image only from the new pose) are drawn."""
    from gassidy_core.slam.tracking import Tracker, make_tracking_frame

    gmap = scattered_map(seed=3)
    T_seen = se3_exp(torch.tensor([0.0, 0.0, 0.0, 0.0, math.radians(15.0), 0.0], dtype=torch.float64)).float()
    seen = render_map(gmap, T_seen, K)
    rgb = (seen.color.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
    depth = (seen.depth * (seen.alpha > 0.5)).numpy().astype(np.float32)
    tf = make_tracking_frame(rgb, depth, np.zeros(depth.shape, np.int32), [], K, 0.9, 1.0)
    cfg = load_config("synthetic", ["tracking.coarse_iters=100", "tracking.exposure=false"]).tracking
    phase = Tracker(cfg, RenderSettings())._optimise(gmap, torch.eye(4, dtype=torch.float64), tf, np.ones(1),
                                                     cfg.coarse_iters, patience=None)
    turned = float(torch.linalg.matrix_norm(phase.T_w2c[:3, :3] - torch.eye(3, dtype=torch.float64)))
    assert turned > 2 * math.sin(math.radians(12.0) / 2) * math.sqrt(2), "the phase stayed in the margin: the test shows nothing"
    culled_at_start = ~in_view(gmap.means, gmap.log_scales, torch.eye(4), K)
    drawn = phase.last_render.visible_counts > 0          # indexed like the whole map
    assert bool((drawn & culled_at_start).any())
