"""SLAM building blocks: losses (against naive per-mask loops), keyframe selection (hand-made
sets and poses), typed events and the bus, and the run's output files (crash safety,
exact schema, readability by evo)."""
from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from gassidy_core.config import GassidyConfig, config_to_dict, load_config
from gassidy_core.errors import GassidyError
from gassidy_core.slam.events import (
    EventBus,
    FrameImages,
    FrameProcessed,
    KeyframeAdded,
    MapChanged,
    ObjectDecision,
    RunFinished,
    RunStarted,
    to_json,
)
from gassidy_core.slam.keyframes import KeyframeSelector, covisibility
from gassidy_core.slam.losses import (
    adaptive_lambda,
    component_losses,
    isotropic_scale_regulariser,
    masked_loss,
    pixel_sets,
)
from gassidy_core.slam.outputs import (
    DECISION_KEYS,
    OBJECT_KEYS,
    RunWriter,
    read_decisions,
    read_trajectory_lines,
)

H, W = 12, 16


# ============================================================================ losses


def _images(seed: int = 0, dtype: torch.dtype = torch.float64):
    g = torch.Generator().manual_seed(seed)
    rr = torch.rand(H, W, 3, generator=g, dtype=dtype)
    rd = 1 + torch.rand(H, W, generator=g, dtype=dtype)
    rgb = torch.rand(H, W, 3, generator=g, dtype=dtype)
    depth = 1 + torch.rand(H, W, generator=g, dtype=dtype)
    holes = torch.rand(H, W, generator=g) < 0.3
    depth[holes] = 0.0
    depth[0, :3] = float("nan")
    return rr, rd, rgb, depth


def _count_compiled_sums(monkeypatch) -> list:
    """A list that grows by one at every call of the compiled segment sums."""
    from gassidy_core.slam import losses

    calls: list = []
    real = losses._SegmentSums.forward
    monkeypatch.setattr(losses._SegmentSums, "forward", staticmethod(lambda *a: calls.append(1) or real(*a)))
    return calls


def _naive_loss(rr, rd, rgb, depth, pix: torch.Tensor, lam: float) -> torch.Tensor:
    """L on one pixel set with plain masked means (the reference)."""
    if not bool(pix.any()):
        return torch.tensor(float("nan"), dtype=rr.dtype)
    pho = (rr[pix] - rgb[pix]).abs().mean()
    ok = pix & torch.isfinite(depth) & (depth > 0)
    if not bool(ok.any()):
        return pho  # lambda = 1 for a set without valid depth
    geo = (rd[ok] - depth[ok]).abs().mean()
    return lam * pho + (1 - lam) * geo


def _naive_components(rr, rd, rgb, depth, masks: torch.Tensor, lam: float) -> torch.Tensor:
    background = ~masks.any(dim=0)
    return torch.stack([_naive_loss(rr, rd, rgb, depth, p, lam) for p in [background, *masks]])


def _overlapping_masks() -> torch.Tensor:
    m = torch.zeros(3, H, W, dtype=torch.bool)
    m[0, 2:7, 3:9] = True
    m[1, 5:10, 6:13] = True   # overlaps mask 0
    m[2, 10:12, 0:2] = True
    m[2, 0, 0:2] = True       # includes NaN-depth pixels
    return m


def test_adaptive_lambda_closed_form() -> None:
    depth = np.ones((10, 10), dtype=np.float32)
    assert adaptive_lambda(depth, 0.88, 0.95) == pytest.approx(0.88)
    depth[:2] = 0.0          # 20 invalid
    depth[2, :5] = np.nan    # 5 more
    assert adaptive_lambda(depth, 0.88, 0.95) == pytest.approx(0.88 + 0.07 * 0.25)
    assert adaptive_lambda(torch.from_numpy(depth), 0.88, 0.95) == pytest.approx(0.88 + 0.07 * 0.25)
    assert adaptive_lambda(np.zeros((4, 4)), 0.88, 0.95) == pytest.approx(0.95)
    with pytest.raises(ValueError, match="lo <= up"):
        adaptive_lambda(depth, 0.95, 0.88)
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        adaptive_lambda(np.ones(5), 0.88, 0.95)


