"""Short dataset names (``tum/walk_xyz``, ``bonn/balloon``) -> official folders under a data
root, and :func:`open_dataset`, which picks the loader.

A TUM / BONN sequence may also be named by its official folder name (``rgbd_bonn_crowd``,
also as ``bonn/rgbd_bonn_crowd``); ``gassidy download`` (gassidy_core/data/download.py)
fetches any of them. Slices cut out of an official recording under a folder name of
their own (``bonn/crowd_420`` -> ``rgbd_bonn_crowd_420``, :data:`SLICE_SEQUENCES`) are
opened the same way but are not downloadable.

Data root: the ``data_root`` argument, else ``$GASSIDY_DATA``, else ``./data``. A sequence
folder is looked for as ``<root>/<folder>`` and as ``<root>/tum/<folder>`` (or
``<root>/bonn/<folder>``), so both a flat download directory and one sorted by dataset work.
"""
from __future__ import annotations

import inspect
import os
import shlex
from pathlib import Path
from typing import Callable

from gassidy_core.errors import DatasetError
from gassidy_core.data.base import Dataset
from gassidy_core.data.bonn import BONN_DOWNLOAD_URL, BonnDataset
from gassidy_core.data.tum import TUM_DOWNLOAD_URL, TUMDataset, missing_folder_error

# Every TUM RGB-D benchmark sequence (the download page's lists, without the calibration,
# validation and secret test recordings): tum/fr<N>_<rest of the official name>.
_TUM_OFFICIAL = {
    1: ("360", "floor", "desk", "desk2", "room", "rpy", "xyz", "plant", "teddy"),
    2: ("xyz", "rpy", "360_hemisphere", "360_kidnap", "desk", "desk_with_person", "large_no_loop",
        "large_with_loop", "pioneer_360", "pioneer_slam", "pioneer_slam2", "pioneer_slam3", "coke",
        "dishes", "flowerbouquet", "flowerbouquet_brownbackground", "metallic_sphere", "metallic_sphere2"),
    3: ("long_office_household", "nostructure_notexture_far", "nostructure_notexture_near_withloop",
        "nostructure_texture_far", "nostructure_texture_near_withloop", "structure_notexture_far",
        "structure_notexture_near", "structure_texture_far", "structure_texture_near",
        "sitting_static", "sitting_xyz", "sitting_halfsphere", "sitting_rpy",
        "walking_static", "walking_xyz", "walking_halfsphere", "walking_rpy",
        "cabinet", "large_cabinet", "teddy"),
}
_TUM = {
    # dynamic fr3 sequences, short
    "walk_static": "walking_static", "walk_xyz": "walking_xyz",
    "walk_half": "walking_halfsphere", "walk_rpy": "walking_rpy",
    "sit_static": "sitting_static", "sit_xyz": "sitting_xyz",
    "sit_half": "sitting_halfsphere", "sit_rpy": "sitting_rpy",
    "fr3_office": "long_office_household",
}
TUM_SEQUENCES = {f"tum/{k}": f"rgbd_dataset_freiburg3_{v}" for k, v in _TUM.items()}
TUM_SEQUENCES.update({f"tum/fr{n}_{rest}": f"rgbd_dataset_freiburg{n}_{rest}"
                      for n, names in _TUM_OFFICIAL.items() for rest in names})

# BONN folder names as published (rgbd_bonn_<sequence>); short aliases first, then every
# official sequence name also accepted as is (bonn/person_tracking2 ...).
_BONN_OFFICIAL = (
    "balloon", "balloon2", "balloon_tracking", "balloon_tracking2", "crowd", "crowd2", "crowd3",
    "kidnapping_box", "kidnapping_box2", "moving_nonobstructing_box", "moving_nonobstructing_box2",
    "moving_obstructing_box", "moving_obstructing_box2", "person_tracking", "person_tracking2",
    "placing_nonobstructing_box", "placing_nonobstructing_box2", "placing_nonobstructing_box3",
    "placing_obstructing_box", "removing_nonobstructing_box", "removing_nonobstructing_box2",
    "removing_obstructing_box", "synchronous", "synchronous2", "static", "static_close_far",
)
_BONN_ALIASES = {
    "ps_track": "person_tracking", "ps_track2": "person_tracking2",
    "mv_box": "moving_nonobstructing_box", "mv_box2": "moving_nonobstructing_box2",
    "mv_obs_box": "moving_obstructing_box", "mv_obs_box2": "moving_obstructing_box2",
    "sync": "synchronous", "sync2": "synchronous2",
}
BONN_SEQUENCES = {f"bonn/{k}": f"rgbd_bonn_{v}" for k, v in _BONN_ALIASES.items()}
BONN_SEQUENCES.update({f"bonn/{v}": f"rgbd_bonn_{v}" for v in _BONN_OFFICIAL})

SEQUENCES: dict[str, str] = {**TUM_SEQUENCES, **BONN_SEQUENCES}
# Frames of an official recording kept as a folder of their own (the real slices in
# ../shared/data): a short name to open them by, kept apart from SEQUENCES because no
# archive of that name exists to download.
SLICE_SEQUENCES: dict[str, str] = {
    "bonn/crowd_420": "rgbd_bonn_crowd_420",   # pairs 420-569 of rgbd_bonn_crowd
}
# official folder -> its first (preferred) short name: tum/walk_xyz before tum/fr3_walking_xyz
_FOLDERS: dict[str, str] = {folder: short for short, folder in reversed(SEQUENCES.items())}

# Other loaders (e.g. the built-in synthetic scene) can claim a name prefix here:
# register_loader("synthetic", lambda name, data_root, **options: SyntheticDataset(...)).
_LOADERS: dict[str, Callable[..., Dataset]] = {}


