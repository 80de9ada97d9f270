"""The dynamic-object decision: loss-flow samples, the GMM classification (both AIC
readings, θ, NaN handling) and the lifecycle table's three-frame rule."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from gassidy_core.slam.dynamics import (
    CHANGE_SCALE_FLOOR_FRAC,
    REG_COVAR,
    LifecycleTable,
    LossFlows,
    ObjectState,
    classify,
)

K = 40
ITERS = np.arange(K)


def decreasing(level: float, drop: float, rng: np.random.Generator, noise: float = 5e-4) -> np.ndarray:
    """A loss that decreases steadily as the pose converges: [K]."""
    return level + drop * np.exp(-ITERS / 12.0) + rng.normal(0.0, noise, K)


def fluctuating(level: float, spread: float, rng: np.random.Generator) -> np.ndarray:
    """A high loss that jumps up and down from iteration to iteration: [K]."""
    return level + rng.normal(0.0, spread, K)


def scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Background, a static object that decreases like it, a dynamic object."""
    rng = np.random.default_rng(seed)
    return decreasing(0.05, 0.10, rng), decreasing(0.06, 0.12, rng), fluctuating(0.4, 0.08, rng)


# ---------------------------------------------------------------- samples and scales


def test_normalised_samples_match_hand_computation():
    bg = np.array([4.0, 3.0, 2.0, 1.0])
    obj = np.array([8.0, 10.0, 6.0, 9.0])
    d = classify(LossFlows(bg, {5: obj}))
    # value scale = mean(L_B,0..2) = 3; change scale = mean |ΔL_B| = 1.
    assert d.value_scale == pytest.approx(3.0)
    assert d.change_scale == pytest.approx(1.0)
    expected = np.array([[4, -1], [3, -1], [2, -1], [8, 2], [10, -4], [6, 3]], dtype=float)
    expected[:, 0] /= 3.0
    np.testing.assert_allclose(d.samples, expected)
    np.testing.assert_array_equal(d.sample_ids, [0, 0, 0, 5, 5, 5])
    np.testing.assert_array_equal(d.sample_iters, [0, 1, 2, 0, 1, 2])
    np.testing.assert_allclose(LossFlows(bg, {5: obj}).flow(5), [2, -4, 3])


def test_change_scale_floor_for_a_converged_background():
    bg = np.full(K, 0.2)  # ΔL_B = 0 exactly
    d = classify(LossFlows(bg, {1: np.full(K, 0.2)}))
    assert d.value_scale == pytest.approx(0.2)
    assert d.change_scale == pytest.approx(CHANGE_SCALE_FLOOR_FRAC * 0.2)
    assert np.all(np.isfinite(d.samples))
    assert d.dynamic_now == set()


def test_one_component_aic_matches_closed_form():
    bg, st, dyn = scene(3)
    d = classify(LossFlows(bg, {1: st, 2: dyn}))
    x = d.samples
    # The 1-component maximum-likelihood fit: sample mean, biased covariance + reg_covar.
    cov = np.cov(x.T, bias=True) + REG_COVAR * np.eye(2)
    log_lik = multivariate_normal(x.mean(axis=0), cov).logpdf(x).sum()
    n_params = 2 + 3  # mean + symmetric 2x2 covariance
    assert d.aic[0] == pytest.approx(2 * n_params - 2 * log_lik, rel=1e-6)


# ---------------------------------------------------------------- the decision


def test_static_object_decreasing_like_background_is_not_dynamic():
    bg, st, _ = scene(0)
    d = classify(LossFlows(bg, {1: st}))
    assert d.p_dynamic[1] < 0.999
    assert d.dynamic_now == set()


def test_high_fluctuating_object_is_dynamic():
    bg, st, dyn = scene(0)
    d = classify(LossFlows(bg, {1: st, 2: dyn}))
    assert d.n_components == 2
    assert d.p_dynamic[2] > 0.999
    assert d.p_dynamic[1] < 0.5
    assert d.dynamic_now == {2}
    # The static component holds the background: its samples' dynamic posterior is low.
    assert np.mean(d.sample_p_dynamic[d.sample_ids == 0]) < 0.5
    for oid in (1, 2):
        assert d.p_dynamic[oid] == pytest.approx(np.mean(d.sample_p_dynamic[d.sample_ids == oid]))


def test_dynamic_object_detected_over_many_scenes():
    hits = [classify(LossFlows(bg, {1: st, 2: dyn})).dynamic_now for bg, st, dyn in map(scene, range(15))]
    assert all(h == {2} for h in hits), hits


def test_all_components_alike_gives_one_component_and_nothing_dynamic():
    rng = np.random.default_rng(1)
    flat = lambda: 0.1 + rng.normal(0.0, 1e-3, K)  # noqa: E731 - converged losses, noise only
    d = classify(LossFlows(flat(), {1: flat(), 2: flat(), 3: flat()}))
    assert d.n_components == 1
    assert d.aic[1] is not None and d.aic[1] > d.aic[0]
    assert d.p_dynamic == {1: 0.0, 2: 0.0, 3: 0.0}
    assert d.dynamic_now == set()
    assert d.static_component is None
    assert np.all(d.sample_p_dynamic == 0.0)