def test_component_losses_bool_stack_matches_naive_loop() -> None:
    rr, rd, rgb, depth = _images()
    masks = _overlapping_masks()
    got = component_losses(rr, rd, rgb, depth, masks, 0.9)
    want = _naive_components(rr, rd, rgb, depth, masks, 0.9)
    assert got.shape == (4,)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_component_losses_gradients_match_naive_loop() -> None:
    rr, rd, rgb, depth = _images(seed=1)
    masks = _overlapping_masks()
    weights = torch.tensor([1.0, 0.5, -2.0, 3.0], dtype=torch.float64)
    grads = []
    for fn in (component_losses, _naive_components):
        a, b = rr.clone().requires_grad_(), rd.clone().requires_grad_()
        (fn(a, b, rgb, depth, masks, 0.9) * weights).sum().backward()
        grads.append((a.grad, b.grad))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    torch.testing.assert_close(grads[0][1], grads[1][1])
    assert torch.isfinite(grads[0][1]).all()  # NaN observations never reach the gradient


def test_component_losses_id_image_order_absent_and_unlisted_ids() -> None:
    rr, rd, rgb, depth = _images(seed=2)
    ids = torch.zeros(H, W, dtype=torch.int64)
    ids[1:5, 1:6] = 7
    ids[6:11, 8:15] = 3
    ids[0, 10:] = 9  # present but not listed below
    got = component_losses(rr, rd, rgb, depth, ids, 0.8, object_ids=[7, 42, 3])
    bg = ids == 0
    want = torch.stack([
        _naive_loss(rr, rd, rgb, depth, bg, 0.8),
        _naive_loss(rr, rd, rgb, depth, ids == 7, 0.8),
        _naive_loss(rr, rd, rgb, depth, ids == 3, 0.8),
    ])
    assert got.shape == (4,)
    assert math.isnan(float(got[2]))  # id 42 is not in the image: no evidence
    torch.testing.assert_close(got[[0, 1, 3]], want, rtol=1e-12, atol=1e-12)
    # Default order: the sorted non-zero ids present (3, 7, 9).
    default = component_losses(rr, rd, rgb, depth, ids, 0.8)
    torch.testing.assert_close(default[1], want[2])
    torch.testing.assert_close(default[2], want[1])
    torch.testing.assert_close(default[3], _naive_loss(rr, rd, rgb, depth, ids == 9, 0.8))
    # Prepared once, reused: identical.
    sets = pixel_sets(ids, [7, 42, 3])
    torch.testing.assert_close(component_losses(rr, rd, rgb, depth, sets, 0.8), got, equal_nan=True)
    # Ids far apart (or negative) take the sorting path instead of the lookup table.
    sparse = ids.clone()
    sparse[ids == 7] = 5_000_000
    sparse[ids == 9] = -1
    got_sparse = component_losses(rr, rd, rgb, depth, sparse, 0.8, object_ids=[5_000_000, 42, 3])
    torch.testing.assert_close(got_sparse, got, equal_nan=True)


def test_compiled_id_image_sums_match_the_naive_loop_in_value_and_gradient(monkeypatch) -> None:
    """The tracker's fast path (float32 id image -> one compiled pass each way) against
    plain masked means in float64: absent and unlisted ids, NaN and missing depth, a set
    without any valid depth, weights of both signs, an empty set's NaN dropped."""
    from gassidy_core.render.cpu import available
    from gassidy_core.slam import losses

    if not available():
        pytest.skip("the compiled CPU kernels cannot be built here (no C++ compiler)")
    rr64, rd64, rgb64, depth64 = _images(seed=5)
    ids = torch.zeros(H, W, dtype=torch.int64)
    ids[1:5, 1:6] = 7
    ids[6:11, 8:15] = 3
    ids[0, 5:12] = 9                      # unlisted: in no reported set
    ids[11, :] = 4
    depth64[11, :] = 0.0                  # object 4 has no valid depth: photometric only
    order = [7, 42, 3, 4]                 # 42 absent -> NaN
    weights = torch.tensor([1.0, 0.5, 2.0, -1.5, 0.75], dtype=torch.float64)
    calls = _count_compiled_sums(monkeypatch)

    def run(dtype, fn):
        a = rr64.to(dtype).clone().requires_grad_()
        b = rd64.to(dtype).clone().requires_grad_()
        out = fn(a, b, rgb64.to(dtype), depth64.to(dtype))
        (torch.nan_to_num(out, nan=0.0) * weights.to(dtype)).sum().backward()
        return out.double(), a.grad.double(), b.grad.double()

    sets = pixel_sets(ids, order)
    fast = run(torch.float32, lambda a, b, c, d: component_losses(a, b, c, d, sets, 0.85))
    assert calls, "the compiled path was not taken for a float32 id image"

    def naive(a, b, c, d):
        masks = [ids == 0] + [ids == o for o in order]
        return torch.stack([_naive_loss(a, b, c, d, m, 0.85) for m in masks])

    want = run(torch.float64, naive)
    torch.testing.assert_close(fast[0], want[0], rtol=1e-5, atol=1e-6, equal_nan=True)
    assert torch.isnan(fast[0][2]) and not torch.isnan(fast[0][[0, 1, 3, 4]]).any()
    torch.testing.assert_close(fast[1], want[1], rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(fast[2], want[2], rtol=1e-4, atol=1e-7)
    assert torch.isfinite(fast[2]).all()

    monkeypatch.setattr(losses, "USE_COMPILED_SUMS", False)   # the PyTorch path agrees too
    n_calls = len(calls)
    torch_path = run(torch.float32, lambda a, b, c, d: component_losses(a, b, c, d, sets, 0.85))
    assert len(calls) == n_calls
    for x, y in zip(fast, torch_path):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, equal_nan=True)


