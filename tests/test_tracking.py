"""Tracking and the per-frame system on synthetic frames with exact ground truth."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from gassidy_core.config import load_config
from gassidy_core.data.synthetic import generate_sequence
from gassidy_core.gaussians import GaussianMap
from gassidy_core.geometry import se3_exp, se3_inverse, se3_log
from gassidy_core.render import RenderSettings, render_map
from gassidy_core.slam.events import FrameProcessed, KeyframeAdded
from gassidy_core.slam.mapping import Keyframe, Mapper
from gassidy_core.slam.metrics import RunMetrics
from gassidy_core.slam.system import SlamSystem
from gassidy_core.slam.tracking import Tracker, depth_outliers, fine_weights, make_tracking_frame, without_depth

W, H = 160, 120


@pytest.fixture(scope="module")
def static_map():
    """A map fitted to one static synthetic frame at its ground-truth pose."""
    f = generate_sequence("static", n_frames=1, width=W, height=H, seed=1).frames[0]
    # 64 at 640x480 = 4 pixels per Gaussian here. One seeding pass (no init_fill): the
    # tests below are about the tracker on a map fitted to one frame; with the fill's
    # denser map the second case ends at 0.68 cm instead of under 0.5.
    cfg = load_config("synthetic", ["mapping.downsample_first=64", "tracking.resolution_scale=1.0",
                                    "mapping.init_fill=false"])
    T_gt = se3_inverse(torch.as_tensor(f.gt_pose_c2w))
    gmap = GaussianMap.empty()
    kf = Keyframe(0, 0, torch.as_tensor(f.rgb, dtype=torch.float32) / 255, torch.as_tensor(f.depth_m),
                  torch.zeros(H, W, dtype=torch.int64), T_gt.float(), 0.9)
    Mapper(cfg.mapping, cfg.loss, f.intrinsics, RenderSettings()).initialize(gmap, kf)
    tf = make_tracking_frame(f.rgb, f.depth_m, np.zeros((H, W), np.int64), [], f.intrinsics, 0.9, 1.0)
    return cfg, gmap, tf, T_gt


@pytest.mark.parametrize("xi", [
    [0.02, -0.015, 0.015, 0.02, -0.02, 0.015],     # 2.9 cm, 1.8 deg
    [0.01, 0.025, -0.015, 0.025, 0.015, -0.01],    # 3.1 cm, 1.8 deg
])
def test_tracking_recovers_a_perturbed_pose(static_map, xi):
    cfg, gmap, tf, T_gt = static_map
    T0 = se3_exp(torch.tensor(xi, dtype=torch.float64)) @ T_gt
    tracker = Tracker(cfg.tracking, RenderSettings())
    coarse, flows = tracker.coarse(gmap, T0, tf)
    fine = tracker.fine(gmap, coarse.T_w2c, tf, set(), coarse=coarse)  # as SlamSystem: warm-started
    err = se3_log(fine.T_w2c @ se3_inverse(T_gt))
    assert float(err[:3].norm()) < 0.005, f"translation error {100 * float(err[:3].norm()):.3f} cm"
    assert np.degrees(float(err[3:].norm())) < 0.2
    assert coarse.iterations == cfg.tracking.coarse_iters
    assert flows.background.shape == (cfg.tracking.coarse_iters,)
    # The coarse phase decreases the background loss it optimises.
    assert flows.background[-1] < 0.7 * flows.background[0]


def test_fine_phase_stops_on_its_loss_and_returns_the_pose_of_its_minimum(static_map):
    """The fine phase ends once ``fine_patience`` iterations brought no new minimum of its
    loss, and its pose is the minimum's: the loss re-evaluated there (with the phase's
    exposure) is the lowest it recorded, whatever the last step did."""
    cfg, gmap, tf, T_gt = static_map
    tracker = Tracker(cfg.tracking, RenderSettings())
    T0 = se3_exp(torch.tensor([0.01, -0.008, 0.006, 0.01, -0.01, 0.005], dtype=torch.float64)) @ T_gt
    fine = tracker.fine(gmap, T0, tf, set())
    recorded = fine.losses[:, 0]
    best = int(np.argmin(recorded))
    assert fine.converged and fine.iterations < cfg.tracking.fine_max_iters
    assert fine.iterations == best + 1 + cfg.tracking.fine_patience   # stopped exactly patience after it
    assert best + 1 < fine.iterations and recorded[-1] > recorded[best]  # the last pose was not the best
    at_result = tracker.background_loss(gmap, fine.T_w2c, tf, fine.exposure)
    assert at_result == pytest.approx(recorded[best], rel=1e-5)
    assert at_result < tracker.background_loss(gmap, T0, tf)


def test_nonfinite_loss_keeps_the_last_finite_pose(static_map, monkeypatch):
    cfg, gmap, tf, T_gt = static_map
    import gassidy_core.slam.tracking as tracking

    real = tracking.pose_loss

    class BreaksOnThird:
        def __init__(self, *args):
            self.inner, self.calls = real(*args), 0

        def evaluate(self, xi, T, expo, counts=True):
            self.calls += 1
            out = self.inner.evaluate(xi, T, expo)
            return out * float("inf") if self.calls == 3 else out

        def gradient(self, weights):
            return self.inner.gradient(weights)

        @property
        def output(self):
            return self.inner.output

    monkeypatch.setattr(tracking, "pose_loss", BreaksOnThird)
    T0 = se3_exp(torch.tensor([0.01, 0, 0, 0, 0, 0], dtype=torch.float64)) @ T_gt
    res = Tracker(cfg.tracking, RenderSettings()).fine(gmap, T0, tf, set())
    assert res.nonfinite and res.iterations == 3
    assert torch.isfinite(res.T_w2c).all()
    # Two finite evaluations: the pose is the lower of those two, not the one the third broke on.
    at_result = Tracker(cfg.tracking, RenderSettings()).background_loss(gmap, res.T_w2c, tf, res.exposure)
    assert at_result == pytest.approx(float(np.min(res.losses[:2, 0])), rel=1e-5)


def test_system_processes_frames_and_publishes_typed_events():
    seq = generate_sequence("walking", n_frames=4, width=80, height=60, seed=0)
    cfg = load_config("synthetic", ["tracking.coarse_iters=5", "tracking.fine_max_iters=5", "mapping.init_iters=10",
                                    "mapping.iters=5", "keyframes.max_gap=2"])
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    seen = []
    system.bus.subscribe(seen.append)
    for f in seq.frames:
        ev = system.process(f, f.extras["instances"])
        assert isinstance(ev, FrameProcessed) and np.isfinite(ev.pose_c2w).all()
    system.finish()   # the keyframe the mapping thread is still on, if any, publishes its event
    frames = [e for e in seen if isinstance(e, FrameProcessed)]
    keyframes = [e for e in seen if isinstance(e, KeyframeAdded)]
    assert [e.frame for e in frames] == [0, 1, 2, 3]
    assert keyframes and keyframes[0].frame == 0          # the first frame is a keyframe
    assert frames[0].iterations == (0, 0)                 # the first frame only seeds the map
    later = frames[1]
    assert later.iterations[0] == 5 and len(later.background_loss_flow) == 4
    assert {o.id for o in later.objects} <= {1, 2}
    for o in later.objects:
        assert len(o.loss_flow) == 4 and 0.0 <= o.p_dynamic <= 1.0
    assert len(system.poses_c2w) == 4 and system.n_keyframes == len(keyframes)


def test_baseline_ignores_instances():
    seq = generate_sequence("walking", n_frames=2, width=64, height=48, seed=0)
    cfg = load_config("synthetic", ["slam.dynamic=false", "tracking.coarse_iters=3", "tracking.fine_max_iters=2",
                                    "mapping.init_iters=5"])
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    events = [system.process(f, f.extras["instances"]) for f in seq.frames]
    assert all(e.objects == [] for e in events)
    assert system.gaussians.object_ids.unique().tolist() == [0]  # no object ids in the map


def test_frame_without_valid_depth_tracks_on_colour_and_says_so():
    seq = generate_sequence("static", n_frames=2, width=64, height=48, seed=0)
    cfg = load_config("synthetic", ["tracking.coarse_iters=3", "tracking.fine_max_iters=2", "mapping.init_iters=5"])
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    system.process(seq.frames[0], [])
    f = seq.frames[1]
    f.depth_m = np.zeros_like(f.depth_m)
    ev = system.process(f, [])
    assert "no_valid_depth" in ev.flags and ev.lambda_a == 1.0
    assert np.isfinite(ev.pose_c2w).all()



def test_tracking_pyramid_halves_each_level_and_keeps_the_ids():
    from gassidy_core.slam.tracking import tracking_pyramid

    f = generate_sequence("walking", n_frames=1, width=160, height=120, seed=0).frames[0]
    ids = np.zeros((120, 160), np.int64)
    ids[40:80, 60:100] = 7
    levels = tracking_pyramid(f.rgb, f.depth_m, ids, [7], f.intrinsics, 0.9, 0.5, 3)
    assert [(lv.intrinsics.width, lv.intrinsics.height) for lv in levels] == [(80, 60), (40, 30), (20, 15)]
    for lv in levels:
        assert lv.object_ids == [7] and set(lv.id_image.unique().tolist()) == {0, 7}
        assert lv.intrinsics.fx == pytest.approx(f.intrinsics.fx * lv.intrinsics.width / 160)


def test_coarse_phase_runs_on_the_coarsest_level_and_fine_on_the_finest(monkeypatch):
    seq = generate_sequence("walking", n_frames=3, width=80, height=60, seed=0)
    cfg = load_config("synthetic", ["tracking.coarse_iters=3", "tracking.fine_max_iters=3", "mapping.init_iters=5",
                                    "mapping.iters=3", "tracking.resolution_scale=1.0", "tracking.pyramid_levels=2",
                                    "mapping.threaded=false"])
    sizes = {"coarse": [], "fine": []}
    real_coarse, real_fine = Tracker.coarse, Tracker.fine

    def coarse(self, gmap, T, tf, *a, **k):
        sizes["coarse"].append(tf.intrinsics.width)
        return real_coarse(self, gmap, T, tf, *a, **k)

    def fine(self, gmap, T, tf, *a, **k):
        sizes["fine"].append(tf.intrinsics.width)
        return real_fine(self, gmap, T, tf, *a, **k)

    monkeypatch.setattr(Tracker, "coarse", coarse)
    monkeypatch.setattr(Tracker, "fine", fine)
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    for f in seq.frames:
        ev = system.process(f, f.extras["instances"])
        assert np.isfinite(ev.pose_c2w).all()
    system.finish()
    assert sizes == {"coarse": [40, 40], "fine": [80, 80]}


def test_numpy_adam_follows_torch_adam_with_a_rate_per_entry_and_decay():
    from gassidy_core.slam.tracking import Adam

    rng = np.random.default_rng(7)
    lr = np.array([0.005, 0.005, 0.005, 0.002, 0.002, 0.002, 0.01, 0.0])
    x0 = rng.normal(size=8)
    ours, ref = Adam(lr), [torch.tensor(x0[i:i + 1]) for i in range(8)]
    opt = torch.optim.Adam([{"params": [p], "lr": float(r)} for p, r in zip(ref, lr)])
    x = x0.copy()
    for _ in range(30):
        g = rng.normal(size=8) * rng.choice([1e-4, 1.0, 30.0])
        x = ours.step(x, g)
        for p, gi in zip(ref, g):
            p.grad = torch.tensor([gi])
        opt.step()
        ours.lr *= 0.97
        for group in opt.param_groups:
            group["lr"] *= 0.97
    expected = np.array([float(p) for p in ref])
    assert np.allclose(x, expected, rtol=0, atol=1e-12), (x - expected)
    assert x[7] == x0[7] and not np.allclose(x[:7], x0[:7])


def test_warm_started_fine_phase_does_not_kick_the_converged_coarse_pose(static_map):
    """A fresh Adam's first step is the full learning rate on every coordinate, whatever
    the gradient: from a coarse pose already at the optimum it kicks the pose away. Going
    on from the coarse phase's moments (tracking.fine_warm_start) steps by what the
    gradient history says."""
    cfg, gmap, tf, T_gt = static_map
    tracker = Tracker(cfg.tracking, RenderSettings())
    coarse, _ = tracker.coarse(gmap, T_gt, tf)
    moves = {}
    for warm in (False, True):
        # The phase's first step itself (the fine phase would return the start if that step
        # raised the loss): one iteration, no patience, at the fine phase's rates.
        step = tracker._optimise(gmap, coarse.T_w2c, tf, np.ones(1), 1, patience=None,
                                 lr_scale=cfg.tracking.fine_lr_scale, warm=coarse.optimizer if warm else None)
        moves[warm] = float(se3_log(step.T_w2c @ se3_inverse(coarse.T_w2c)).norm())
    full_rate = cfg.tracking.fine_lr_scale * min(cfg.tracking.lr_translation, cfg.tracking.lr_rotation)
    assert moves[False] > 0.9 * full_rate * 6 ** 0.5, moves
    assert moves[True] < 0.5 * moves[False], moves


def test_a_dropped_frame_jump_is_lost_once_then_recovered_and_never_mapped(tmp_path):
    """Ten frames missing from a camera moving 1.2 cm per frame: the frame after the gap is
    13 cm away, beyond the 10 cm per-frame cap, so it is rejected; it must not become a
    keyframe, and the next frame (cap: two frames' motion since the last good pose) must
    be tracked again instead of every later frame being compared with the stale pose."""
    path = tmp_path / "path.txt"
    path.write_text("".join(f"{k / 30:.6f} {0.012 * k:.6f} 0 0 0 0 0 1\n" for k in range(40)))
    seq = generate_sequence("static", n_frames=30, width=W, height=H, seed=0, camera_path=path)
    cfg = load_config("synthetic", ["mapping.init_iters=30", "mapping.iters=10", "mapping.threaded=false"])
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    keyframes = []
    system.bus.subscribe(lambda e: keyframes.append(e.frame) if isinstance(e, KeyframeAdded) else None)
    kept = list(range(0, 6)) + list(range(16, 21))
    events, errors = {}, {}
    metrics = RunMetrics(use_lpips=False)
    for k in kept:
        f = seq.frames[k]
        events[k] = system.process(f, [])
        metrics.add_frame(f, events[k], None, [])
        gt = np.linalg.inv(seq.frames[0].gt_pose_c2w) @ f.gt_pose_c2w
        errors[k] = float(np.linalg.norm(events[k].pose_c2w[:3, 3] - gt[:3, 3]))
    system.finish()
    assert "tracking_rejected" in events[16].flags
    assert np.allclose(events[16].pose_c2w, events[5].pose_c2w)      # the last good pose stands ...
    assert not events[16].keyframe and 16 not in keyframes            # ... and is never mapped
    assert "recovered" in events[17].flags
    assert all("tracking_rejected" not in events[k].flags for k in kept[7:])
    assert metrics.summary(1.0)["tracking"] == {"tracked": len(kept) - 1, "lost": 1, "recovered": 1}
    before = max(errors[k] for k in range(1, 6))
    assert max(errors[k] for k in kept[7:]) < before + 0.01, (errors, "tracked again to the error before the gap")


def test_depth_outliers_are_the_pixels_far_beyond_the_frames_median_disagreement():
    """Judged on the usable pixels with valid observed and rendered depth, in units of the
    frame's own median disagreement: the same pixels at any depth scale."""
    rng = np.random.default_rng(0)
    observed = rng.uniform(1.0, 3.0, (60, 80))
    rendered = observed + rng.normal(0.0, 0.01, observed.shape)
    rendered[10:30, 20:40] -= 0.5                  # an unmasked mover in front of the map
    usable = np.ones_like(observed, dtype=bool)
    usable[12, 25] = False                         # not judged: left alone
    observed[14, 25] = 0.0                         # no observed depth: not an outlier
    expected = np.zeros_like(usable)
    expected[10:30, 20:40] = True
    expected[12, 25] = expected[14, 25] = False
    for scale in (1.0, 10.0):
        got = depth_outliers(rendered * scale, observed * scale, usable, 10.0)
        assert np.array_equal(got, expected)
    assert not depth_outliers(rendered, observed, np.zeros_like(usable), 10.0).any()


def test_tracking_without_the_depth_outliers_is_not_pulled_by_an_unmasked_mover(static_map):
    """A block of the frame half a metre nearer than the map (something moving that no
    mask covers) pulls the pose when its depth counts; with the pixels the map
    contradicts beyond ten median disagreements at the start pose left out of the depth
    term (as SlamSystem does), the pose comes back to where the clean frame takes it."""
    cfg, gmap, tf, T_gt = static_map
    depth = tf.depth_m.clone()
    depth[20:90, 30:100] -= 0.5
    corrupted = replace(tf, depth_m=depth)
    # A start pose 1 cm / 0.3 deg off, as the last frame's pose is: the median disagreement
    # there is about a centimetre, so the block stands out.
    T0 = se3_exp(torch.tensor([0.008, -0.005, 0.004, 0.004, -0.003, 0.002], dtype=torch.float64)) @ T_gt
    start = render_map(gmap, T0.float(), tf.intrinsics, RenderSettings())
    outliers = depth_outliers(start.depth.numpy(), depth.numpy(), np.ones(depth.shape, bool), 10.0)
    block = np.zeros(depth.shape, bool)
    block[20:90, 30:100] = True
    assert outliers[block].mean() > 0.5 and outliers[~block].mean() < 0.05   # most of it, little else
    tracker = Tracker(cfg.tracking, RenderSettings())

    def error_cm(frame):
        coarse, _ = tracker.coarse(gmap, T0, frame)
        fine = tracker.fine(gmap, coarse.T_w2c, frame, set(), coarse=coarse)
        return 100 * float(se3_log(fine.T_w2c @ se3_inverse(T_gt))[:3].norm())

    clean, pulled, robust = error_cm(tf), error_cm(corrupted), error_cm(without_depth(corrupted, outliers))
    assert robust < 0.5, f"{robust:.2f} cm with the outliers left out"
    # The block's pull (0.08-0.10 cm here, whichever coarse pose) is gone without its depth.
    assert pulled - clean > 0.05, f"{pulled:.2f} cm with the block's depth, {clean:.2f} cm on the clean frame"
    assert abs(robust - clean) < 0.25 * (pulled - clean), (
        f"{robust:.2f} cm without the outliers, {clean:.2f} clean, {pulled:.2f} with them")


def test_a_guess_that_leads_both_phases_astray_is_retried_from_the_previous_pose(monkeypatch):
    """A start pose 9 cm and 9 deg off (within the per-frame cap, beyond the phases' reach,
    as when a fast turn stops): neither phase lands on a pose the map explains better than
    the last one. The frame must not be lost: both phases again from the previous pose track it."""
    import gassidy_core.slam.system as system_module

    seq = generate_sequence("static", n_frames=8, width=W, height=H, seed=0)
    cfg = load_config("synthetic", ["mapping.init_iters=60", "mapping.iters=10", "mapping.threaded=false"])
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    def error(ev, k):
        gt = np.linalg.inv(seq.frames[0].gt_pose_c2w) @ seq.frames[k].gt_pose_c2w
        return float(np.linalg.norm(ev.pose_c2w[:3, 3] - gt[:3, 3]))

    before = max(error(system.process(f, []), k) for k, f in enumerate(seq.frames[:5]))
    off = se3_exp(torch.tensor([0.09, 0.0, 0.0, 0.0, np.radians(9.0), 0.0], dtype=torch.float64))
    good = system_module.predict_w2c
    monkeypatch.setattr(system_module, "predict_w2c", lambda poses, model: off @ good(poses, model))
    ev = system.process(seq.frames[5], [])
    assert "retried_from_previous" in ev.flags and "tracking_rejected" not in ev.flags, ev.flags
    assert error(ev, 5) < before + 0.005, (error(ev, 5), before)
    assert "retry" in ev.timing_ms


def test_fine_weights_give_each_object_its_pixels_over_the_backgrounds(static_map):
    ids = np.zeros((H, W), np.int64)
    ids[10:30, 10:50] = 4        # 800 px
    ids[60:65, 100:110] = 9      # 50 px
    ids[0, :8] = -1              # unusable: in no set
    tf = make_tracking_frame(np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32), ids, [4, 9],
                             static_map[2].intrinsics, 0.9, 1.0)
    background = H * W - 800 - 50 - 8
    np.testing.assert_allclose(fine_weights(tf.sets, "pixels"), [1.0, 800 / background, 50 / background])
    np.testing.assert_array_equal(fine_weights(tf.sets, "equal"), [1.0, 1.0, 1.0])


