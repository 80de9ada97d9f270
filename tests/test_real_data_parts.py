"""The pieces added for real Kinect data, each against a hand-built case or a naive loop:
depth downscaling that stays registered to the colour, free-space carving of ghosts,
the per-object depth evidence, and the ghost measure of metrics.json."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.config import load_config
from gassidy_core.data.resize import BLOCK_MAX_SPREAD, downscale_depth
from gassidy_core.gaussians import GaussianMap
from gassidy_core.render import RenderSettings
from gassidy_core.slam.dynamics import depth_conflicts
from gassidy_core.slam.mapping import Keyframe, Mapper
from gassidy_core.slam.metrics import GHOST_MARGIN_M, ghost_fraction


# ----------------------------------------------------------------------------- downscale_depth


def _naive_block_depth(d: np.ndarray, s: int) -> np.ndarray:
    h, w = d.shape[0] // s, d.shape[1] // s
    out = np.zeros((h, w), np.float32)
    for y in range(h):
        for x in range(w):
            b = d[y * s:(y + 1) * s, x * s:(x + 1) * s].ravel()
            v = b[b > 0]
            if v.size >= 0.5 * s * s and v.max() - v.min() <= BLOCK_MAX_SPREAD * v.mean():
                out[y, x] = v.mean()
    return out


@pytest.mark.parametrize("s", [2, 4])
def test_downscale_depth_matches_the_naive_block_rule(s):
    rng = np.random.default_rng(0)
    d = (1.0 + 0.01 * rng.standard_normal((48, 64))).astype(np.float32)
    d[10:20, 5:30] = 3.0                       # an edge between 1 m and 3 m
    d[rng.random(d.shape) < 0.2] = 0.0         # holes
    np.testing.assert_allclose(downscale_depth(d, 64 // s, 48 // s), _naive_block_depth(d, s), rtol=1e-6)


def test_downscale_depth_keeps_a_slanted_plane_registered_to_the_colour():
    """On a ramp z = 1 + 0.01 x, the block mean equals the depth at the block's centre
    (where INTER_AREA puts the colour), while nearest sampling is half a pixel off."""
    import cv2

    x = np.arange(64, dtype=np.float32)
    d = np.tile(1.0 + 0.01 * x, (48, 1))
    centre = 1.0 + 0.01 * (2 * np.arange(32) + 0.5)       # source x of pixel u' is 2u' + 0.5
    np.testing.assert_allclose(downscale_depth(d, 32, 24)[0], centre, atol=1e-6)
    nearest = cv2.resize(d, (32, 24), interpolation=cv2.INTER_NEAREST)[0]
    assert np.abs(nearest - centre).max() == pytest.approx(0.005, abs=1e-6)


def test_downscale_depth_other_factors_and_nan():
    d = np.full((30, 40), 2.0, np.float32)
    d[0, 0] = np.nan
    out = downscale_depth(d, 25, 20)          # not an integer factor: nearest at the centres
    assert out.shape == (20, 25) and np.isfinite(out).all() and out.max() == 2.0


# ----------------------------------------------------------------------------- carving

K = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)


def _mapper(**over) -> Mapper:
    cfg = load_config("base", [f"mapping.{k}={v}" for k, v in over.items()])
    return Mapper(cfg.mapping, cfg.loss, K, RenderSettings())


def _keyframe(depth: np.ndarray) -> Keyframe:
    return Keyframe(0, 0, torch.zeros(48, 64, 3), torch.as_tensor(depth, dtype=torch.float32),
                    torch.zeros(48, 64, dtype=torch.int64), torch.eye(4), 0.9)


def _gaussians_at(points) -> GaussianMap:
    pts = torch.tensor(points, dtype=torch.float32)
    return GaussianMap.from_points(pts, torch.full_like(pts, 0.5), torch.full((len(pts),), 0.01), 0, 0)


def test_carving_removes_what_the_sensor_sees_through_and_spares_the_rest():
    depth = np.full((48, 64), 3.0, np.float32)      # a wall at 3 m
    depth[:, 40:] = 1.0                             # a near surface on the right (an edge at u = 40)
    depth[5:10, 5:10] = 0.0                         # a hole
    gmap = _gaussians_at([
        [0.0, 0.0, 1.5],                            # centre (u 31.5): in front of the wall -> ghost
        [0.0, 0.0, 3.02],                           # on the wall -> kept
        [0.0, 0.0, 4.0],                            # behind the wall (hidden) -> kept
        [(7 - 31.5) / 100 * 1.5, (7 - 23.5) / 100 * 1.5, 1.5],   # over the hole: no evidence -> kept
        [(39 - 31.5) / 100 * 1.0, 0.0, 1.0],        # on the near surface's edge (u 39, wall pixel) -> kept
        [0.0, 0.0, -1.0],                           # behind the camera -> kept
    ])
    uids = gmap.uids.clone()
    removed = _mapper().carve_free_space(gmap, _keyframe(depth))
    assert removed == 1
    assert gmap.uids.tolist() == uids[1:].tolist()
    off = _gaussians_at([[0.0, 0.0, 1.5]])
    assert _mapper(carve_margin_m=0.0).carve_free_space(off, _keyframe(depth)) == 0 and len(off) == 1


# ----------------------------------------------------------------------------- depth evidence


def test_depth_conflicts_count_only_pixels_the_map_has_seen():
    obs = np.full((10, 10), 2.0)
    rend = np.full((10, 10), 2.0)
    alpha = np.ones((10, 10))
    ids = np.zeros((10, 10), int)
    ids[:, :5] = 7          # object 7: half of it 1 m in front of the map
    obs[:5, :5] = 1.0
    obs[5:8, :5] = 2.1      # ... within the margin elsewhere
    ids[:, 5:] = 8          # object 8: where the map is empty
    alpha[:, 5:] = 0.2
    c = depth_conflicts(rend, alpha, obs, ids, [7, 8, 9], margin_m=0.15, min_pixels=5)
    assert c[7] == pytest.approx(0.5)
    assert np.isnan(c[8]) and np.isnan(c[9])


def test_depth_conflicts_are_one_sided():
    """Seen behind the map (its blended edges, a walker's stale Gaussians in front of it)
    is no evidence that the object itself moved; seen in front is."""
    rend = np.full((10, 10), 2.0)
    alpha = np.ones((10, 10))
    ids = np.zeros((10, 10), int)
    ids[:5] = 7
    ids[5:] = 8
    obs = rend.copy()
    obs[:5] = 3.0           # object 7 entirely behind the map's surface
    obs[5:7] = 1.5          # object 8: 2 of 5 rows in front
    c = depth_conflicts(rend, alpha, obs, ids, [7, 8], margin_m=0.15, min_pixels=5)
    assert c[7] == 0.0
    assert c[8] == pytest.approx(0.4)


# ----------------------------------------------------------------------------- ghost measure


def test_ghost_fraction_closed_form():
    obs = np.full((4, 5), 3.0)
    obs[0, 0] = 0.0                                  # no depth: not a static pixel
    rend = np.full((4, 5), 3.0)
    rend[1, :] = 3.0 - GHOST_MARGIN_M - 0.01         # a ghost row (5 pixels)
    rend[2, :2] = 3.0 - GHOST_MARGIN_M + 0.01        # within the margin: no ghost
    alpha = np.ones((4, 5))
    alpha[1, 4] = 0.1                                # the map shows nothing there
    objects = np.zeros((4, 5), bool)
    objects[1, 3] = True                             # an object's pixel: not static
    # static pixels: 20 - 1 (no depth) - 1 (object) = 18; ghosts: row 1 less the object and the empty pixel = 3
    assert ghost_fraction(rend, alpha, obs, objects) == pytest.approx(3 / 18)
    assert ghost_fraction(rend, alpha, np.zeros((4, 5)), objects) is None


def test_exclusion_by_class_counts_settled_pairs_and_ids():
    from types import SimpleNamespace as O

    from gassidy_core.slam.metrics import ExclusionByClass

    ex = ExclusionByClass()
    person = lambda oid, excl, by="": O(id=oid, class_name="person", excluded=excl, dynamic_by=by)  # noqa: E731
    chair = O(id=9, class_name="chair", excluded=False, dynamic_by="")
    ex.add([person(1, False), chair])                 # person 1, frame 1 in view
    ex.add([person(1, False), chair])                 # frame 2
    ex.add([person(1, True, "depth"), chair])         # frame 3: settled from here
    ex.add([person(1, True, "flows+depth"), person(2, True, "depth")])   # a second person id appears
    s = ex.summary()
    p = s["person"]
    assert (p["pairs"], p["excluded"]) == (5, 3)
    assert (p["pairs_settled"], p["excluded_settled"]) == (2, 2) and p["share_excluded_settled"] == 1.0
    assert p["ids"] == 2 and p["ids_in_view_3_frames"] == 1
    assert p["dynamic_by"] == {"depth": 2, "flows+depth": 1}
    assert s["chair"]["share_excluded"] == 0.0 and s["chair"]["pairs_settled"] == 1


def test_evidence_combination_in_both_readings():
    from gassidy_core.slam.dynamics import combine_evidence

    flows = {1, 2, 3}
    conflicts = {1: 0.01, 2: 0.5, 3: float("nan"), 4: 0.6, 5: 0.1}
    streak = {1: 1, 2: 1, 3: 2}
    # the paper's reading: the GMM alone, whatever the depth says, from the first frame on
    assert combine_evidence(flows, conflicts, "flows", 0.3, streak, 2) == {1: "flows", 2: "flows", 3: "flows"}
    # with depth: 4 stands in front of the map at once; the flows alone need two frames in a
    # row (3), whether the object is new or came back
    got = combine_evidence(flows, conflicts, "flows_and_depth", 0.3, streak, 2)
    assert got == {2: "flows+depth", 3: "flows", 4: "depth"}
    assert 1 in combine_evidence(flows, conflicts, "flows_and_depth", 0.3, streak)  # default: one frame
    assert 1 in combine_evidence(flows, conflicts, "flows_and_depth", 0.3, None, 2)  # no streaks: at once


def test_one_flows_verdict_keeps_an_excluded_object_out_but_does_not_exclude_one_in_use():
    from gassidy_core.slam.dynamics import combine_evidence

    flows = {1, 2}                       # the GMM called both dynamic this frame, first time in a row
    streak = {1: 1, 2: 1, 3: 0}
    conflicts = {1: 0.0, 2: 0.0, 3: 0.0}
    # 1 is in use: one verdict is not enough; 2 is already excluded: it is kept out
    got = combine_evidence(flows, conflicts, "flows_and_depth", 0.3, streak, 2, held={2, 3})
    assert got == {2: "flows"}
    # being held is no evidence by itself: 3 (no verdict, no conflict) is static this frame
    assert 3 not in got
    # the paper's reading ignores the run and the hold alike
    assert combine_evidence(flows, conflicts, "flows", 0.3, streak, 2, held={2}) == {1: "flows", 2: "flows"}