def test_alike_components_never_dynamic_whatever_the_fit():
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        bg = decreasing(0.05, 0.1, rng)
        objs = {i: bg + rng.normal(0.0, 1e-3, K) for i in (1, 2)}
        assert classify(LossFlows(bg, objs)).dynamic_now == set(), seed


def test_max_components_one_never_dynamic():
    bg, st, dyn = scene(0)
    d = classify(LossFlows(bg, {1: st, 2: dyn}), max_components=1)
    assert d.n_components == 1 and d.aic[1] is None
    assert d.dynamic_now == set()


def test_aic_rules_disagree_on_a_dynamic_scene():
    # Widely spread samples (the dynamic object) give a low likelihood: AIC_2 > 0 although
    # two components fit far better than one.
    bg, st, dyn = scene(0)
    flows = LossFlows(bg, {1: st, 2: dyn})
    lower = classify(flows, aic_rule="lower")
    literal = classify(flows, aic_rule="paper_literal")
    assert lower.aic == pytest.approx(literal.aic)
    aic1, aic2 = lower.aic
    assert aic2 < aic1 and aic2 > 0
    assert lower.n_components == 2 and lower.dynamic_now == {2}
    assert literal.n_components == 1 and literal.dynamic_now == set()
    assert literal.p_dynamic == {1: 0.0, 2: 0.0}


def test_aic_rules_disagree_on_a_tight_static_scene():
    # Tightly clustered samples: AIC_2 < 0, so the literal rule takes two components although
    # one fits better; the two-component split of alike flows still flags nothing.
    rng = np.random.default_rng(1)
    flat = lambda: 0.1 + rng.normal(0.0, 1e-3, K)  # noqa: E731
    flows = LossFlows(flat(), {1: flat(), 2: flat()})
    lower = classify(flows, aic_rule="lower")
    literal = classify(flows, aic_rule="paper_literal")
    aic1, aic2 = lower.aic
    assert aic1 < aic2 < 0
    assert lower.n_components == 1
    assert literal.n_components == 2 and literal.static_component in (0, 1)
    assert literal.dynamic_now == set()


def test_theta_monotonic_over_random_flows():
    thetas = [0.5, 0.9, 0.99, 0.999, 0.99999]
    rng = np.random.default_rng(7)
    seen_sizes = set()
    for _ in range(25):
        bg = decreasing(0.05, rng.uniform(0.02, 0.2), rng)
        objs = {}
        for oid in range(1, 5):
            if rng.random() < 0.5:
                objs[oid] = decreasing(rng.uniform(0.03, 0.1), rng.uniform(0.02, 0.2), rng)
            else:
                objs[oid] = fluctuating(rng.uniform(0.05, 0.5), rng.uniform(0.001, 0.1), rng)
        flows = LossFlows(bg, objs)
        decisions = [classify(flows, theta=t) for t in thetas]
        for small, large in zip(decisions, decisions[1:]):
            assert large.dynamic_now <= small.dynamic_now
            assert large.p_dynamic == small.p_dynamic  # θ only thresholds, never refits
        seen_sizes.update(len(d.dynamic_now) for d in decisions)
    assert len(seen_sizes) > 2  # the random flows exercised more than all/none


def test_deterministic_and_independent_of_object_order():
    bg, st, dyn = scene(4)
    a = classify(LossFlows(bg, {1: st, 2: dyn}), seed=3)
    b = classify(LossFlows(bg, {2: dyn, 1: st}), seed=3)
    assert a.p_dynamic == b.p_dynamic
    np.testing.assert_array_equal(a.samples, b.samples)
    np.testing.assert_array_equal(a.sample_p_dynamic, b.sample_p_dynamic)


# ---------------------------------------------------------------- NaN handling and edge cases


def test_nan_entries_are_dropped_from_the_samples():
    bg, st, dyn = scene(0)
    dyn = dyn.copy()
    st = st.copy()
    bg = bg.copy()
    dyn[[0, 10, 11, 39]] = np.nan
    st[20] = np.inf
    bg[5] = np.nan
    d = classify(LossFlows(bg, {1: st, 2: dyn}))
    # Brute force: iteration k is a sample when L_k and L_k+1 are both finite.
    count = lambda v: sum(np.isfinite(v[k]) and np.isfinite(v[k + 1]) for k in range(K - 1))  # noqa: E731
    assert d.n_samples == {1: count(st), 2: count(dyn)}
    assert d.n_samples[2] == 39 - 5 and d.n_samples[1] == 39 - 2
    assert np.sum(d.sample_ids == 0) == count(bg)
    assert np.all(np.isfinite(d.samples))
    assert d.dynamic_now == {2}
    assert all(np.isfinite(p) for p in d.p_dynamic.values())
    assert np.all(np.isnan(LossFlows(bg, {}).flow(0)[[4, 5]]))


