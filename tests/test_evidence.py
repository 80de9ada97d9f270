"""The per-object evidence filter (gassidy_core/slam/evidence.py): its promises, checked
against the filter's recursion written out by hand."""
from __future__ import annotations

import math

import pytest

from gassidy_core.config import DynamicsConfig
from gassidy_core.slam.evidence import EvidenceFilter, frame_evidence

NAN = float("nan")
STATIC = (-1.0, NAN)     # the strongest static vote (no pixel in front of the map)
MOVING = (1.0, NAN)      # the strongest dynamic vote
NONE = (NAN, NAN)        # no evidence


def defaults() -> EvidenceFilter:
    d = DynamicsConfig()
    return EvidenceFilter(d.evidence_decay, d.p_static, d.evidence_frames)


def feed(f: EvidenceFilter, votes: list[tuple[float, float]], oid: int = 1, start: int = 0) -> list[set[int]]:
    return [f.update(start + k, [oid], {oid: v}) for k, v in enumerate(votes)]


def test_recursion_matches_the_closed_form():
    f = EvidenceFilter(decay=0.7, p_static=0.3, min_frames=1)
    votes = [(-0.4, 0.2), (0.9, NAN), (NAN, -0.5), (2.0, 1.0), (-3.0, NAN)]
    l = 0.0
    for k, v in enumerate(votes):
        f.update(k, [1], {1: v})
        parts = [x for x in v if math.isfinite(x)]
        l = 0.7 * l + max(-1.0, min(1.0, sum(parts)))   # one vote is at most 1 either way
        assert f.state(1).log_odds == pytest.approx(l)
    assert f.state(1).p_moving == pytest.approx(1 / (1 + math.exp(-l)))


def test_a_new_object_is_undecided_until_three_frames_show_it_static():
    f = defaults()
    excluded = feed(f, [STATIC] * 4)
    assert [1 in e for e in excluded] == [True, True, False, False]
    assert f.state(1).state == "static" and f.state(1).frames_to_use == 0


def test_frames_without_evidence_change_nothing():
    f = defaults()
    feed(f, [STATIC, STATIC])
    before = f.state(1)
    feed(f, [NONE] * 5, start=2)
    after = f.state(1)
    assert (after.log_odds, after.frames_with_evidence, after.excluded) == \
        (before.log_odds, before.frames_with_evidence, before.excluded)
    assert after.state == "undecided"      # the 3rd evidence frame has not come


def test_one_noisy_frame_keeps_a_settled_object_in_use_two_exclude_it():
    f = defaults()
    feed(f, [STATIC] * 30)                              # settled: near the decay's fixed point
    assert 1 not in feed(f, [MOVING], start=30)[0]      # one frame of the strongest dynamic vote
    assert f.state(1).state == "static"
    feed(f, [STATIC] * 30, start=31)
    out = feed(f, [MOVING, MOVING], start=61)
    assert 1 not in out[0] and 1 in out[1]              # walks on: out on its 2nd moving frame
    assert f.state(1).state == "dynamic"


def test_absent_objects_keep_their_state():
    f = defaults()
    f.update(0, [1, 2], {1: MOVING, 2: STATIC})
    l1 = f.state(1).log_odds
    for k in range(1, 10):
        f.update(k, [2], {2: STATIC})
    assert f.state(1).log_odds == l1 and 1 in f.excluded_ids() and 2 not in f.excluded_ids()


def test_a_walker_is_never_used_and_a_stopped_one_returns():
    f = defaults()
    walking = feed(f, [(0.6, 0.5)] * 10)
    assert all(1 in e for e in walking) and f.state(1).state == "dynamic"
    stopped = feed(f, [STATIC] * 10, start=10)
    back = [1 not in e for e in stopped].index(True)
    assert 2 <= back <= 6                       # takes a few frames of evidence, then stays in use
    assert all(1 not in e for e in stopped[back:])


def test_frame_evidence_is_a_share_not_a_count():
    # The same share of pixels in front of the map is the same vote whatever the object's size.
    assert frame_evidence(0.0, None, 0.3)[0] == -1.0
    assert frame_evidence(0.3, None, 0.3)[0] == 0.0
    assert frame_evidence(0.45, None, 0.3)[0] == pytest.approx(0.5)
    assert frame_evidence(0.9, None, 0.3)[0] == 1.0
    d, fl = frame_evidence(NAN, 1.0, 0.3, flows_weight=0.5)
    assert math.isnan(d) and fl == 0.5
    assert frame_evidence(NAN, 0.0, 0.3, flows_weight=0.5)[1] == -0.5
    assert all(math.isnan(v) for v in frame_evidence(NAN, None, 0.3))


@pytest.mark.parametrize("kwargs", [dict(decay=0.0), dict(decay=1.5), dict(p_static=0.5), dict(p_static=0.0),
                                    dict(min_frames=0), dict(min_frames=True)])
def test_bad_parameters_are_refused(kwargs):
    with pytest.raises(ValueError):
        EvidenceFilter(**kwargs)


def test_frames_must_increase():
    f = defaults()
    f.update(3, [1], {1: STATIC})
    with pytest.raises(ValueError, match="frame index 3"):
        f.update(3, [1], {1: STATIC})