@pytest.mark.parametrize("object_weight", ["pixels", "equal"])
def test_a_small_object_in_use_pulls_the_pose_only_when_it_weighs_as_the_background(static_map, object_weight):
    """A patch of 1 % of the frame, in use but not where the map has it (a cup moved by a
    hand, say: 30 cm nearer and another colour). Weighed by its pixels it moves the fine
    pose by no more than a clean frame's error; weighed as the whole background (the
    paper's sum of means) it pulls the pose away."""
    cfg, gmap, tf, T_gt = static_map
    cfg_t = replace(cfg.tracking, object_weight=object_weight)
    ids = np.zeros((H, W), np.int64)
    ids[50:64, 70:84] = 7
    rgb = (tf.rgb.numpy() * 255).astype(np.uint8)
    depth = tf.depth_m.numpy().copy()
    rgb[50:64, 70:84] = [250, 20, 20]
    depth[50:64, 70:84] -= 0.3
    frame = make_tracking_frame(rgb, depth, ids, [7], tf.intrinsics, tf.lam, 1.0)
    T0 = se3_exp(torch.tensor([0.008, -0.005, 0.004, 0.004, -0.003, 0.002], dtype=torch.float64)) @ T_gt
    tracker = Tracker(cfg_t, RenderSettings())
    coarse, _ = tracker.coarse(gmap, T0, frame)
    fine = tracker.fine(gmap, coarse.T_w2c, frame, {7}, coarse=coarse)
    err_cm = 100 * float(se3_log(fine.T_w2c @ se3_inverse(T_gt))[:3].norm())
    if object_weight == "pixels":
        assert err_cm < 0.5, f"{err_cm:.2f} cm"
    else:
        assert err_cm > 1.0, f"{err_cm:.2f} cm: the object's mean loss should pull as much as the background's"