def test_component_losses_empty_set_is_nan_with_finite_gradients() -> None:
    rr, rd, rgb, depth = _images(seed=3)
    masks = torch.zeros(2, H, W, dtype=torch.bool)
    masks[0, :6] = True
    masks[0, 6:] = True  # object 0 covers everything: background and object 1 are empty
    a = rr.clone().requires_grad_()
    losses = component_losses(a, rd, rgb, depth, masks, 0.9)
    assert torch.isnan(losses[[0, 2]]).all()
    finite = losses[torch.isfinite(losses)]
    finite.sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_component_losses_set_without_valid_depth_is_photometric_only() -> None:
    rr, rd, rgb, depth = _images(seed=4)
    masks = torch.zeros(1, H, W, dtype=torch.bool)
    masks[0, 3:6, 3:6] = True
    depth[3:6, 3:6] = 0.0
    got = component_losses(rr, rd, rgb, depth, masks, 0.5)
    pho = (rr[3:6, 3:6] - rgb[3:6, 3:6]).abs().mean()
    torch.testing.assert_close(got[1], pho)
    # A frame with no valid depth at all: every set falls back to colour.
    no_depth = component_losses(rr, rd, rgb, torch.zeros(H, W, dtype=torch.float64), masks, 0.5)
    torch.testing.assert_close(no_depth[0], (rr - rgb).abs()[~masks[0]].mean())


def test_component_losses_rejects_bad_shapes() -> None:
    rr, rd, rgb, depth = _images()
    with pytest.raises(ValueError, match="depth has shape"):
        component_losses(rr, rd, rgb, depth[:-1], torch.zeros(H, W, dtype=torch.int64), 0.9)
    with pytest.raises(ValueError, match="masks are"):
        component_losses(rr, rd, rgb, depth, torch.zeros(1, H + 1, W, dtype=torch.bool), 0.9)
    with pytest.raises(ValueError, match="id image"):
        component_losses(rr, rd, rgb, depth, torch.zeros(H, W), 0.9)
    with pytest.raises(ValueError, match="lambda"):
        component_losses(rr, rd, rgb, depth, torch.zeros(H, W, dtype=torch.int64), 1.5)


def test_masked_loss_matches_naive_and_handles_full_exclusion() -> None:
    rr, rd, rgb, depth = _images(seed=5)
    ids = torch.zeros(H, W, dtype=torch.int64)
    ids[2:8, 2:8] = 4
    ids[8:, 10:] = 6
    got = masked_loss(rr, rd, rgb, depth, 0.9, ids, exclude_ids=[4])
    torch.testing.assert_close(got, _naive_loss(rr, rd, rgb, depth, ids != 4, 0.9))
    everything = torch.ones(H, W, dtype=torch.bool)
    torch.testing.assert_close(masked_loss(rr, rd, rgb, depth, 0.9), _naive_loss(rr, rd, rgb, depth, everything, 0.9))
    a = rr.clone().requires_grad_()
    full = masked_loss(a, rd, rgb, depth, 0.9, torch.full((H, W), 4), exclude_ids={4})
    assert full.item() == 0.0
    full.backward()
    assert torch.equal(a.grad, torch.zeros_like(a))


