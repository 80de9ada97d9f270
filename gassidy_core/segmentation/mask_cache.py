"""The mask cache of the default segmenter: a model's masks of a sequence, made once
ahead of SLAM and read back like any mask folder (mask_folder.py).

Where. The sequence's own ``masks/`` when its folder can be written (and holds no masks
of the user's), else ``<cache>/masks/<folder name>-<hash of its absolute path>/`` (see
models.py for ``<cache>``): downloaded datasets are often on read-only storage.

Validity. ``cache.json`` beside the masks records the model (absolute path, size,
modification time), the segmenter options and the rgb stems segmented. For a model whose
persistent ids come from the frame-to-frame association (association.py), the options
hold its version and parameters under ``"association"`` (auto.py), so a cache made by an
earlier association (a record without that entry, or with another one) no longer
matches. A cache is reused when model and options match and its stems cover the frames a
run needs; otherwise it is made again. It is written into a temporary folder next to the
target, ``cache.json`` last, and renamed into place, so an interrupted pass never looks
complete.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import stat
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from gassidy_core.segmentation.base import Segmenter
from gassidy_core.segmentation.models import cache_root
from gassidy_core.segmentation.precompute import RgbItem, SegmentStats, segment_images

log = logging.getLogger("gassidy.segmentation")

__all__ = ["RECORD_FILE", "model_identity", "read_record", "cache_covers", "user_cache_dir",
           "folder_writable", "write_target", "build_cache"]

RECORD_FILE = "cache.json"
GENERATOR = "gassidy mask cache"
#: progress(frames done, frames in all) during a pass.
Progress = Callable[[int, int], None]


def model_identity(path: str | os.PathLike) -> dict[str, Any]:
    """What names a model file's content without reading it: absolute path, size, mtime."""
    p = Path(path).expanduser().resolve()
    st = p.stat()
    return {"path": str(p), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def read_record(folder: Path) -> dict[str, Any] | None:
    """The folder's ``cache.json`` when it is one of ours and complete, else None (a
    user's mask folder has none)."""
    try:
        rec = json.loads((Path(folder) / RECORD_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("generator") != GENERATOR or not isinstance(rec.get("frames"), list):
        return None
    return rec


def cache_covers(folder: Path, stems: Sequence[str], model: dict[str, Any] | None = None,
                 options: dict[str, Any] | None = None) -> bool:
    """True when ``folder`` is a complete cache holding every one of ``stems``, made by
    ``model`` with ``options`` (either None: any)."""
    rec = read_record(folder)
    if rec is None:
        return False
    if model is not None and rec.get("model") != model:
        return False
    if options is not None and rec.get("options") != options:
        return False
    return set(stems) <= set(rec["frames"])


def user_cache_dir(sequence_root: Path) -> Path:
    """``<cache>/masks/<folder name>-<10 hex digits of its resolved path>``: one per
    sequence folder, however many folders share a name or however it is reached."""
    root = Path(sequence_root).expanduser().resolve()
    digest = hashlib.sha1(str(root).encode("utf-8")).hexdigest()[:10]
    return cache_root() / "masks" / f"{root.name}-{digest}"


def folder_writable(folder: Path) -> bool:
    """Whether ``folder`` may be written: the OS allows it and its mode grants write to
    someone (a root process may write anywhere, but a folder made read-only on purpose
    is left alone)."""
    try:
        mode = Path(folder).stat().st_mode
    except OSError:
        return False
    return os.access(folder, os.W_OK | os.X_OK) and bool(mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def write_target(sequence_root: Path, masks_dir: str = "masks") -> Path:
    """Where a new pass goes: the sequence's masks/ (absent, or one of our caches) when
    the folder is writable, else the user cache."""
    own = Path(sequence_root) / masks_dir
    if folder_writable(Path(sequence_root)) and (not own.exists() or read_record(own) is not None):
        return own
    return user_cache_dir(sequence_root)


def build_cache(target: Path, segmenter: Segmenter, items: Sequence[RgbItem], model: dict[str, Any],
                options: dict[str, Any], *, progress: Progress | None = None, progress_bar: bool = True,
                label: str = "segmenting") -> SegmentStats:
    """Segment ``items`` into ``target`` (replacing a cache there) and record them. The
    segmenter is not closed. Raises what the pass raises; ``target`` is then unchanged."""
    from tqdm import tqdm

    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_folder(target, "partial")
    try:
        with tqdm(total=len(items), desc=label, unit="frame", disable=not progress_bar, dynamic_ncols=True) as bar:
            def on_frame(done: int, total: int, _instances: int) -> None:
                bar.update(1)
                if progress is not None:
                    progress(done, total)

            stats = segment_images(segmenter, items, tmp, on_frame=on_frame, skip_unreadable=True)
        record = {"generator": GENERATOR, "model": model, "options": options,
                  "frames": [Path(p).stem for _, p in items], "n_frames": len(items),
                  "images": str(Path(items[0][1]).parent.absolute()) if items else "",
                  "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        (tmp / RECORD_FILE).write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
        _swap_in(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return stats


def _new_folder(target: Path, what: str) -> Path:
    """A hidden, unique folder beside ``target`` (on its file system, so renames are
    atomic), created with the user's umask like any folder they make."""
    folder = target.parent / f".{target.name}-{what}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    folder.mkdir()
    return folder


def _swap_in(tmp: Path, target: Path) -> None:
    """Put the finished ``tmp`` at ``target``; an old cache there is moved aside first and
    removed after, so a reader finds the old cache, the new one or none, never a part."""
    old = None
    if target.exists():
        old = _new_folder(target, "old")
        os.replace(target, old / target.name)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