def test_coarse_phase_keeps_its_lowest_loss_iterate_and_the_same_loss_flows(static_map):
    """``tracking.coarse_pose``: lowest returns the iterate whose background loss was the
    lowest of the K it recorded (re-evaluated there: the same value); last returns the pose
    after the K-th step, which no loss checked. Started at the optimum, Adam's full-rate
    steps leave it, so the last step explains the frame worse than the start did, while the
    lowest iterate never does. The K recorded losses (the loss flows) are the same."""
    cfg, gmap, tf, T_gt = static_map
    results = {}
    for mode in ("lowest", "last"):
        tracker = Tracker(replace(cfg.tracking, coarse_pose=mode), RenderSettings())
        coarse, flows = tracker.coarse(gmap, T_gt, tf)
        at_result = tracker.background_loss(gmap, coarse.T_w2c, tf, coarse.exposure)
        results[mode] = (coarse, flows, at_result)
    (low, low_flows, at_low), (last, last_flows, at_last) = results["lowest"], results["last"]
    np.testing.assert_array_equal(low_flows.background, last_flows.background)
    assert low.iterations == last.iterations == cfg.tracking.coarse_iters
    assert at_low == pytest.approx(float(low_flows.background.min()), rel=1e-5)
    start = low_flows.background[0]   # the first iterate is the start pose
    assert at_low <= start
    assert at_last > start, (at_last, start)
