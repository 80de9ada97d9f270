"""The typed Gassidy configuration: frozen dataclasses loaded from YAML and validated once.

Files follow MonoGS: a YAML file may say ``inherit_from: base.yaml`` (a path relative to
that file; chains are allowed, cycles are rejected) and then lists only what differs; the
child's values override the parent's recursively. The merged dict is converted into
:class:`GassidyConfig`, and every key is checked on the way in:

- an unknown key is an error that names its full path, the file it came from and the
  valid keys of its section (with the closest match suggested);
- a value of the wrong type is an error (ints are accepted for float fields, bools never
  for numbers, strings with a fixed choice set are checked against it);
- a value outside its field's range is an error that prints the range (``(0, 1)`` open,
  ``[0.5, 1.0]`` closed, ``>= 1``, ...);
- cross-field rules (``loss.lambda_lo <= loss.lambda_up``) are checked last.

Ranges, choices and help texts live in each field's metadata (see :func:`_field`) and are
enforced by one generic validator, so adding a field never needs validation code. The
same validator runs in ``__post_init__``, so a config built in Python (or changed with
``dataclasses.replace``) obeys the same rules as one loaded from a file.

Nothing else in the library reads YAML or untyped dicts: code receives a
``GassidyConfig`` (or one of its sections) and reads attributes.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Iterable, Literal, Mapping, Sequence, get_args, get_origin, get_type_hints

import yaml

from gassidy_core.errors import ConfigError

__all__ = [
    "CONFIG_DIR",
    "RenderConfig",
    "LossConfig",
    "TrackingConfig",
    "MotionModel",
    "DynamicsConfig",
    "KeyframeConfig",
    "MappingConfig",
    "SlamConfig",
    "DataConfig",
    "GassidyConfig",
    "load_config",
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
    "save_config",
    "field_help",
]

#: The configs shipped with the repository (``configs/base.yaml``, ``configs/tum.yaml``, ...).
CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

_INHERIT_KEY = "inherit_from"


# --------------------------------------------------------------------------------------
# YAML reading
# --------------------------------------------------------------------------------------


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-4`` as a float.

    PyYAML implements YAML 1.1, whose float pattern needs a dot (``1.0e-4``), so a user's
    ``fine_tol: 1e-4`` (or ``--set tracking.fine_tol=1e-4``) would arrive as the string
    "1e-4" and be rejected as a type error. YAML 1.2 reads it as a float; so do we.
    """


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def _yaml_load(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader


def _display_path(path: Path) -> str:
    """A path as the user would write it: relative to the working directory when inside it."""
    try:
        return os.path.relpath(path) if Path.cwd() in path.parents else str(path)
    except ValueError:  # another drive on Windows
        return str(path)


# --------------------------------------------------------------------------------------
# Field metadata and the generic validator
# --------------------------------------------------------------------------------------

_Number = (int, float)
_Range = tuple[float | int | None, float | int | None]


def _field(
    default: Any,
    help: str,  # noqa: A002 - the natural name for a help text
    *,
    range: _Range | None = None,  # noqa: A002
    closed: tuple[bool, bool] = (True, True),
) -> Any:
    """A config field: its default, a one-line help text and an optional numeric range.

    ``range=(lo, hi)`` with ``None`` for an open end; ``closed`` says whether each end is
    included. For tuple fields the range applies to every element. Choice sets are given
    by the annotation (``Literal["a", "b"]``), not here.
    """
    metadata: dict[str, Any] = {"help": help}
    if range is not None:
        metadata["range"] = range
        metadata["closed"] = closed
    if isinstance(default, (list, dict, set)):
        raise TypeError("config defaults must be immutable (use a tuple)")
    return field(default=default, metadata=metadata)


def _fmt_num(x: float | int) -> str:
    return repr(x)  # ranges are written as declared: (0, 1) stays "(0, 1)", 0.5 stays "0.5"


def _fmt_range(rng: _Range, closed: tuple[bool, bool]) -> str:
    lo, hi = rng
    if lo is not None and hi is not None:
        return f"{'[' if closed[0] else '('}{_fmt_num(lo)}, {_fmt_num(hi)}{']' if closed[1] else ')'}"
    if lo is not None:
        return f"{'>=' if closed[0] else '>'} {_fmt_num(lo)}"
    if hi is not None:
        return f"{'<=' if closed[1] else '<'} {_fmt_num(hi)}"
    return "any value"


def _in_range(value: float, rng: _Range, closed: tuple[bool, bool]) -> bool:
    lo, hi = rng
    if lo is not None and not (value >= lo if closed[0] else value > lo):
        return False
    if hi is not None and not (value <= hi if closed[1] else value < hi):
        return False
    return True


def _where(origin: str | None) -> str:
    return f" in {origin}" if origin else ""


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(c) for c in get_args(tp))
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} {_type_name(args[0])}"
    return {bool: "bool", int: "int", float: "float", str: "str"}.get(tp, getattr(tp, "__name__", str(tp)))


