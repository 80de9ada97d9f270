"""What `gassidy bench` runs: the sequences of each suite and the settings of --quick and
of the full run.

Synthetic variants are generated, so they are always present. TUM and BONN sequences are
used when their folder is found under the data root (``--data-root``, ``$GASSIDY_DATA`` or
``./data``, as `gassidy run` looks them up) and skipped with the reason otherwise. The
real sequences are the paper's Tables I (TUM) and II (BONN).
"""
from __future__ import annotations

from dataclasses import dataclass

from gassidy_core.errors import DatasetError

__all__ = ["SUITES", "SUITE_NAMES", "Settings", "QUICK", "FULL", "REAL", "settings_for", "Selection", "select",
           "slug"]

SUITES: dict[str, tuple[str, ...]] = {
    # crowd: the hard scene (three people close to the camera, 20-40 % of the view, the
    # camera at TUM walking speed), where a static SLAM should be clearly hurt.
    "synthetic": ("synthetic/walking", "synthetic/moved_box", "synthetic/static", "synthetic/crowd"),
    "tum": ("tum/walk_xyz", "tum/walk_half", "tum/walk_static", "tum/sit_half"),
    "bonn": ("bonn/balloon", "bonn/balloon2", "bonn/ps_track", "bonn/ps_track2", "bonn/mv_box2"),
    # The real slices in ../shared/data (GASSIDY_DATA=../shared/data): people walking close
    # to a hand-held Kinect (walking in after 2 s; walking across the first frame, two of
    # them stopping a while), and a static office under fast rotation. Each its own row.
    "real": ("bonn/crowd", "bonn/crowd_420", "tum/fr1_rpy"),
}
SUITE_NAMES = (*SUITES, "all")
# "all" is the paper's tables and the synthetic scenes; the real slices are a suite of their own.
_ALL = ("synthetic", "tum", "bonn")


@dataclass(frozen=True)
class Settings:
    """Frames per sequence (None: all) and the --set overrides every run of a bench gets."""

    name: str
    frames: int | None
    overrides: tuple[str, ...]


# The quick look (the viewer's built-in size): 160x120 processing, tracking at that size, a keyframe at least
# every 5 frames. 30 frames x 4 variants x (Gassidy + baseline) takes about 10 minutes
# on 2 idle cores: a minute or so per run at the 0.5-0.6 frames/s that benchmarks/slam.py
# measured at these settings.
QUICK = Settings("quick", 30, ("data.width=160", "data.height=120", "tracking.resolution_scale=1.0",
                               "keyframes.max_gap=5"))
# Full: 320x240 processing (tracking at half of it, the config default), longer sequences
# for the synthetic scenes and every frame of a real one.
FULL_SYNTHETIC_FRAMES = 120
FULL = Settings("full", None, ("data.width=320", "data.height=240", "keyframes.max_gap=5"))
# The real slices: every frame at each dataset's default config (configs/tum.yaml,
# configs/bonn.yaml), --quick or not: they are short, and a real sequence at 160x120 says
# little about what a user gets.
REAL = Settings("real", None, ())


def settings_for(suite: str, quick: bool) -> Settings:
    """The settings a suite runs with."""
    if suite == "real":
        return REAL
    return QUICK if quick else FULL


def frames_for(settings: Settings, sequence: str) -> int | None:
    """A synthetic scene needs a length (its motion is laid out over it); real ones default
    to every frame in the full run."""
    if settings.frames is not None:
        return settings.frames
    return FULL_SYNTHETIC_FRAMES if sequence.startswith("synthetic/") else None


@dataclass
class Selection:
    present: list[str]
    skipped: list[tuple[str, str]]   # (sequence, why)


def slug(name: str) -> str:
    """A file-name-safe form of a sequence name (synthetic/walking -> synthetic_walking)."""
    keep = [c if c.isalnum() or c in "-_.=," else "_" for c in name.strip("/")]
    return "".join(keep) or "sequence"


def _short_reason(name: str, data_root: str | None) -> str | None:
    """One line for a known sequence that is absent: where it was looked for, where to get it."""
    from gassidy_core.data.registry import (
        BONN_DOWNLOAD_URL,
        SEQUENCES,
        SLICE_SEQUENCES,
        TUM_DOWNLOAD_URL,
        default_data_root,
    )

    folder = SEQUENCES.get(name) or SLICE_SEQUENCES.get(name)
    if folder is None:
        return None
    root = default_data_root(data_root)
    prefix = name.split("/", 1)[0]
    where = (f"folder {folder} not found under the data root {root} (looked at {root / folder} and "
             f"{root / prefix / folder}; set --data-root or $GASSIDY_DATA)")
    if name in SLICE_SEQUENCES:
        return f"{where}; it is a slice of an official recording, kept in ../shared/data (not downloadable)"
    url = BONN_DOWNLOAD_URL if prefix == "bonn" else TUM_DOWNLOAD_URL
    return f"{where}; download: {url}"


def _candidates(suite: str) -> list[str]:
    if suite not in SUITE_NAMES:
        raise DatasetError(f"unknown suite {suite!r}; choose one of {', '.join(SUITE_NAMES)}")
    names = list(_ALL) if suite == "all" else [suite]
    out: list[str] = []
    for n in names:
        out += SUITES[n]
    return out


def select(suite: str, data_root: str | None = None, *, only: list[str] | None = None) -> Selection:
    """The suite's sequences, split into present and skipped (with the reason).

    ``only``: run just these names (each must belong to the suite, or be any other short
    name or folder the user asks for explicitly)."""
    from gassidy_core.data.registry import resolve

    names = list(only) if only else _candidates(suite)
    sel = Selection([], [])
    for name in names:
        if name.startswith("synthetic/") or name == "synthetic":
            sel.present.append(name)
            continue
        try:
            resolve(name, data_root)
        except DatasetError as exc:
            sel.skipped.append((name, _short_reason(name, data_root) or str(exc)))
            continue
        sel.present.append(name)
    return sel