def test_isotropic_scale_regulariser_closed_form_and_gradient() -> None:
    log_s = torch.log(torch.tensor([[1.0, 2.0, 3.0], [0.5, 0.5, 0.5]], dtype=torch.float64))
    # Gaussian 0: |1-2| + |2-2| + |3-2| = 2; Gaussian 1: 0; mean over 6 entries = 1/3.
    assert float(isotropic_scale_regulariser(log_s)) == pytest.approx(1 / 3)
    x = torch.randn(5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(isotropic_scale_regulariser, (x,))
    assert float(isotropic_scale_regulariser(torch.zeros(0, 3))) == 0.0


# ============================================================================ keyframes


def _pose(tx: float = 0.0, ty: float = 0.0, tz: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (tx, ty, tz)
    return T


def test_covisibility_matches_python_sets() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = set(rng.choice(200, size=rng.integers(1, 120), replace=False).tolist())
        b = set(rng.choice(200, size=rng.integers(1, 120), replace=False).tolist())
        iou, oc = covisibility(torch.tensor(sorted(a)), torch.tensor(sorted(b)))
        assert iou == pytest.approx(len(a & b) / len(a | b))
        assert oc == pytest.approx(len(a & b) / min(len(a), len(b)))
    assert covisibility(torch.tensor([], dtype=torch.int64), torch.tensor([1])) == (0.0, 0.0)


def test_keyframe_rules_with_hand_made_sets() -> None:
    sel = KeyframeSelector(iou_max=0.8, oc_min=0.2, translation_frac=0.08, max_gap=30)
    first = sel.decide(0, set(range(100)), _pose(), 2.0)
    assert first.is_keyframe and first.reason == "first"
    # 95 of the same 100 Gaussians: IoU 0.95 -> too similar.
    d = sel.decide(1, set(range(95)), _pose(), 2.0)
    assert (d.is_keyframe, d.reason) == (False, "none") and d.iou == pytest.approx(0.95) and d.oc == pytest.approx(1.0)
    # Half overlap: IoU 50/150, OC 50/100 -> new view still registered to the old one.
    d = sel.decide(2, set(range(50, 150)), _pose(), 2.0)
    assert (d.is_keyframe, d.reason) == (True, "covisibility")
    assert d.iou == pytest.approx(1 / 3) and d.oc == pytest.approx(0.5)
    # The reference is now frame 2's set: {140..239} shares 10 -> OC 0.1, too little.
    d = sel.decide(3, set(range(140, 240)), _pose(), 2.0)
    assert not d.is_keyframe and d.oc == pytest.approx(0.1)
    assert sel.last_keyframe_index == 2


def test_keyframe_translation_and_gap_rules() -> None:
    sel = KeyframeSelector(translation_frac=0.08, max_gap=5)
    same = set(range(100))
    sel.decide(0, same, _pose(), 1.5)
    d = sel.decide(1, same, _pose(0.07 * 1.5), 1.5)  # below 0.08 x median depth
    assert not d.is_keyframe and d.translation_m == pytest.approx(0.105)
    d = sel.decide(2, same, _pose(0.0, 0.09 * 1.5, 0.0), 1.5)
    assert (d.is_keyframe, d.reason) == (True, "translation")
    # No valid depth (median NaN): the translation rule cannot judge and is skipped.
    assert not sel.decide(3, same, _pose(0, 5.0, 0), float("nan")).is_keyframe
    d = sel.decide(7, same, _pose(0, 0.09 * 1.5, 0), 1.5)  # gap 7 - 2 >= 5
    assert (d.is_keyframe, d.reason) == (True, "max_gap")
    d = sel.decide(12, set(range(50, 150)), _pose(0, 1.0, 0), 1.5)
    assert d.reason == "covisibility+translation+max_gap"
    with pytest.raises(ValueError, match="not after the last keyframe"):
        sel.decide(12, same, _pose(), 1.5)


def test_keyframe_uses_stable_ids_not_positions() -> None:
    sel = KeyframeSelector()
    uids = torch.arange(100, 200)
    sel.decide(0, torch.ones(100, dtype=torch.bool), _pose(), 1.0, uids=uids)
    # The map pruned its first 40 Gaussians and appended 40 new ones: positions shift.
    uids_after = torch.cat([uids[40:], torch.arange(500, 540)])
    visible = torch.zeros(100, dtype=torch.bool)
    visible[:60] = True  # exactly the 60 surviving old Gaussians are seen
    d = sel.decide(1, visible, _pose(), 1.0, uids=uids_after)
    assert d.iou == pytest.approx(0.6) and d.oc == pytest.approx(1.0)
    # The same given as an id array.
    sel2 = KeyframeSelector()
    sel2.decide(0, np.arange(100, 200), _pose(), 1.0)
    assert sel2.decide(1, np.arange(140, 200), _pose(), 1.0).iou == pytest.approx(0.6)
    with pytest.raises(ValueError, match="needs `uids`"):
        sel.decide(2, visible, _pose(), 1.0)
    with pytest.raises(ValueError, match="4x4"):
        sel.decide(2, {1, 2}, np.eye(3), 1.0)


# ============================================================================ events


def _frame_event(i: int, pose: np.ndarray | None = None, p_dynamic: float = 0.25) -> FrameProcessed:
    obj = ObjectDecision(
        id=5, class_name="person", p_dynamic=p_dynamic, dynamic_now=p_dynamic > 0.999, excluded=i % 2 == 1,
        static_streak=i % 3, frames_until_return=2, loss_flow=[-0.1, float(i), 0.05],
    )  # fmt: skip
    return FrameProcessed(
        frame=i, timestamp=1305031102.175304 + 0.033 * i, pose_c2w=_pose(0.1 * i) if pose is None else pose,
        keyframe=i == 0, lambda_a=0.9, theta=0.999, objects=[obj], background_loss_flow=[-0.2, -0.1, 0.0],
        iterations=(40, 12), timing_ms={"coarse": 10.5, "fine": 3.25}, flags=["no_valid_depth"] if i == 1 else [],
        n_gaussians=1000, n_keyframes=1,
    )  # fmt: skip


def test_event_bus_order_and_failing_consumer(caplog: pytest.LogCaptureFixture) -> None:
    bus = EventBus()
    seen: list[tuple[str, int]] = []

    def broken(event: object) -> None:
        raise RuntimeError("viewer bug")

    bus.subscribe(lambda e: seen.append(("a", e.n_gaussians)))
    bus.subscribe(broken)
    unsubscribe_c = bus.subscribe(lambda e: seen.append(("c", e.n_gaussians)))
    with caplog.at_level(logging.ERROR, logger="gassidy.events"):
        bus.publish(MapChanged(1, "prune"))
    assert seen == [("a", 1), ("c", 1)]
    assert "broken" in caplog.text and bus.n_subscribers == 2
    assert bus.failures and "viewer bug" in bus.failures[0][1]
    unsubscribe_c()
    bus.publish(MapChanged(2, "prune"))
    assert seen == [("a", 1), ("c", 1), ("a", 2)]


def test_to_json_every_event_is_strict_json() -> None:
    img = FrameImages(rgb=np.zeros((2, 3, 3), np.uint8), mask_ids=np.ones((2, 3), np.uint8))
    fp = _frame_event(3, p_dynamic=float("nan"))
    fp.images = img
    events = [
        fp,
        KeyframeAdded(frame=3, keyframe_index=1, pose_c2w=_pose(1.0), n_new_gaussians=50, n_pruned=7),
        MapChanged(n_gaussians=10, reason="opacity"),
        RunStarted(config=config_to_dict(GassidyConfig()), sequence="synthetic", n_frames=10, has_ground_truth=True),
        RunFinished(n_frames=10, metrics={"ate_cm": np.float64(1.5), "fps": float("inf")}, interrupted=True),
    ]
    for event in events:
        d = to_json(event)
        json.dumps(d, allow_nan=False)  # raises on NaN / inf / numpy leftovers
        assert d["event"] == type(event).__name__
    d = to_json(fp)
    assert d["pose_c2w"][0] == pytest.approx([1.0, 0.0, 0.0, 0.3]) and d["objects"][0]["p_dynamic"] is None
    assert d["images"] is None and d["iterations"] == [40, 12]
    assert to_json(fp, include_images=True)["images"]["mask_ids"] == [[1, 1, 1], [1, 1, 1]]
    assert to_json(events[-1])["metrics"] == {"ate_cm": 1.5, "fps": None}


# ============================================================================ outputs


def _rot_z(angle: float, t: tuple[float, float, float]) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_run_writer_frames_survive_without_finish(tmp_path: Path) -> None:
    bus = EventBus()
    writer = RunWriter(tmp_path / "run").attach(bus)
    angles = [0.1 * i for i in range(6)]
    for i, a in enumerate(angles):
        bus.publish(_frame_event(i, pose=_rot_z(a, (i, -i, 0.5))))
    # "Killed": no RunFinished, no close. Everything written so far must be readable.
    traj = read_trajectory_lines(tmp_path / "run" / "trajectory.txt")
    assert traj.torn_line is None and len(traj.records) == 6
    for row, a, i in zip(traj.records, angles, range(6)):
        # Rotation about z by a: q = (0, 0, sin(a/2), cos(a/2)) in TUM's (qx, qy, qz, qw).
        np.testing.assert_allclose(row[1:], [i, -i, 0.5, 0, 0, math.sin(a / 2), math.cos(a / 2)], atol=1e-9)
    lines = (tmp_path / "run" / "trajectory.txt").read_text().splitlines()
    assert lines[0].startswith("#")
    assert re.fullmatch(r"\d+\.\d{6}( -?\d+\.\d{9}){7}", lines[1])
    dec = read_decisions(tmp_path / "run" / "decisions.jsonl")
    assert dec.torn_line is None and [r["frame"] for r in dec.records] == list(range(6))
    assert dec.records[1]["flags"] == ["no_valid_depth"]
    writer.close()


def test_decisions_schema_keys_exact(tmp_path: Path) -> None:
    with RunWriter(tmp_path) as writer:
        writer.write_frame(_frame_event(0, p_dynamic=float("nan")))
        writer.write_frame(_frame_event(1))
    records = read_decisions(tmp_path / "decisions.jsonl").records
    for r in records:
        assert list(r) == list(DECISION_KEYS)
        assert [list(o) for o in r["objects"]] == [list(OBJECT_KEYS)]
    r = records[1]
    assert r["lambda"] == 0.9 and r["theta"] == 0.999 and r["keyframe"] is False
    assert r["iterations"] == {"coarse": 40, "fine": 12} and r["timing_ms"] == {"coarse": 10.5, "fine": 3.25}
    assert r["objects"][0] == {
        "id": 5, "class": "person", "p_dynamic": 0.25, "dynamic_now": False, "excluded": True,
        "loss_flow": [-0.1, 1.0, 0.05], "static_streak": 1, "frames_until_return": 2,
        "depth_conflict": None, "dynamic_by": "",   # no map evidence in this hand-made event
        "state": "", "p_moving": None, "llr_depth": None, "llr_flows": None, "evidence_frames": 0, "free_space": None,
    }  # fmt: skip
    assert records[0]["objects"][0]["p_dynamic"] is None  # NaN is not JSON


def test_trajectory_is_read_by_evo(tmp_path: Path) -> None:
    file_interface = pytest.importorskip("evo.tools.file_interface")
    with RunWriter(tmp_path) as writer:
        for i in range(4):
            writer.write_frame(_frame_event(i, pose=_rot_z(0.2 * i, (0.1 * i, 0, 0))))
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "trajectory.txt"))
    assert traj.num_poses == 4
    np.testing.assert_allclose(traj.poses_se3[3], _rot_z(0.6, (0.3, 0, 0)), atol=1e-8)
    np.testing.assert_allclose(traj.timestamps[1], 1305031102.175304 + 0.033, atol=1e-6)