def _coerce(value: Any, tp: Any, key: str, origin: str | None) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in canonical form.

    Canonical form: ints become floats for float fields, lists become tuples.
    """

    def fail(extra: str = "") -> ConfigError:
        return ConfigError(
            f"config key '{key}'{_where(origin)}: expected {_type_name(tp)}, "
            f"got {value!r} ({type(value).__name__}){extra}"
        )

    if get_origin(tp) is Literal:
        choices = get_args(tp)
        if isinstance(value, bool) or value not in choices:
            close = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1)
            raise fail(f"; did you mean {close[0]!r}?" if close else "")
        return value
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise fail()
        if len(args) == 2 and args[1] is Ellipsis:
            elem_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                raise fail(f"; expected {len(args)} elements, got {len(value)}")
            elem_types = list(args)
        return tuple(_coerce(v, t, f"{key}[{i}]", origin) for i, (v, t) in enumerate(zip(value, elem_types)))
    if tp is bool:
        if not isinstance(value, bool):
            raise fail()
        return value
    if tp is int:
        # bool is a subclass of int; `coarse_iters: true` is a mistake, not 1.
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, _Number):
            raise fail()
        value = float(value)
        if not math.isfinite(value):
            raise fail("; the value must be finite")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise fail()
        return value
    raise TypeError(f"config field '{key}' has an unsupported annotation {tp!r}")  # a bug, not user input


def _check_range(value: Any, f: dataclasses.Field, key: str, origin: str | None) -> None:
    rng = f.metadata.get("range")
    if rng is None:
        return
    closed = f.metadata.get("closed", (True, True))
    for i, v in enumerate(value if isinstance(value, tuple) else (value,)):
        if not _in_range(v, rng, closed):
            where = f"{key}[{i}]" if isinstance(value, tuple) else key
            raise ConfigError(
                f"config key '{where}'{_where(origin)}: {v!r} is out of range; "
                f"allowed: {_fmt_range(rng, closed)}"
            )


class _Section:
    """Mixin for config sections: validates and canonicalises every field after __init__."""

    _section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        hints = get_type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            key = f"{self._section}.{f.name}"
            value = _coerce(getattr(self, f.name), hints[f.name], key, None)
            _check_range(value, f, key, None)
            object.__setattr__(self, f.name, value)  # frozen: canonical form (int -> float)


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------

_OPEN = (False, False)
_LEFT_OPEN = (False, True)
_RIGHT_OPEN = (True, False)
_POSITIVE: dict[str, Any] = {"range": (0, None), "closed": _LEFT_OPEN}  # "> 0"

#: Where tracking starts (``tracking.motion_model``; gassidy_core/slam/motion_model.py).
MotionModel = Literal["rotation", "damped", "constant_velocity", "none"]


@dataclass(frozen=True)
class RenderConfig(_Section):
    """Rasteriser choice and the few rendering constants."""

    _section: ClassVar[str] = "render"

    backend: Literal["auto", "cpu", "reference", "gsplat"] = _field(
        "auto", "rasteriser: auto (gsplat on CUDA, else the C++ CPU kernel), cpu, reference (PyTorch), gsplat"
    )
    near_m: float = _field(0.01, "Gaussians closer to the camera than this (metres) are culled", **_POSITIVE)
    eps2d: float = _field(0.3, "2D low-pass dilation added to every projected covariance (px^2)", range=(0, None))
    background: tuple[float, float, float] = _field(
        (0.0, 0.0, 0.0), "RGB colour behind the map, each in [0, 1]", range=(0, 1)
    )


@dataclass(frozen=True)
class LossConfig(_Section):
    """Adaptive photometric/geometric weight: lambda_a = lo + (up - lo) * invalid-depth fraction."""

    _section: ClassVar[str] = "loss"

    lambda_lo: float = _field(0.88, "photometric weight when every depth pixel is valid", range=(0, 1))
    lambda_up: float = _field(0.95, "photometric weight when no depth pixel is valid", range=(0, 1))


@dataclass(frozen=True)
class TrackingConfig(_Section):
    """Per-frame pose optimisation: coarse phase (loss flows) then fine phase."""

    _section: ClassVar[str] = "tracking"

    coarse_iters: int = _field(
        40, "coarse-phase iterations K (background loss only; loss flows need >= 2 samples)", range=(2, None)
    )
    fine_max_iters: int = _field(100, "iteration cap of the fine phase", range=(0, None))
    # On the loss, not on Adam's step norm: the rate bounds that step, so a norm stop ended
    # the phase where the decayed rate fell below the tolerance, converged or not.
    # (docs/experiments.md: the measurements behind 5 on all three real slices.)
    fine_patience: int = _field(
        5, "the fine phase stops when its loss has reached no new minimum for this many iterations, and keeps "
        "the pose of the minimum", range=(1, None)
    )
    lr_rotation: float = _field(0.005, "learning rate of the rotation part of the pose update", **_POSITIVE)
    lr_translation: float = _field(0.005, "learning rate of the translation part of the pose update", **_POSITIVE)
    fine_lr_decay: float = _field(
        0.97, "fine phase: learning rates shrink by this factor every iteration (1 = constant)",
        range=(0, 1), closed=_LEFT_OPEN,
    )
    fine_lr_scale: float = _field(
        0.5, "fine phase: the pose learning rates times this (it starts from the coarse pose, already close)",
        **_POSITIVE,
    )
    fine_warm_start: bool = _field(
        True, "fine phase: Adam continues from the coarse phase's moment estimates instead of starting afresh "
        "(a fresh Adam's first step is the full learning rate on every coordinate, away from the coarse pose)"
    )
    motion_model: MotionModel = _field(
        "rotation", "where tracking starts: rotation (the last frame's rotation carried on about the camera's "
        "centre, the centre held), damped (each part of the last motion, translation and rotation, scaled by "
        "how well each step foretold the next over the last second: its lag-1 autocorrelation, in [0, 1]), "
        "constant_velocity (the last frame's motion repeated) or none (the previous pose); a last step above "
        "10 cm or 10 deg is a tracking failure and is not extrapolated"
    )
    feature_guess: bool = _field(
        False, "start tracking from the camera motion since the last tracked frame that ORB features on the pixels "
        "of no object give (PnP with RANSAC); the motion model's guess where they do not determine it"
    )
    object_weight: Literal["equal", "pixels"] = _field(
        "equal", "fine phase: equal (the paper's L_B + sum_j L_O(j): each object's mean loss counts as much as "
        "the whole background's, however small the object) or pixels (each object in use weighs in proportion "
        "to its pixels: the loss is the mean over every pixel in use, background or object)"
    )
    coarse_pose: Literal["last", "lowest"] = _field(
        "lowest", "the coarse phase's pose: lowest (of the K iterates, the one whose background loss was lowest) "
        "or last (after the K-th step, which no loss has checked: Adam's steps stay near the learning rate, so it "
        "can end further from the optimum than it began)"
    )
    exposure: bool = _field(True, "optimise a per-frame affine exposure (brightness) correction, as MonoGS")
    resolution_scale: float = _field(
        0.5, "tracking renders at this fraction of the processing resolution", range=(0, 1), closed=_LEFT_OPEN
    )
    depth_outlier_factor: float = _field(
        0.0, "background pixels whose depth the map contradicts by more than this many times the frame's median "
        "disagreement lose their depth term in tracking (0 = none)", range=(0, None))
    centre_prior: float = _field(
        0.0, "opt-in: weight per m^2, relative to the fine loss's own level, of the last camera centre (with "
        "feature_guess, the centre the features give), fused with the fine loss's curvature after the fine phase "
        "(0 = off)", range=(0, None))
    pyramid_levels: int = _field(
        1, "tracking image pyramid levels, each half the size of the one above: the coarse phase (the loss flows) "
        "runs on the coarsest, the fine phase on the finest (1 = both at resolution_scale)", range=(1, None))


@dataclass(frozen=True)
class DynamicsConfig(_Section):
    """The dynamic-object decision from rendering loss flows (GMM + lifecycle table)."""

    _section: ClassVar[str] = "dynamics"

    theta: float = _field(0.999, "an object is dynamic this frame when P(dynamic) > theta", range=(0, 1), closed=_OPEN)
    aic_rule: Literal["lower", "paper_literal"] = _field(
        "lower", "GMM component count: lower (lower AIC wins) or paper_literal (1 component when AIC_2 > 0)"
    )
    static_frames_to_return: int = _field(
        3, "consecutive static classifications before an excluded object is used again", range=(1, None)
    )
    gmm_max_components: int = _field(2, "largest GMM component count tried (1 = never dynamic)", range=(1, 2))
    evidence: Literal["flows", "flows_and_depth"] = _field(
        "flows_and_depth", "what makes an object dynamic: flows = the paper's loss flows -> GMM -> theta alone; "
        "flows_and_depth = its pixels in the free space of the frame free_space_gap back, or else in front of the "
        "map's depth (depth_conflict), or the flows (flows_frames in a row)"
    )
    depth_margin_m: float = _field(0.15, "observed depth nearer than the rendered by more than this disagrees "
                                   "(metres)", **_POSITIVE)
    depth_conflict: float = _field(
        0.3, "flows_and_depth: dynamic when more than this share of the object's pixels disagree", range=(0, 1)
    )
    flows_frames: int = _field(
        2, "flows_and_depth: frames in a row the flows alone must call an object dynamic to exclude it (the depth "
        "evidence excludes at once; 1 = every verdict of the flows, as the paper)", range=(1, None)
    )
    filter: Literal["evidence", "lifecycle"] = _field(
        "lifecycle", "how per-frame verdicts become the excluded set: evidence = each object's log-odds of moving, "
        "accumulated over its frames (new objects undecided until shown static); lifecycle = the paper's table "
        "(new objects in use; once dynamic, out until static_frames_to_return static frames)"
    )
    evidence_decay: float = _field(0.7, "evidence: the log-odds' decay per frame with evidence (1 = none)",
                                   range=(0, 1), closed=_LEFT_OPEN)
    p_static: float = _field(0.3, "evidence: an object is used when its P(moving) falls below this", range=(0, 0.5),
                             closed=_OPEN)
    evidence_frames: int = _field(3, "evidence: frames with evidence a new object needs before it is used",
                                  range=(1, None))
    depth_weight: float = _field(1.0, "evidence: weight of the in-front-of-map share's vote", range=(0, None))
    flows_weight: float = _field(0.5, "evidence: weight of the loss flows' vote (2 P(dynamic) - 1)", range=(0, None))
    free_space_gap: int = _field(
        10, "the depth evidence compares each object with the frame this many frames back: its share of pixels "
        "where that frame saw through it, or saw it nearer (slam/free_space.py), stands in for its share in front "
        "of the map wherever that frame saw there; 0 = the map's depth only",
        range=(0, None)
    )
    free_space_even: float = _field(0.15, "evidence: the free-space share that votes neither way", range=(0, 1),
                                    closed=_OPEN)
    free_space_tolerance: float = _field(
        0.0125, "how far, as a share of the frame width, a pixel's landing in the earlier frame may be off for the "
        "pose error: it is in free space only if that frame saw beyond it everywhere within reach", range=(0, 0.1))
    seed: int = _field(0, "random seed of the GMM fit")


@dataclass(frozen=True)
class KeyframeConfig(_Section):
    """Keyframe selection: co-visibility plus the GS-SLAM translation and gap checks."""

    _section: ClassVar[str] = "keyframes"

    iou_max: float = _field(
        0.8, "keyframe when the co-visibility IoU with the last keyframe is below this", range=(0, 1), closed=_LEFT_OPEN
    )
    oc_min: float = _field(0.2, "... and the overlap coefficient is above this", range=(0, 1))
    translation_frac: float = _field(
        0.08, "keyframe when the translation since the last keyframe exceeds this fraction of the median depth",
        **_POSITIVE,
    )
    max_gap: int = _field(30, "keyframe at least every this many frames", range=(1, None))
    max_uncovered: float = _field(
        0.1, "keyframe when more than this share of the frame's pixels with depth shows no map (1 = off)",
        range=(0, 1),
    )


@dataclass(frozen=True)
class MappingConfig(_Section):
    """Map updates on keyframes: window optimisation, densification from depth, pruning."""

    _section: ClassVar[str] = "mapping"

    window_size: int = _field(8, "keyframes optimised together", range=(1, None))
    iters: int = _field(40, "mapping iterations per keyframe", range=(0, None))
    init_iters: int = _field(200, "mapping iterations on the first frame", range=(0, None))
    downsample_first: int = _field(
        32, "keep one in this many valid pixels of a 640x480 frame when initialising from the first frame "
        "(scaled with the processing size, so the map gets the same number of Gaussians)", range=(1, None)
    )
    downsample_keyframe: int = _field(
        128, "keep one in this many pixels of a 640x480 frame when adding Gaussians from a keyframe", range=(1, None)
    )
    opacity_prune: float = _field(
        0.05, "Gaussians whose opacity falls below this are removed", range=(0, 1), closed=_RIGHT_OPEN
    )
    scale_reg: float = _field(10.0, "weight of the scale regulariser", range=(0, None))
    lr_means: float = _field(1e-4, "learning rate of the means", **_POSITIVE)
    lr_colors: float = _field(2.5e-3, "learning rate of the colours", **_POSITIVE)
    lr_opacity: float = _field(0.05, "learning rate of the opacity logits", **_POSITIVE)
    lr_scales: float = _field(1e-3, "learning rate of the log-scales", **_POSITIVE)
    lr_rotations: float = _field(1e-3, "learning rate of the quaternions", **_POSITIVE)
    optimise_poses: bool = _field(
        False, "refine the window keyframes' poses and exposures together with the map (MonoGS's back end); "
        "the oldest keyframe of the window stays fixed (gauge)"
    )
    lr_pose_translation: float = _field(
        1e-3, "optimise_poses: learning rate of a keyframe pose's translation update (metres per iteration)",
        **_POSITIVE)
    lr_pose_rotation: float = _field(
        1e-3, "optimise_poses: learning rate of a keyframe pose's rotation update (radians per iteration)",
        **_POSITIVE)
    threaded: bool = _field(
        True, "map keyframes on a thread of their own while the next frames are tracked (MonoGS's back end); "
        "no new keyframe is taken until the last one's map is in"
    )
    join_frames: int = _field(
        2, "threaded with slam.deterministic: a keyframe's map is taken exactly this many frames after it "
        "(waiting for it if need be), so that every run gives the same result; 1 = the next frame", range=(1, None)
    )
    seed_explained: bool = _field(
        False, "on keyframes, seed 1 in downsample_keyframe of all usable pixels (the paper's reading, "
        "docs/design.md §5), also where the map already explains the view; false = only where it does not "
        "(at downsample_first), so the map grows with new surface only",
    )
    explained_alpha: float = _field(
        0.95, "a keyframe pixel is explained by the map (no new Gaussian there) when the map renders it at "
        "more than this opaque and within 5 % of its depth", range=(0, 1), closed=_LEFT_OPEN,
    )
    # 1.5 with probation copies at the first frame's density (below): the 600-frame long run's
    # map stops growing at ~24k Gaussians from frame 300 on (34k without), crowd 2.82 cm
    # (2.66 without), fr1/rpy 4.97 (5.02) with half the Gaussians (docs/design.md §5).
    max_density: float = _field(
        1.5, "keyframes seed no pixel whose cell (twice the first frame's grid step) already holds this many "
        "times the first frame's seeding density of Gaussians on the observed surface; bounds the map on a "
        "scene seen again and again. 0 = no limit", range=(0, None),
    )
    init_fill: bool = _field(
        True, "after the first frame's fit, seed it once more where its own map leaves it unexplained and "
        "not max_density-crowded (the keyframe rule, on a grid offset by half a step), and fit again; "
        "false = the first frame seeded once, as the paper reads (docs/design.md §3; the first keyframe then "
        "doubles the map)",
    )
    fill_frames: bool = _field(
        False, "between keyframes, seed each tracked frame's pixels with depth that no object covers and the "
        "map renders nothing at (opacity below 0.5), not max_density-crowded, at the first frame's density, "
        "unfitted until a keyframe's mapping sees them; false = only keyframes add Gaussians",
    )
    probation_downsample: int = _field(
        0, "keep one in this many pixels of a 640x480 frame (scaled like downsample_first) when re-seeding "
        "an excluded object as probation Gaussians; 0 = downsample_first (the first frame's density)",
        range=(0, None),
    )
    reseed_excluded: bool = _field(
        True, "on keyframes, re-seed excluded objects from their current pixels as probation Gaussians "
        "(hidden from tracking and from other views), so an object that stopped can be judged static "
        "again and return; false = the paper read literally (no Gaussians from dynamic pixels, "
        "docs/design.md §5)",
    )
    carve_margin_m: float = _field(
        0.15, "on keyframes, remove Gaussians the sensor sees through: in front of every observed depth "
        "around their pixel by more than this (metres; 0 = off). Removes ghosts of objects that moved on, "
        "whatever their id", range=(0, None),
    )
    prune_moved_on: bool = _field(
        True, "between keyframes, remove an excluded object's probation Gaussians as soon as it is judged "
        "dynamic again (they stand where it was: ghosts); false = only on the next keyframe",
    )

    @property
    def probation_factor(self) -> int:
        """The probation copies' downsampling factor (640x480 pixels per Gaussian) in effect."""
        return self.probation_downsample or self.downsample_first


