"""Which objects are dynamic: rendering loss flows, the GMM decision and the lifecycle
table (docs/design.md §4 steps 2–3, paper §III-C).

During the coarse tracking phase (K iterations optimising the pose on the background
only) every component c — the background and each object — has a loss L_c,k per
iteration k. Its *rendering loss flow* is ΔL_c,k = L_c,k+1 − L_c,k. Background and static
objects decrease steadily together; a dynamic object sits higher and fluctuates.
:func:`classify` turns the flows into per-object P(dynamic) with a Gaussian mixture,
:class:`LifecycleTable` turns the per-frame decisions into the set of objects excluded
from the fine phase and from mapping.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Iterable, Literal

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture
from threadpoolctl import ThreadpoolController

from gassidy_core.gaussians import BACKGROUND_ID

__all__ = [
    "LossFlows",
    "GmmDecision",
    "classify",
    "combine_evidence",
    "depth_conflicts",
    "ObjectState",
    "LifecycleTable",
    "VALUE_SCALE_FLOOR",
    "CHANGE_SCALE_FLOOR_FRAC",
    "REG_COVAR",
]

AicRule = Literal["lower", "paper_literal"]
_AIC_RULES = ("lower", "paper_literal")

#: Smallest value scale (loss units): a background rendered perfectly must not blow up
#: every object's normalised loss.
VALUE_SCALE_FLOOR = 1e-6
#: Smallest change scale, as a fraction of the value scale: a background that has already
#: converged (ΔL ≈ 0) would otherwise turn an object's noise-level changes into huge
#: normalised changes. 1e-3 = a 0.1 % change of the background loss per iteration.
CHANGE_SCALE_FLOOR_FRAC = 1e-3
#: Added to the diagonal of every GMM covariance, in normalised units (a standard
#: deviation of ~3 % of the background scale). Without it a noiseless flow lies on a line
#: and its degenerate covariance gives an unbounded likelihood that decides the AIC.
REG_COVAR = 1e-3
#: GMM restarts (k-means++ initialisations) of the 2-component fit; the best fit is kept.
#: Fixed seed ⇒ deterministic. One component needs none: its responsibilities are all 1
#: whatever the initialisation, so EM's first M-step is the closed-form fit.
_N_INIT = 3

_thread_pools: ThreadpoolController | None = None


def _pools() -> ThreadpoolController:
    """The process's BLAS / OpenMP pools, found once: finding them costs ~5 ms, which
    ``threadpool_limits`` paid on every call (two fits per frame)."""
    global _thread_pools
    if _thread_pools is None:
        _thread_pools = ThreadpoolController()
    return _thread_pools


@dataclass(frozen=True)
class LossFlows:
    """The coarse phase's per-iteration losses of one frame.

    ``background``: the λ-weighted photometric+geometric loss of the background pixels at
    each of the K coarse iterations. ``objects``: the same loss for each object's mask
    (evaluated without gradient), keyed by the object's persistent id. An entry is NaN
    (or ±inf) when the component had no valid pixels, or a non-finite loss, in that
    iteration; such entries are dropped from the samples (see :func:`classify`).
    """

    background: np.ndarray                                     # [K]
    objects: dict[int, np.ndarray] = field(default_factory=dict)  # id -> [K]

    def __post_init__(self) -> None:
        bg = np.asarray(self.background, dtype=np.float64)
        if bg.ndim != 1 or bg.shape[0] < 2:
            raise ValueError(
                f"LossFlows.background must be a 1-D array of K >= 2 iteration losses, got shape {bg.shape}"
            )
        objs: dict[int, np.ndarray] = {}
        for oid, values in self.objects.items():
            if isinstance(oid, bool) or not isinstance(oid, (int, np.integer)):
                raise ValueError(f"LossFlows.objects: object id {oid!r} is not an integer")
            if int(oid) == BACKGROUND_ID:
                raise ValueError(
                    f"LossFlows.objects: id {BACKGROUND_ID} is the background's id and cannot be an object"
                )
            arr = np.asarray(values, dtype=np.float64)
            if arr.shape != bg.shape:
                raise ValueError(
                    f"LossFlows.objects[{int(oid)}] has shape {arr.shape}, expected {bg.shape} "
                    f"(one loss per coarse iteration, like the background)"
                )
            objs[int(oid)] = arr
        object.__setattr__(self, "background", bg)
        object.__setattr__(self, "objects", objs)

    @property
    def n_iters(self) -> int:
        """K, the number of coarse iterations."""
        return int(self.background.shape[0])

    def flow(self, component_id: int) -> np.ndarray:  # [K-1]
        """ΔL_c,k = L_c,k+1 − L_c,k of one component (``BACKGROUND_ID`` for the background);
        NaN where either loss is non-finite."""
        values = self.background if component_id == BACKGROUND_ID else self.objects[component_id]
        delta = np.diff(values)
        delta[~np.isfinite(delta)] = np.nan
        return delta


@dataclass(frozen=True)
class GmmDecision:
    """The dynamic-object decision of one frame and what it was made from.

    ``p_dynamic``: P(dynamic) of every object in the flows (0.0 when nothing could be
    judged: one GMM component, no valid samples of that object, or none of the background).
    ``dynamic_now``: the objects with P(dynamic) > ``theta``.

    Diagnostics (the viewer's plots, the decision log): ``n_components`` is the GMM
    component count chosen (0 when no GMM was fitted); ``aic`` = (AIC of the 1-component
    fit, AIC of the 2-component fit or None when it was not fitted), NaN when nothing was
    fitted; ``static_component`` is the index of the static GMM component (None unless
    two components). ``samples`` are the normalised features, one row per valid
    (component, iteration) pair, with ``sample_ids`` (0 = background), ``sample_iters``
    (k) and ``sample_p_dynamic`` (the sample's posterior for the non-static component;
    0 unless two components). ``value_scale`` and ``change_scale`` undo the normalisation.
    ``n_samples``: valid samples per object.
    """

    p_dynamic: dict[int, float]
    dynamic_now: set[int]
    n_components: int
    aic: tuple[float, float | None]
    static_component: int | None
    samples: np.ndarray            # [N, 2] (value, change), normalised
    sample_ids: np.ndarray         # [N] int64 component id, 0 = background
    sample_iters: np.ndarray       # [N] int64 iteration k of the sample
    sample_p_dynamic: np.ndarray   # [N] float64 posterior of the non-static component
    value_scale: float
    change_scale: float
    n_samples: dict[int, int]
    theta: float
    aic_rule: str


def _check_params(theta: float, aic_rule: str, max_components: int) -> None:
    if not (isinstance(theta, (int, float)) and 0.0 < float(theta) < 1.0):
        raise ValueError(f"classify: theta must be in the open interval (0, 1), got {theta!r}")
    if aic_rule not in _AIC_RULES:
        raise ValueError(f"classify: aic_rule must be one of {_AIC_RULES}, got {aic_rule!r}")
    if isinstance(max_components, bool) or max_components not in (1, 2):
        raise ValueError(f"classify: max_components must be 1 or 2, got {max_components!r}")


def _samples_of(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw (value, change) samples of one component: iteration k pairs L_k with
    ΔL_k = L_k+1 − L_k, kept where both losses are finite.

    Returns ``value`` [M], ``change`` [M], ``iters`` [M] (M ≤ K−1)."""
    value = values[:-1]
    change = np.diff(values)
    ok = np.isfinite(value) & np.isfinite(values[1:])
    return value[ok], change[ok], np.flatnonzero(ok).astype(np.int64)


def _fit(x: np.ndarray, n: int, seed: int) -> GaussianMixture:
    """Full-covariance GMM on the normalised samples ``x`` [N, 2]."""
    gmm = GaussianMixture(
        n_components=n,
        covariance_type="full",
        reg_covar=REG_COVAR,
        n_init=_N_INIT if n > 1 else 1,
        # k-means++ seeding alone: sklearn's default runs a full KMeans per restart, ~20x
        # slower on a few hundred samples for the same fits here.
        init_params="k-means++",
        random_state=seed,
    )
    # 2x2 covariances on a few hundred samples: BLAS/OpenMP threads only contend with the
    # renderer's threads (10x slower on a loaded 2-core machine), so fit single-threaded.
    with warnings.catch_warnings(), _pools().limit(limits=1):
        # Tight or tiny sample sets may stop at max_iter; the fit is still usable and the
        # AIC comparison decides whether it is believed.
        warnings.simplefilter("ignore", ConvergenceWarning)
        gmm.fit(x)
    return gmm


def classify(
    flows: LossFlows,
    theta: float = 0.999,
    aic_rule: AicRule = "lower",
    max_components: int = 2,
    seed: int = 0,
) -> GmmDecision:
    """Decide which objects are dynamic in this frame from its coarse-phase loss flows.

    Samples: for every component c (background and objects) and iteration
    k = 0 … K−2, the pair (L_c,k, ΔL_c,k) with ΔL_c,k = L_c,k+1 − L_c,k, kept where both
    losses are finite. Normalisation by the background's scale (so that θ means the same
    for any loss magnitude, and the fixed ``REG_COVAR`` is relative)::

        value_scale  = max(mean_k L_B,k,                      VALUE_SCALE_FLOOR)
        change_scale = max(mean_k |ΔL_B,k|, CHANGE_SCALE_FLOOR_FRAC · value_scale)
        sample       = (L_c,k / value_scale, ΔL_c,k / change_scale)

    (means over the background's valid samples). A scikit-learn ``GaussianMixture``
    (full covariance, ``reg_covar = REG_COVAR``, ``random_state = seed``) is fitted with 1
    and, if ``max_components`` is 2 and there are at least 2 distinct samples, 2
    components. The count: ``aic_rule="lower"`` — the lower AIC wins (ties: 1);
    ``"paper_literal"`` — 1 component when AIC₂ > 0, else 2 (the paper's §IV wording).

    With 2 components, the one that holds most background samples (hard assignment; ties
    by summed posterior, then the lower index) is static; an object's P(dynamic) is the
    mean, over its samples, of the posterior of the other component, and the object is
    dynamic this frame when P(dynamic) > ``theta``. With 1 component nothing is dynamic
    (all P = 0). No objects: an empty decision, no fit. No valid background sample: no
    scale to normalise by and no static reference, so all P = 0 and no fit.
    Deterministic for a given ``seed`` (objects are processed in id order).
    """
    _check_params(theta, aic_rule, max_components)
    if not isinstance(flows, LossFlows):
        raise ValueError(f"classify: flows must be a LossFlows, got {type(flows).__name__}")
    theta = float(theta)
    ids = sorted(flows.objects)

    bg_value, bg_change, bg_iters = _samples_of(flows.background)
    per_comp = [(BACKGROUND_ID, bg_value, bg_change, bg_iters)]
    per_comp += [(oid, *_samples_of(flows.objects[oid])) for oid in ids]
    n_samples = {oid: int(v.size) for oid, v, _, _ in per_comp[1:]}

    if bg_value.size:
        value_scale = max(float(np.mean(bg_value)), VALUE_SCALE_FLOOR)
        change_scale = max(float(np.mean(np.abs(bg_change))), CHANGE_SCALE_FLOOR_FRAC * value_scale)
    else:
        value_scale, change_scale = 1.0, 1.0  # nothing to normalise by; samples shown raw

    samples = np.stack(
        [
            np.concatenate([v for _, v, _, _ in per_comp]) / value_scale,
            np.concatenate([c for _, _, c, _ in per_comp]) / change_scale,
        ],
        axis=1,
    )  # [N, 2]
    sample_ids = np.concatenate([np.full(v.size, oid, dtype=np.int64) for oid, v, _, _ in per_comp])
    sample_iters = np.concatenate([it for _, _, _, it in per_comp])
    sample_p = np.zeros(samples.shape[0], dtype=np.float64)

    def decision(n_components: int, aic: tuple[float, float | None], static: int | None,
                 p: dict[int, float]) -> GmmDecision:
        return GmmDecision(
            p_dynamic=p,
            dynamic_now={oid for oid, pv in p.items() if pv > theta},
            n_components=n_components,
            aic=aic,
            static_component=static,
            samples=samples,
            sample_ids=sample_ids,
            sample_iters=sample_iters,
            sample_p_dynamic=sample_p,
            value_scale=value_scale,
            change_scale=change_scale,
            n_samples=n_samples,
            theta=theta,
            aic_rule=aic_rule,
        )

    nothing = {oid: 0.0 for oid in ids}
    if not ids or bg_value.size == 0:
        return decision(0, (math.nan, None), None, nothing)

    gmm1 = _fit(samples, 1, seed)
    aic1 = float(gmm1.aic(samples))
    distinct = np.unique(samples, axis=0).shape[0]
    if max_components < 2 or distinct < 2:
        return decision(1, (aic1, None), None, nothing)

    gmm2 = _fit(samples, 2, seed)
    aic2 = float(gmm2.aic(samples))
    use_two = aic2 < aic1 if aic_rule == "lower" else not aic2 > 0.0
    if not use_two:
        return decision(1, (aic1, aic2), None, nothing)

    post = gmm2.predict_proba(samples)  # [N, 2]
    is_bg = sample_ids == BACKGROUND_ID
    bg_counts = np.bincount(np.argmax(post[is_bg], axis=1), minlength=2)
    bg_mass = post[is_bg].sum(axis=0)
    # Lexicographic: most hard-assigned background samples, then most posterior mass,
    # then the lower index (np.lexsort's last key is the primary one).
    static = int(np.lexsort((-np.arange(2), bg_mass, bg_counts))[-1])
    sample_p[:] = post[:, 1 - static]
    p = {
        oid: float(np.mean(sample_p[sample_ids == oid])) if n_samples[oid] else 0.0
        for oid in ids
    }
    return decision(2, (aic1, aic2), static, p)


#: Rendered opacity a pixel needs before the map's depth there counts as evidence.
CONFLICT_MIN_ALPHA = 0.95


def depth_conflicts(rendered_depth, rendered_alpha, observed_depth, id_image, object_ids: Iterable[int],
                    margin_m: float, min_pixels: int = 20) -> dict[int, float]:
    """Per object: the share of its pixels observed in front of the map's surface there
    (rendered at the tracked pose) by more than ``margin_m``, among its pixels with valid
    observed depth where the map is opaque. NaN when fewer than ``min_pixels`` such pixels
    exist (the map has not seen there: no evidence either way).

    An object that moved stands in front of the background the map holds where it is now;
    a static object agrees with the map wherever the map has seen it. One-sided on purpose:
    on real data static furniture is seen *behind* the map at its edges, where the map
    blends it with the wall, and wherever a walker's stale Gaussians stand in front of it
    (BONN crowd: 20-40 % of a desk's pixels behind the map by more than 0.15 m, none in
    front; walking people 10-100 % in front). All images [H, W] at one resolution (numpy
    or torch)."""
    rd = np.asarray(rendered_depth, dtype=np.float64)
    ra = np.asarray(rendered_alpha, dtype=np.float64)
    od = np.nan_to_num(np.asarray(observed_depth, dtype=np.float64), nan=0.0)
    ids = np.asarray(id_image)
    usable = (od > 0) & (ra > CONFLICT_MIN_ALPHA) & (rd > 0)
    disagree = od < rd - margin_m
    out: dict[int, float] = {}
    for oid in object_ids:
        sel = usable & (ids == int(oid))
        n = int(sel.sum())
        out[int(oid)] = float(disagree[sel].sum()) / n if n >= min_pixels else float("nan")
    return out


def combine_evidence(flows_dynamic: Iterable[int], conflicts: dict[int, float], evidence: str,
                     conflict_min: float, flows_streak: dict[int, int] | None = None,
                     flows_frames: int = 1, held: Iterable[int] = ()) -> dict[int, str]:
    """This frame's dynamic objects and what made each one so ("flows", "depth",
    "flows+depth"); an object not in the result is static.

    ``evidence="flows"`` (the paper): the GMM's verdict alone (``flows_dynamic``).
    ``"flows_and_depth"``: also dynamic when its depth conflict (:func:`depth_conflicts`)
    exceeds ``conflict_min`` (at once); and the flows alone make an object dynamic only
    once they have called it so in ``flows_frames`` of its frames in a row
    (``flows_streak``: that count per object, this frame included; without it, every
    verdict counts at once). The run guards a change of state only: for an object already
    excluded (``held``), one verdict of the flows counts, so it keeps it out (the
    lifecycle's static streak starts again). NaN conflicts (the map has not seen there) are
    no evidence.
    """
    flows_dynamic = {int(oid) for oid in flows_dynamic}
    if evidence != "flows_and_depth":
        return {oid: "flows" for oid in flows_dynamic}
    streak = flows_streak or {}
    held = {int(oid) for oid in held}
    out = {oid: "flows" for oid in flows_dynamic
           if oid in held or streak.get(oid, flows_frames) >= flows_frames}
    for oid, c in conflicts.items():
        if c > conflict_min:
            out[oid] = "flows+depth" if oid in flows_dynamic else "depth"
    return out


@dataclass(frozen=True)
class ObjectState:
    """One object's row in the lifecycle table.

    ``excluded``: left out of the fine tracking phase and of mapping (its Gaussians are
    pruned on keyframes). ``static_streak``: consecutive frames, among those in which the
    object was present, classified static since its last dynamic classification (or since
    first seen). ``frames_until_return``: further consecutive static frames needed before
    it is used again (0 when included). ``last_seen``: the last frame index in which it
    was present (−1: never). ``times_dynamic``: frames in which it was classified dynamic.
    """

    excluded: bool
    static_streak: int
    frames_until_return: int
    last_seen: int
    times_dynamic: int


@dataclass
class _Row:
    excluded: bool = False
    static_streak: int = 0
    last_seen: int = -1
    times_dynamic: int = 0


class LifecycleTable:
    """Hash table of object states: once dynamic, an object stays excluded until it has
    been classified static in ``static_frames_to_return`` consecutive frames in which it
    was present (the paper's three-frame rule).

    Timing, pinned down: with N = ``static_frames_to_return``, the frame that brings the
    N-th consecutive static classification is already *included* — ``update`` for that
    frame no longer lists the object. A dynamic classification resets the streak (and
    excludes the object from that frame on). Frames in which the object is absent leave
    its state untouched: the streak neither advances nor resets, an excluded object stays
    excluded. Ids never seen before start included (a new object classified dynamic in its
    first frame is excluded from that frame).
    """

    def __init__(self, static_frames_to_return: int = 3):
        if isinstance(static_frames_to_return, bool) or not isinstance(static_frames_to_return, int) \
                or static_frames_to_return < 1:
            raise ValueError(
                f"LifecycleTable: static_frames_to_return must be an integer >= 1, got {static_frames_to_return!r}"
            )
        self.static_frames_to_return = static_frames_to_return
        self._rows: dict[int, _Row] = {}
        self._last_frame: int | None = None

    def reset(self) -> None:
        """Forget every object (a restarted run)."""
        self._rows.clear()
        self._last_frame = None

    def update(self, frame_index: int, present_ids: Iterable[int], dynamic_now: Iterable[int]) -> set[int]:
        """Record one frame's decisions; return the ids EXCLUDED from this frame on.

        ``present_ids``: the objects segmented in this frame. ``dynamic_now``: those of them
        classified dynamic (``GmmDecision.dynamic_now``); every other present object counts
        as classified static. The returned set holds every excluded object in the table,
        absent ones included: their Gaussians are still pruned by mapping. Frame indices
        must increase from call to call.
        """
        present = {int(i) for i in present_ids}
        dynamic = {int(i) for i in dynamic_now}
        if not dynamic <= present:
            raise ValueError(
                f"LifecycleTable.update(frame {frame_index}): ids {sorted(dynamic - present)} are "
                f"classified dynamic but not in present_ids"
            )
        if self._last_frame is not None and frame_index <= self._last_frame:
            raise ValueError(
                f"LifecycleTable.update: frame index {frame_index} does not follow the last one ({self._last_frame})"
            )
        self._last_frame = frame_index
        for oid in present:
            row = self._rows.setdefault(oid, _Row())
            row.last_seen = frame_index
            if oid in dynamic:
                row.excluded = True
                row.static_streak = 0
                row.times_dynamic += 1
            else:
                row.static_streak += 1
                if row.excluded and row.static_streak >= self.static_frames_to_return:
                    row.excluded = False
        return self.excluded_ids()

    def excluded_ids(self) -> set[int]:
        """Every object currently excluded (present or not)."""
        return {oid for oid, row in self._rows.items() if row.excluded}

    def state(self, object_id: int) -> ObjectState:
        """The object's state; an unknown id is reported as a new, included object."""
        row = self._rows.get(int(object_id), _Row())
        return ObjectState(
            excluded=row.excluded,
            static_streak=row.static_streak,
            frames_until_return=(
                max(self.static_frames_to_return - row.static_streak, 0) if row.excluded else 0
            ),
            last_seen=row.last_seen,
            times_dynamic=row.times_dynamic,
        )

    def snapshot(self) -> dict[int, ObjectState]:
        """Every known object's state, by id in ascending order (for the decision log)."""
        return {oid: self.state(oid) for oid in sorted(self._rows)}

    def __contains__(self, object_id: object) -> bool:
        return object_id in self._rows

    def __len__(self) -> int:
        return len(self._rows)