def test_sigkill_leaves_whole_lines(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    script = textwrap.dedent(
        f"""
        import os, signal, numpy as np
        from gassidy_core.slam.events import FrameProcessed
        from gassidy_core.slam.outputs import RunWriter
        w = RunWriter({str(out)!r}, fsync_every=1000)  # never fsync'ed: the page cache must do
        for i in range(5):
            w.write_frame(FrameProcessed(i, float(i), np.eye(4), False, 0.9, 0.999, [], [], (40, 3), {{}}))
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], timeout=60, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert len(read_trajectory_lines(out / "trajectory.txt").records) == 5
    dec = read_decisions(out / "decisions.jsonl")
    assert [r["frame"] for r in dec.records] == list(range(5)) and dec.torn_line is None


def test_readers_report_torn_last_line_and_reject_bad_middle_lines(tmp_path: Path) -> None:
    with RunWriter(tmp_path) as writer:
        for i in range(3):
            writer.write_frame(_frame_event(i))
    with open(tmp_path / "trajectory.txt", "ab") as f:
        f.write(b"1305031102.3 0.1 0.2")
    with open(tmp_path / "decisions.jsonl", "ab") as f:
        f.write(b'{"frame": 3, "timest')
    traj = read_trajectory_lines(tmp_path / "trajectory.txt")
    assert len(traj.records) == 3 and traj.torn_line == "1305031102.3 0.1 0.2"
    dec = read_decisions(tmp_path / "decisions.jsonl")
    assert len(dec.records) == 3 and dec.torn_line.startswith('{"frame": 3')
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n1 2 3 4 5 6 7 8\n")
    with pytest.raises(GassidyError, match=r"bad.txt:1: expected 8 numbers"):
        read_trajectory_lines(bad)
    bad.write_text('{"a": 1}\nnot json\n')
    with pytest.raises(GassidyError, match=r"bad.txt:2: not valid JSON"):
        read_decisions(bad)


def test_unwritable_output_folder_fails_before_any_frame(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(GassidyError, match=re.escape(str(blocker / "run"))):
        RunWriter(blocker / "run")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as root: chmod 500 does not stop writes (covered by the file-parent case)")
        with pytest.raises(GassidyError, match="not writable"):
            RunWriter(locked / "run")
    finally:
        locked.chmod(0o700)


def test_run_started_and_finished_write_config_and_metrics(tmp_path: Path) -> None:
    bus = EventBus()
    writer = RunWriter(tmp_path).attach(bus)
    cfg = load_config(overrides=["dynamics.theta=0.9"])
    bus.publish(RunStarted(config=config_to_dict(cfg), sequence="synthetic", n_frames=2, has_ground_truth=True))
    bus.publish(_frame_event(0))
    bus.publish(RunFinished(n_frames=1, metrics={"ate_rmse_cm": np.float32(2.5), "fps": float("nan")}, error="boom"))
    bus.publish(_frame_event(1))  # after the end: ignored, not an error
    assert load_config(tmp_path / "config.yaml") == cfg
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics == {"n_frames": 1, "interrupted": False, "error": "boom", "metrics": {"ate_rmse_cm": 2.5, "fps": None}}
    assert not list(tmp_path.glob("*.tmp")) and writer.closed and not bus.failures
    assert len(read_decisions(tmp_path / "decisions.jsonl").records) == 1


def test_write_map_and_nonfinite_pose(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from gassidy_core.gaussians import GaussianMap
    from gassidy_core.ply import load_ply

    gmap = GaussianMap.from_points(torch.randn(8, 3), torch.rand(8, 3), torch.full((8,), 0.01), object_ids=0, keyframe_id=0)
    with RunWriter(tmp_path) as writer:
        writer.write_map(gmap)
        bad = np.eye(4)
        bad[0, 3] = np.nan
        with caplog.at_level(logging.ERROR, logger="gassidy.outputs"):
            writer.write_frame(_frame_event(0, pose=bad))
    assert len(load_ply(tmp_path / "map.ply")) == 8
    assert read_trajectory_lines(tmp_path / "trajectory.txt").records == []
    assert len(read_decisions(tmp_path / "decisions.jsonl").records) == 1 and "not a finite" in caplog.text


def test_keyframe_when_the_view_shows_too_little_map() -> None:
    """The Gaussians a view touches can overlap the last keyframe's completely while the
    view has moved on to surface the map lacks: the uncovered share makes the keyframe."""
    sel = KeyframeSelector(max_uncovered=0.1)
    ids = torch.arange(100)
    pose = np.eye(4)
    assert sel.decide(0, ids, pose, 2.0).is_keyframe
    d = sel.decide(1, ids, pose, 2.0, uncovered=0.05)
    assert not d.is_keyframe
    d = sel.decide(2, ids, pose, 2.0, uncovered=0.25)
    assert d.is_keyframe and d.reason == "uncovered"
    with pytest.raises(ValueError, match="max_uncovered"):
        KeyframeSelector(max_uncovered=1.5)


def test_probation_gaussians_do_not_make_every_frame_a_keyframe() -> None:
    """An excluded object's probation Gaussians are re-seeded on each keyframe and pruned
    on the next: counted in the co-visibility, each keyframe's set looked new to the next
    frame. Only the map proper counts."""
    from gassidy_core.gaussians import GaussianMap
    from gassidy_core.slam.system import keyframe_visible_uids

    pts = torch.zeros(10, 3)
    gmap = GaussianMap.from_points(pts, torch.full_like(pts, 0.5), torch.full((10,), 0.01), 0, 0)
    gmap.add(GaussianMap.from_points(pts[:10], torch.full_like(pts, 0.5), torch.full((10,), 0.01), 7, 1))
    visible = torch.ones(len(gmap), dtype=torch.bool)
    sel = KeyframeSelector(iou_max=0.8)
    assert sel.decide(0, keyframe_visible_uids(gmap, visible, {7}), np.eye(4), 2.0).is_keyframe
    # the next keyframe replaced the probation copy: same background, new object uids
    gmap.prune(gmap.select_objects({7}))
    gmap.add(GaussianMap.from_points(pts[:10], torch.full_like(pts, 0.5), torch.full((10,), 0.01), 7, 2))
    assert not sel.decide(1, keyframe_visible_uids(gmap, visible, {7}), np.eye(4), 2.0).is_keyframe
    # counting them, the same view shares only half of its Gaussians with the keyframe
    assert covisibility(keyframe_visible_uids(gmap, visible, set()), gmap.uids[:10])[0] == pytest.approx(0.5)


def test_uncovered_share_leaves_out_excluded_objects() -> None:
    """The map is not meant to cover an excluded person: no keyframe can seed there."""
    from gassidy_core.slam.system import uncovered_share

    alpha = torch.ones(4, 6)
    alpha[:, :3] = 0.0                      # the map covers the right half only
    depth = torch.full((4, 6), 2.0)
    depth[0, 5] = 0.0                       # a hole: never counted
    ids = np.zeros((8, 12), np.int64)       # at twice the resolution
    ids[:, :4] = 5                          # object 5 over most of the uncovered half
    assert uncovered_share(alpha, depth, ids, set()) == pytest.approx(12 / 23)
    assert uncovered_share(alpha, depth, ids, {5}) == pytest.approx(4 / 15)
    assert uncovered_share(alpha, depth[:2], ids, set()) == 0.0


def test_masked_loss_compiled_path_matches_naive_value_and_gradient(monkeypatch) -> None:
    """float32 on the CPU takes the compiled segment sums (the mapping loss at every
    iteration); its value and gradients equal the float64 formula's, and the PyTorch path's."""
    from gassidy_core.render.cpu import available
    from gassidy_core.slam import losses

    if not available():
        pytest.skip("the compiled CPU kernels cannot be built here (no C++ compiler)")
    rr64, rd64, rgb64, depth64 = _images(seed=9)
    ids = torch.zeros(H, W, dtype=torch.int64)
    ids[1:7, 3:9] = 4
    ids[9:, 2:] = 6
    calls = _count_compiled_sums(monkeypatch)

    def run(dtype, exclude):
        a = rr64.to(dtype).clone().requires_grad_()
        b = rd64.to(dtype).clone().requires_grad_()
        out = masked_loss(a, b, rgb64.to(dtype), depth64.to(dtype), 0.9, ids, exclude_ids=exclude)
        out.backward()
        return out.double(), a.grad.double(), b.grad.double()

    for exclude in ([4], [4, 6], []):
        n = len(calls)
        fast = run(torch.float32, exclude)
        assert len(calls) == n + 1, "the compiled path was not taken for float32 images"
        want = run(torch.float64, exclude)   # float64: the PyTorch formula
        for x, y in zip(fast, want):
            torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-7)
        keep = ~torch.isin(ids, torch.tensor(exclude, dtype=ids.dtype))
        torch.testing.assert_close(fast[0], _naive_loss(rr64, rd64, rgb64, depth64, keep, 0.9), rtol=1e-5, atol=1e-7)
        assert fast[1][~keep].abs().sum() == 0 and fast[1][keep].abs().sum() > 0   # excluded pixels get no gradient
    monkeypatch.setattr(losses, "USE_COMPILED_SUMS", False)
    n = len(calls)
    torch_path = run(torch.float32, [4])
    assert len(calls) == n
    for x, y in zip(run(torch.float64, [4]), torch_path):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-7)
    # A keyframe whose every pixel is excluded adds nothing, still attached to the graph.
    monkeypatch.setattr(losses, "USE_COMPILED_SUMS", True)
    a = rr64.float().clone().requires_grad_()
    full = masked_loss(a, rd64.float(), rgb64.float(), depth64.float(), 0.9, torch.full((H, W), 4), exclude_ids={4})
    assert full.item() == 0.0
    full.backward()
    assert torch.equal(a.grad, torch.zeros_like(a))