@dataclass(frozen=True)
class SlamConfig(_Section):
    """Switches of the whole pipeline."""

    _section: ClassVar[str] = "slam"

    dynamic: bool = _field(True, "dynamic-object handling; false = the static GS-SLAM-style baseline")
    deterministic: bool = _field(
        True, "the same result on every run: seeded, mapping on a fixed thread count, and threaded mapping "
        "joined at fixed frames (mapping.join_frames); false = the tracker takes each keyframe's map as soon "
        "as it is ready (faster, timing-dependent)"
    )
    threads: int = _field(
        0, "OpenMP threads of tracking and mapping; 0 = auto: mapping on a fixed count (all cores inline, half "
        "on the mapping thread), tracking on the cores left free, one fewer per core other processes keep "
        "busy (tracking's result does not depend on it)", range=(0, None)
    )


@dataclass(frozen=True)
class DataConfig(_Section):
    """Which frames to read and how to preprocess them."""

    _section: ClassVar[str] = "data"

    start: int = _field(0, "first frame index", range=(0, None))
    stride: int = _field(1, "use every stride-th frame", range=(1, None))
    max_frames: int = _field(0, "stop after this many frames (0 = all)", range=(0, None))
    width: int = _field(0, "processing width in pixels (0 = native)", range=(0, None))
    height: int = _field(0, "processing height in pixels (0 = native)", range=(0, None))
    depth_scale: float = _field(5000.0, "depth PNG units per metre", **_POSITIVE)
    max_depth_m: float = _field(0.0, "depth beyond this is treated as invalid (0 = no cap)", range=(0, None))
    prefetch: int = _field(4, "frames decoded ahead in a background thread (0 = synchronous)", range=(0, None))