def register_loader(prefix: str, factory: Callable[..., Dataset]) -> None:
    """Route names ``<prefix>`` and ``<prefix>/...`` to ``factory(name, data_root, **options)``."""
    _LOADERS[prefix.strip("/")] = factory


def default_data_root(data_root: str | Path | None = None) -> Path:
    if data_root is not None:
        return Path(data_root).expanduser()
    env = os.environ.get("GASSIDY_DATA")
    return Path(env).expanduser() if env else Path("data")


def _is_bonn(path: Path) -> bool:
    """A BONN RGB-D Dynamic folder: named like one and without a calibration file of its
    own (own recordings carry intrinsics.json and get no marker-to-camera correction)."""
    from gassidy_core.data.tum import find_intrinsics_file

    return "bonn" in path.name.lower() and (not path.is_dir() or find_intrinsics_file(path) is None)


def sequence_folder(name: str | Path) -> str | None:
    """The official folder name of a TUM / BONN sequence given by short name (``tum/walk_xyz``),
    official folder name (``rgbd_bonn_crowd``) or both (``bonn/rgbd_bonn_crowd``); None for
    anything else (a path, a synthetic name), so callers can tell a downloadable name apart."""
    text = str(name).strip().rstrip("/")
    if text in SEQUENCES:
        return SEQUENCES[text]
    prefix, _, rest = text.rpartition("/")
    short = _FOLDERS.get(rest)
    if short is not None and (not prefix or short.startswith(prefix + "/")):
        return rest
    return None


def short_name(folder: str) -> str | None:
    """The preferred short name of an official folder (the first one listed), else None."""
    return _FOLDERS.get(folder)


def resolve(name_or_path: str | Path, data_root: str | Path | None = None) -> Path:
    """Folder of a short name, an official folder name under the data root, or a path.
    DatasetError (naming every path looked at, the layout, the download page and, for a
    registry sequence, the exact ``gassidy download`` command) if absent."""
    text = str(name_or_path)
    root = default_data_root(data_root)
    prefix = text.split("/", 1)[0]
    folder = sequence_folder(text)
    if text in SLICE_SEQUENCES:                # bonn/crowd_420
        sliced = SLICE_SEQUENCES[text]
        candidates = [root / sliced, root / prefix / sliced]
    elif folder is not None and "/" in text:     # tum/walk_xyz, bonn/rgbd_bonn_crowd
        candidates = [root / folder, root / prefix / folder] + ([] if text in SEQUENCES else [Path(text)])
    elif prefix in ("tum", "bonn") and not Path(text).exists():
        known = sorted(k for k in SEQUENCES if k.startswith(prefix + "/"))
        raise DatasetError(f"unknown dataset name {text!r}; known {prefix} names: {', '.join(known)}")
    else:
        p = Path(text).expanduser()
        candidates = [p] if (p.is_absolute() or p.exists() or len(p.parts) > 1) else [p, root / p]
    for c in candidates:
        if c.is_dir():
            return c
    bonn = _is_bonn(candidates[0]) or prefix == "bonn"
    kind = "BONN RGB-D Dynamic" if bonn else "TUM RGB-D"
    err = missing_folder_error(candidates[0], kind, BONN_DOWNLOAD_URL if bonn else TUM_DOWNLOAD_URL)
    if len(candidates) > 1:
        looked = ", ".join(str(c) for c in candidates)
        err = DatasetError(f"{err} (looked at: {looked}; data root from data_root, $GASSIDY_DATA or ./data)")
    if folder is not None:
        err = DatasetError(f"{err}. To fetch it, run: {download_command(text, root)} "
                           "(or add --download to gassidy run / gassidy-viewer)")
    raise err


def download_command(name: str, data_root: str | Path | None = None) -> str:
    """The exact shell command that downloads ``name`` into the data root (for messages;
    :mod:`gassidy_core.data.download` does the downloading and imports this module, so the
    command line is made here)."""
    root = default_data_root(data_root)
    return f"gassidy download {shlex.quote(str(name))} --data-root {shlex.quote(str(root))}"


def open_dataset(name_or_path: str | Path, data_root: str | Path | None = None, **options) -> Dataset:
    """Open a sequence by short name (``tum/walk_xyz``, ``bonn/balloon``), official folder
    name under the data root, or path. BONN loader for folders named ``*bonn*`` without an
    ``intrinsics.json``/``.yaml``, the TUM loader otherwise (calibration file if present,
    else freiburg1/2/3 by name).
    ``options`` go to the loader: start, stride, max_frames, width, height, depth_scale, ...
    """
    text = str(name_or_path)
    prefix = text.split("/", 1)[0]
    if prefix in _LOADERS:
        return _LOADERS[prefix](text, data_root, **options)
    folder = resolve(name_or_path, data_root)
    bonn = text in BONN_SEQUENCES or (text in SLICE_SEQUENCES and prefix == "bonn")
    cls = BonnDataset if (_is_bonn(folder.resolve()) or bonn) else TUMDataset
    allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "root"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise DatasetError(f"unknown dataset option(s) {', '.join(unknown)} for {folder}; "
                           f"allowed: {', '.join(sorted(allowed))}")
    return cls(folder, **options)


def known_names() -> list[str]:
    return sorted(SEQUENCES) + sorted(SLICE_SEQUENCES) + sorted(_LOADERS)


def _open_synthetic(name: str, data_root=None, **options) -> Dataset:  # imported on use: the scene code is heavy
    from gassidy_core.data.synthetic.dataset import open_synthetic
    return open_synthetic(name, data_root, **options)


register_loader("synthetic", _open_synthetic)  # synthetic/<variant>, built in (no download)
