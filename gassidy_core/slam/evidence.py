"""Each object's evidence of motion, accumulated over the frames it is seen in.

One frame says little: the GMM of one frame's loss flows always splits the samples it is
given, a chair's mask that bleeds onto a passer-by stands in front of the map for a frame,
and an object the map has not seen behind gives no depth evidence at all. So each object
carries a log-odds ``l`` of "it moves", updated by a recursive filter on the frames that
bring evidence::

    l_t = decay · l_{t-1} + clip(llr_depth + llr_flows, −1, 1)

- ``llr_depth`` (weight ``depth_weight``): from the share ``s`` of the object's pixels seen
  in front of the map's surface (:func:`gassidy_core.slam.dynamics.depth_conflicts`),
  ``clip((s − s0) / s0, −1, 1)`` with ``s0`` = ``dynamics.depth_conflict``: no pixel in
  front is the strongest static vote, ``2 s0`` or more the strongest dynamic one. A share is
  a fraction of the object's own pixels, so it does not grow with the object's size or
  with the resolution; NaN (the map has not seen there) is no evidence.
- ``llr_flows`` (weight ``flows_weight``): ``2 P − 1`` from the frame's GMM posterior P(dynamic)
  when the GMM found two groups and the object had samples; nothing otherwise (one group,
  or no samples, says nothing about this object).

A frame with neither is no evidence and changes nothing (no decay either). The decay
(toward 0, ignorance) bounds how sure the filter gets, so an object that stood still for a
long time is excluded again as soon as it walks on.

A new object starts at ``l = 0`` and is *undecided*: kept out of tracking and out of the
background map (its Gaussians are probation copies of its own) until the evidence says it
is static — ``l < logit(p_static)`` after at least ``min_frames`` frames with evidence. An
object in use is excluded again when ``l`` rises above that bound. It is *dynamic* (as
opposed to merely undecided) when ``l > 0``.

With the defaults (decay 0.7, p_static 0.3, min_frames 3), by the filter's arithmetic
(tested): a new object seen static with full evidence is used from its 3rd evidence frame;
a settled static object stays in use through one frame of the strongest dynamic evidence
and is excluded on the second in a row. Objects not present in a frame keep their state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

__all__ = ["ObjectEvidence", "EvidenceFilter", "frame_evidence", "STATES"]

#: The three states an object can be in, in words (decisions.jsonl, the viewer).
STATES = ("undecided", "static", "dynamic")


def frame_evidence(depth_share: float, p_flows: float | None, share_at_even: float,
                   depth_weight: float = 1.0, flows_weight: float = 0.5) -> tuple[float, float]:
    """This frame's log-likelihood-ratio parts (depth, flows) for one object; NaN = no evidence.

    ``depth_share``: the share of its pixels in front of the map (NaN: no map there).
    ``p_flows``: the GMM's P(dynamic) when it found two groups and the object had
    samples, else None or NaN. ``share_at_even``: the share that is no evidence either way."""
    d = float("nan")
    if depth_share is not None and math.isfinite(depth_share):
        d = depth_weight * max(-1.0, min(1.0, (float(depth_share) - share_at_even) / share_at_even))
    f = float("nan")
    if p_flows is not None and math.isfinite(p_flows):
        f = flows_weight * (2.0 * float(p_flows) - 1.0)
    return d, f


@dataclass(frozen=True)
class ObjectEvidence:
    """One object's accumulated evidence after a frame.

    ``log_odds``: l (> 0: more likely moving than not). ``p_moving``: sigmoid(l).
    ``llr_depth`` / ``llr_flows``: this frame's parts (NaN: none). ``frames_with_evidence``:
    frames seen that brought evidence. ``state``: one of :data:`STATES`. ``excluded``: kept
    out of tracking and of the background map (undecided or dynamic). ``frames_to_use``:
    frames of full static evidence still needed before it is used (0 when in use)."""

    log_odds: float
    llr_depth: float
    llr_flows: float
    frames_with_evidence: int
    state: str
    excluded: bool
    frames_to_use: int
    last_seen: int

    @property
    def p_moving(self) -> float:
        return 1.0 / (1.0 + math.exp(-self.log_odds))


@dataclass
class _Row:
    log_odds: float = 0.0
    llr_depth: float = float("nan")
    llr_flows: float = float("nan")
    n_evidence: int = 0
    in_use: bool = False
    last_seen: int = -1


class EvidenceFilter:
    """The per-object recursive filter (module docstring); replaces the paper's lifecycle
    table when ``dynamics.filter`` is ``evidence``."""

    def __init__(self, decay: float = 0.7, p_static: float = 0.3, min_frames: int = 3):
        if not 0.0 < decay <= 1.0:
            raise ValueError(f"EvidenceFilter: decay must be in (0, 1], got {decay!r}")
        if not 0.0 < p_static < 0.5:
            raise ValueError(f"EvidenceFilter: p_static must be in (0, 0.5), got {p_static!r}")
        if isinstance(min_frames, bool) or not isinstance(min_frames, int) or min_frames < 1:
            raise ValueError(f"EvidenceFilter: min_frames must be an integer >= 1, got {min_frames!r}")
        self.decay = float(decay)
        self.p_static = float(p_static)
        self.min_frames = min_frames
        self._rows: dict[int, _Row] = {}
        self._last_frame: int | None = None

    @property
    def use_below(self) -> float:
        """The log-odds an object must fall below to be used: logit(p_static)."""
        return math.log(self.p_static / (1.0 - self.p_static))

    def reset(self) -> None:
        self._rows.clear()
        self._last_frame = None

    def update(self, frame_index: int, present_ids: Iterable[int],
               evidence: dict[int, tuple[float, float]]) -> set[int]:
        """Fold one frame's evidence in; return every excluded id (absent ones included).

        ``evidence``: per present object, (llr_depth, llr_flows) from :func:`frame_evidence`
        (NaN parts are no evidence; a missing object brought none)."""
        if self._last_frame is not None and frame_index <= self._last_frame:
            raise ValueError(
                f"EvidenceFilter.update: frame index {frame_index} does not follow the last one ({self._last_frame})")
        self._last_frame = frame_index
        for oid in {int(i) for i in present_ids}:
            row = self._rows.setdefault(oid, _Row())
            row.last_seen = frame_index
            d, f = evidence.get(oid, (float("nan"), float("nan")))
            row.llr_depth, row.llr_flows = d, f
            parts = [v for v in (d, f) if math.isfinite(v)]
            if not parts:
                continue   # no evidence: nothing changes
            row.log_odds = self.decay * row.log_odds + max(-1.0, min(1.0, sum(parts)))
            row.n_evidence += 1
            row.in_use = row.n_evidence >= self.min_frames and row.log_odds < self.use_below
        return self.excluded_ids()

    def excluded_ids(self) -> set[int]:
        return {oid for oid, row in self._rows.items() if not row.in_use}

    def frames_to_use(self, row: _Row) -> int:
        """Frames of the strongest static evidence (−1 each) that would bring the object into use."""
        if row.in_use:
            return 0
        l, n, k = row.log_odds, row.n_evidence, 0
        while not (n >= self.min_frames and l < self.use_below) and k < 1000:
            l, n, k = self.decay * l - 1.0, n + 1, k + 1
        return k

    def state(self, object_id: int) -> ObjectEvidence:
        row = self._rows.get(int(object_id), _Row())
        if row.in_use:
            state = "static"
        elif row.n_evidence and row.log_odds > 0.0:
            state = "dynamic"
        else:
            state = "undecided"
        return ObjectEvidence(row.log_odds, row.llr_depth, row.llr_flows, row.n_evidence, state, not row.in_use,
                              self.frames_to_use(row), row.last_seen)

    def __contains__(self, object_id: object) -> bool:
        return object_id in self._rows

    def __len__(self) -> int:
        return len(self._rows)