def _cross_check(sections: Mapping[str, Any], origins: Mapping[str, str]) -> None:
    """Rules that involve more than one field. ``sections``: name -> section dataclass."""
    loss = sections["loss"]
    if loss.lambda_lo > loss.lambda_up:
        where = sorted({o for k in ("loss.lambda_lo", "loss.lambda_up") if (o := origins.get(k))})
        raise ConfigError(
            f"config key 'loss.lambda_lo' = {loss.lambda_lo!r} must be <= 'loss.lambda_up' = {loss.lambda_up!r}"
            + (f" (set in {', '.join(where)})" if where else "")
        )


@dataclass(frozen=True)
class GassidyConfig:
    """The whole configuration; one attribute per YAML section."""

    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    slam: SlamConfig = field(default_factory=SlamConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def __post_init__(self) -> None:
        hints = get_type_hints(type(self))
        for f in dataclasses.fields(self):
            if not isinstance(getattr(self, f.name), hints[f.name]):
                raise ConfigError(f"config section '{f.name}' must be a {hints[f.name].__name__}")
        _cross_check({f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, {})


def _section_types() -> dict[str, type]:
    hints = get_type_hints(GassidyConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(GassidyConfig)}


def field_help(section: str, key: str) -> str:
    """The help text of ``section.key`` (for CLI help and viewer tooltips)."""
    for f in dataclasses.fields(_section_types()[section]):
        if f.name == key:
            return f.metadata["help"]
    raise KeyError(f"{section}.{key}")


# --------------------------------------------------------------------------------------
# dict <-> dataclasses
# --------------------------------------------------------------------------------------


#: Keys of earlier versions that no longer exist, and why: an old config or run folder's
#: config.yaml names them, and the user should learn what happened, not only that the key is unknown.
RETIRED_KEYS = {
    f"tracking.{key}": "the Gauss-Newton fine phase was removed (no clear gain over Adam; its figures are in "
                       "docs/experiments.md); delete the key"
    for key in ("fine_solver", "previous_frame_weight", "gn_levels", "gn_iters")
} | {
    "tracking.fine_tol": "the fine phase stops on its loss now, not on the pose update's norm; use "
                         "tracking.fine_patience (iterations without a new minimum) and delete the key",
}


def _unknown_key(key: str, section: str | None, valid: Sequence[str], origin: str | None) -> ConfigError:
    if key in RETIRED_KEYS:
        return ConfigError(f"config key '{key}'{_where(origin)} no longer exists: {RETIRED_KEYS[key]}")
    name = key.rsplit(".", 1)[-1]
    close = difflib.get_close_matches(name, valid, n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    what = f"valid keys of '{section}'" if section else "valid sections"
    kind = "key" if section else "section"
    return ConfigError(f"unknown config {kind} '{key}'{_where(origin)}{hint}; {what}: {', '.join(valid)}")


def config_from_dict(data: Mapping[str, Any], origins: Mapping[str, str] | None = None) -> GassidyConfig:
    """Validate a (merged) config dict and build the dataclasses; missing keys take defaults.

    ``origins`` maps dotted key paths (``"tracking.coarse_iters"``) or section names to a
    human-readable source (a file path, an override string) used in error messages.
    """
    origins = dict(origins or {})
    if not isinstance(data, Mapping):
        raise ConfigError(f"a config must be a mapping of sections, got {type(data).__name__}")
    types = _section_types()
    sections: dict[str, Any] = {}
    for name, values in data.items():
        if name not in types:
            raise _unknown_key(str(name), None, list(types), origins.get(str(name)))
        if values is None:  # `tracking:` with everything commented out
            values = {}
        if not isinstance(values, Mapping):
            raise ConfigError(
                f"config section '{name}'{_where(origins.get(name))}: expected a mapping of keys, got {values!r}"
            )
        cls = types[name]
        hints = get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in values.items():
            path = f"{name}.{key}"
            origin = origins.get(path, origins.get(name))
            if key not in fields:
                raise _unknown_key(path, name, list(fields), origin)
            value = _coerce(value, hints[key], path, origin)
            _check_range(value, fields[key], path, origin)
            kwargs[key] = value
        sections[name] = cls(**kwargs)
    for name, cls in types.items():
        sections.setdefault(name, cls())
    _cross_check(sections, origins)
    return GassidyConfig(**sections)


def config_to_dict(cfg: GassidyConfig) -> dict[str, dict[str, Any]]:
    """Plain nested dict of the resolved config (tuples as lists), ready for YAML or JSON."""

    def plain(v: Any) -> Any:
        return [plain(x) for x in v] if isinstance(v, tuple) else v

    return {
        f.name: {g.name: plain(getattr(getattr(cfg, f.name), g.name)) for g in dataclasses.fields(getattr(cfg, f.name))}
        for f in dataclasses.fields(cfg)
    }


# --------------------------------------------------------------------------------------
# Files, inheritance, overrides
# --------------------------------------------------------------------------------------


def _merge(base: dict, child: Mapping, origins: dict[str, str], child_origin: str, prefix: str = "") -> dict:
    """Recursive dict merge, child wins; records which source set each key path."""
    out = dict(base)
    for key, value in child.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value, origins, child_origin, f"{path}.")
        elif value is None and isinstance(out.get(key), Mapping):
            continue  # an empty section in the child changes nothing
        else:
            out[key] = value
            origins[path] = child_origin
            if isinstance(value, Mapping):
                for sub in value:
                    origins[f"{path}.{sub}"] = child_origin
    return out


def _read_chain(path: Path, stack: tuple[Path, ...], origins: dict[str, str]) -> dict:
    """The dict of ``path`` with its ``inherit_from`` ancestors merged underneath."""
    path = path.resolve()
    if path in stack:
        chain = " -> ".join(_display_path(p) for p in (*stack, path))
        raise ConfigError(f"config inheritance cycle: {chain}")
    if not path.is_file():
        via = f" (inherited from {_display_path(stack[-1])})" if stack else ""
        raise ConfigError(f"config file {_display_path(path)} does not exist{via}")
    try:
        data = _yaml_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {_display_path(path)} is not valid YAML: {exc}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"config file {_display_path(path)} must hold a mapping of sections, got {type(data).__name__}"
        )
    parent_name = data.pop(_INHERIT_KEY, None)
    merged: dict = {}
    if parent_name is not None:
        if not isinstance(parent_name, str) or not parent_name:
            raise ConfigError(f"'{_INHERIT_KEY}' in {_display_path(path)} must be a file path, got {parent_name!r}")
        merged = _read_chain(path.parent / parent_name, (*stack, path), origins)
    return _merge(merged, data, origins, _display_path(path))


def _resolve_path(path: str | os.PathLike | None) -> Path:
    if path is None:
        return CONFIG_DIR / "base.yaml"
    p = Path(path)
    if p.is_file():
        return p
    # A bare name ("tum", "tum.yaml") means a config shipped in the repository.
    if len(p.parts) == 1:
        shipped = CONFIG_DIR / (p.name if p.suffix in (".yaml", ".yml") else f"{p.name}.yaml")
        if shipped.is_file():
            return shipped
    available = ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.yaml")))
    raise ConfigError(f"config file {p} does not exist (shipped configs in {_display_path(CONFIG_DIR)}: {available})")


def _parse_override(text: str) -> tuple[list[str], Any]:
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError(f"config override {text!r} must look like section.key=value")
    key, _, raw = text.partition("=")
    parts = [p.strip() for p in key.strip().split(".")]
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"config override {text!r} must look like section.key=value")
    try:
        value = _yaml_load(raw.strip()) if raw.strip() else None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config override {text!r}: the value is not valid YAML ({exc})") from None
    return parts, value