def test_object_without_any_valid_loss_is_not_judged():
    bg, st, dyn = scene(0)
    d = classify(LossFlows(bg, {1: st, 2: dyn, 3: np.full(K, np.nan)}))
    assert d.n_samples[3] == 0
    assert d.p_dynamic[3] == 0.0
    assert d.dynamic_now == {2}


def test_background_without_valid_loss_decides_nothing():
    _, st, dyn = scene(0)
    d = classify(LossFlows(np.full(K, np.nan), {1: st, 2: dyn}))
    assert d.n_components == 0 and np.isnan(d.aic[0]) and d.aic[1] is None
    assert d.dynamic_now == set() and d.p_dynamic == {1: 0.0, 2: 0.0}


def test_no_objects_gives_an_empty_decision():
    bg, _, _ = scene(0)
    d = classify(LossFlows(bg))
    assert d.p_dynamic == {} and d.dynamic_now == set()
    assert d.n_components == 0 and d.aic[1] is None
    assert d.samples.shape == (K - 1, 2)  # the background is still there for the plots


def test_bad_input_is_rejected_with_a_clear_message():
    bg, st, _ = scene(0)
    with pytest.raises(ValueError, match=r"objects\[1\] has shape \(39,\)"):
        LossFlows(bg, {1: st[:-1]})
    with pytest.raises(ValueError, match="background's id"):
        LossFlows(bg, {0: st})
    with pytest.raises(ValueError, match="K >= 2"):
        LossFlows(np.array([0.1]))
    with pytest.raises(ValueError, match="not an integer"):
        LossFlows(bg, {"person": st})
    flows = LossFlows(bg, {1: st})
    with pytest.raises(ValueError, match="theta"):
        classify(flows, theta=1.0)
    with pytest.raises(ValueError, match="aic_rule"):
        classify(flows, aic_rule="bic")
    with pytest.raises(ValueError, match="max_components"):
        classify(flows, max_components=3)


# ---------------------------------------------------------------- lifecycle table


def test_new_ids_start_included():
    table = LifecycleTable()
    assert table.state(9) == ObjectState(False, 0, 0, -1, 0)
    assert table.update(0, present_ids={1, 2}, dynamic_now=set()) == set()
    assert not table.state(1).excluded and table.state(1).last_seen == 0


def test_dynamic_object_needs_exactly_three_static_frames():
    table = LifecycleTable(static_frames_to_return=3)
    assert table.update(0, {1, 2}, {1}) == {1}
    assert table.state(1).frames_until_return == 3
    assert table.update(1, {1, 2}, set()) == {1}   # 1 static frame
    assert table.update(2, {1, 2}, set()) == {1}   # 2 static frames: not enough
    assert table.state(1) == ObjectState(True, 2, 1, 2, 1)
    assert table.update(3, {1, 2}, set()) == set()  # the 3rd static frame is already included
    assert table.state(1) == ObjectState(False, 3, 0, 3, 1)
    assert not table.state(2).excluded


def test_a_dynamic_frame_in_between_resets_the_streak():
    table = LifecycleTable(3)
    table.update(0, {1}, {1})
    table.update(1, {1}, set())
    table.update(2, {1}, set())
    assert table.update(3, {1}, {1}) == {1}
    assert table.state(1).static_streak == 0 and table.state(1).times_dynamic == 2
    assert table.update(4, {1}, set()) == {1}
    assert table.update(5, {1}, set()) == {1}
    assert table.update(6, {1}, set()) == set()


def test_objects_leaving_view_keep_their_state():
    table = LifecycleTable(3)
    table.update(0, {1, 2}, {1})
    table.update(1, {1, 2}, set())                 # streak 1
    for frame in range(2, 12):                      # object 1 out of view for 10 frames
        assert table.update(frame, {2}, set()) == {1}  # still excluded (its Gaussians pruned)
    assert table.state(1) == ObjectState(True, 1, 2, 1, 1)
    assert table.update(12, {1, 2}, set()) == {1}   # streak 2
    assert table.update(13, {1, 2}, set()) == set()  # streak 3: back


def test_configurable_return_count_and_snapshot():
    table = LifecycleTable(static_frames_to_return=1)
    table.update(0, {4, 2}, {4})
    assert table.update(1, {4}, set()) == set()
    snap = table.snapshot()
    assert list(snap) == [2, 4]
    assert snap[4] == ObjectState(False, 1, 0, 1, 1)
    table.reset()
    assert len(table) == 0 and table.update(0, {4}, set()) == set()


def test_lifecycle_bad_input():
    with pytest.raises(ValueError, match="static_frames_to_return"):
        LifecycleTable(0)
    table = LifecycleTable()
    with pytest.raises(ValueError, match=r"ids \[3\] are classified dynamic but not in present_ids"):
        table.update(0, {1}, {3})
    table.update(5, {1}, set())
    with pytest.raises(ValueError, match="does not follow"):
        table.update(5, {1}, set())