def _apply_override_strings(data: dict, origins: dict[str, str], overrides: Iterable[str]) -> dict:
    if isinstance(overrides, str):
        overrides = [overrides]  # a lone string would otherwise be split into characters
    for text in overrides:
        parts, value = _parse_override(text)
        nested: Any = value
        for part in reversed(parts):
            nested = {part: nested}
        data = _merge(data, nested, origins, f"override '{text}'")
    return data


def load_config(path: str | os.PathLike | None = None, overrides: Iterable[str] = ()) -> GassidyConfig:
    """Load, merge (``inherit_from``), override and validate a config.

    ``path``: a YAML file; None for the shipped ``configs/base.yaml``; or a bare name such
    as ``"tum"`` for ``configs/tum.yaml``. ``overrides``: strings ``section.key=value``
    (the CLI's ``--set``), values parsed as YAML, applied after the file. Raises
    :class:`ConfigError` naming the key, its source and what is allowed.
    """
    origins: dict[str, str] = {}
    data = _read_chain(_resolve_path(path), (), origins)
    data = _apply_override_strings(data, origins, overrides)
    return config_from_dict(data, origins)


def apply_overrides(cfg: GassidyConfig, overrides: Iterable[str]) -> GassidyConfig:
    """A new validated config: ``cfg`` with ``section.key=value`` overrides applied."""
    origins: dict[str, str] = {}
    data = _apply_override_strings(config_to_dict(cfg), origins, overrides)
    return config_from_dict(data, origins)


def save_config(cfg: GassidyConfig, path: str | os.PathLike) -> Path:
    """Write the fully resolved config (no ``inherit_from``) as YAML; loads back equal."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "# Resolved Gassidy configuration: every key, after inheritance and overrides.\n" + yaml.safe_dump(
        config_to_dict(cfg), sort_keys=False, default_flow_style=False
    )
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)  # a crash mid-write never leaves a half config next to results
    return path
