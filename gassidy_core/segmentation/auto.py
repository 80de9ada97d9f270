"""The default segmenter: what a user expects when a sequence comes without masks.

``--seg-model auto`` (the default), in order: the synthetic scene's ground truth; the
sequence folder's own ``masks/`` (a user's, or one this module made); a model found where
models.py looks, run once ahead of SLAM into the mask cache (mask_cache.py, with a
progress bar) and read back from there; a cache made earlier by a model that is gone; no
objects, with a :class:`SegmentationChoice` whose ``warning`` says so, where it looked
and the command that fixes it. ``--seg-model none`` runs with no objects on purpose.
``--masks DIR`` / ``--seg-model FILE`` are used as given (a model then runs live, frame by
frame, as before).

The choice is returned as data so that each front end presents it: the terminal prints
it, the viewer shows the warning as a banner (the core never prints).
"""
from __future__ import annotations

import logging
import shlex
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gassidy_core.errors import GassidyError
from gassidy_core.segmentation.base import Segmenter
from gassidy_core.segmentation.factory import association_options, make_segmenter, parse_classes
from gassidy_core.segmentation.mask_cache import (
    build_cache,
    cache_covers,
    model_identity,
    read_record,
    user_cache_dir,
    write_target,
)
from gassidy_core.segmentation.models import (
    MODEL_HELP,
    MODELS_ENV,
    ModelSearch,
    fetch_ultralytics_default,
    find_models,
    models_dir,
)
from gassidy_core.segmentation.precompute import RgbItem, list_rgb_images

log = logging.getLogger("gassidy.segmentation")

__all__ = ["AUTO", "NONE_NAMES", "MASKS_DIR", "SegmentationChoice", "choose_segmenter", "frames_to_segment",
           "sequence_mask_dirs", "resolve_auto_model"]

AUTO = "auto"
NONE_NAMES = ("none", "off")
MASKS_DIR = "masks"
#: Options that change the masks a model writes (recorded with a cache); threads and
#: device only change the speed. A model whose ids come from the frame-to-frame
#: association also records the association's version and parameters ("association",
#: see factory.association_options): a cache made by another association is made again.
_MASK_OPTIONS = ("classes", "conf", "iou", "assoc_iou", "max_age", "tracker")


@dataclass(frozen=True)
class SegmentationChoice:
    """Where a run's objects come from, as plain data for the terminal and the viewer.

    ``kind``: "model" (``--seg-model FILE``, live), "mask_folder" (``--masks`` or the
    sequence's masks/), "ground_truth", "cache" (auto: a model's masks made ahead of
    SLAM), "off" (no objects on purpose: ``--seg-model none``, or a run that uses none),
    "none" (no objects because nothing could be had). ``detail``: one line, what and
    where. ``warning``: set when objects are missing though nobody declined them: what
    happened, where it looked, how to fix it. ``fix``: the command that fixes it."""

    kind: str
    detail: str
    warning: str = ""
    fix: str = ""

    @property
    def has_objects(self) -> bool:
        return self.kind not in ("off", "none")


def sequence_mask_dirs(root: Path) -> list[Path]:
    """Where a sequence's masks may be: its own masks/, then its folder in the user cache
    (where ``gassidy segment`` and the default segmenter write when the sequence folder is
    read-only)."""
    return [Path(root) / MASKS_DIR, user_cache_dir(root)]


def frames_to_segment(dataset: Any) -> list[RgbItem]:
    """(timestamp, raw rgb path) of the frames the run will read, in order: the dataset's
    selection (start / stride / max_frames) when it lists its records, else every image
    of its folder."""
    records = getattr(dataset, "records", None)
    if records is not None:
        return [(records[i].t_rgb, Path(records[i].rgb_path)) for i in dataset.raw_indices]
    return list_rgb_images(Path(dataset.root))


def _mask_options(options: dict[str, Any]) -> dict[str, Any]:
    out = {k: options[k] for k in _MASK_OPTIONS if k in options and options[k] is not None}
    if "classes" in out:
        out["classes"] = parse_classes(out["classes"])
    return out


def _record_options(model: Path, mask_opts: dict[str, Any], options: dict[str, Any]) -> dict[str, Any]:
    """The options a cache of ``model``'s masks records and is checked against."""
    assoc = association_options(str(model), **options)
    return mask_opts if assoc is None else {**mask_opts, "association": assoc}


def choose_segmenter(dataset: Any, masks: str | Path | None = None, seg_model: str | None = None, *,
                     wanted: bool = True, progress: Callable[[int, int], None] | None = None,
                     progress_bar: bool = True, **options) -> tuple[Segmenter | None, SegmentationChoice]:
    """(segmenter or None, why) for a dataset (module docstring). ``seg_model`` None is
    ``auto``. ``wanted`` False (a run that never uses objects, e.g. the baseline without
    labels) makes auto use what exists but run no pass. ``progress(done, total)`` follows
    a pass, ``progress_bar`` shows tqdm in the terminal. ``options``: make_segmenter's
    (classes, conf, iou, threads, ...). Masks are resized to the frame when the dataset
    is processed at another resolution than its images."""
    k, src = dataset.intrinsics, dataset.source_intrinsics
    resize = (k.width, k.height) != (src.width, src.height)
    model = str(seg_model).strip() if seg_model else AUTO
    if masks:  # with a model named too, the factory refuses the pair
        given = None if model.lower() == AUTO else model
        return (make_segmenter(given, str(masks), resize_masks=resize, **options),
                SegmentationChoice("mask_folder", f"masks from {masks}"))
    if model.lower() in NONE_NAMES:
        return None, SegmentationChoice("off", "none (--seg-model none)")
    if model.lower() != AUTO:
        seg = make_segmenter(model, None, resize_masks=resize, **options)
        kind = "ground_truth" if model.lower() in ("ground_truth", "gt") else "model"
        return seg, SegmentationChoice(kind, f"segmented frame by frame by {model}")
    if getattr(dataset, "has_masks", False):
        return make_segmenter("ground_truth", None, **options), SegmentationChoice(
            "ground_truth", "the synthetic scene's ground-truth masks")
    root = getattr(dataset, "root", None)
    if root is None:
        return None, SegmentationChoice("none", f"none ({dataset.name} has no folder to find masks in)")
    root = Path(root)
    for own in sequence_mask_dirs(root):                 # the user's masks (no cache record)
        if own.is_dir() and read_record(own) is None:
            return (make_segmenter(None, str(own), resize_masks=resize, **options),
                    SegmentationChoice("mask_folder", f"masks from {own}"))
    return _auto(dataset, root, resize, wanted, progress, progress_bar, options)


def _auto(dataset, root: Path, resize: bool, wanted: bool, progress, progress_bar: bool,
          options: dict[str, Any]) -> tuple[Segmenter | None, SegmentationChoice]:
    from gassidy_core.segmentation.mask_folder import MaskFolderSegmenter

    items = frames_to_segment(dataset)
    stems = [p.stem for _, p in items]
    caches = sequence_mask_dirs(root)
    mask_opts = _mask_options(options)
    search = find_models(root)

    def reader(folder: Path, detail: str):
        return MaskFolderSegmenter(folder, resize_to_frame=resize), SegmentationChoice("cache", detail)

    def earlier() -> Path | None:
        return next((c for c in caches if cache_covers(c, stems)), None)

    def earlier_detail(c: Path) -> str:
        made_by = (read_record(c) or {}).get("model", {}).get("path", "an earlier model")
        return f"masks made earlier by {made_by} from {c} (that model is not among those found now)"

    for path in search.candidates:                       # 1. masks a model found now made already
        ident = model_identity(path)
        opts = _record_options(path, mask_opts, options)
        hit = next((c for c in caches if cache_covers(c, stems, ident, opts)), None)
        if hit is not None:
            return reader(hit, f"masks of {path.name} from {hit}")
    if not wanted:                                       # what exists is used, no pass is run
        hit = earlier()
        if hit is not None:
            return reader(hit, earlier_detail(hit))
        return None, SegmentationChoice("off", "none (this run does not use them: no segmentation pass)")
    reasons = list(search.skipped)
    for path in search.candidates:                       # 2. make them now
        made = _make_cache(dataset, root, path, items, mask_opts, options, reasons, progress, progress_bar)
        if made is not None:
            return reader(made[0], made[1])
    hit = earlier()                                      # 3. masks of a model that is gone
    if hit is not None:
        return reader(hit, earlier_detail(hit))
    fetched, why = fetch_ultralytics_default()           # 4. ultralytics' own, fetched
    if fetched is not None:
        made = _make_cache(dataset, root, fetched, items, mask_opts, options, reasons, progress, progress_bar)
        if made is not None:
            return reader(made[0], made[1])
    elif why and "not installed" not in why:
        reasons.append(why)
    return None, _no_model(dataset.name, root, search, reasons)


def _make_cache(dataset, root: Path, path: Path, items: list[RgbItem], mask_opts: dict[str, Any],
                options: dict[str, Any], reasons: list[str], progress, progress_bar: bool) -> tuple[Path, str] | None:
    """Run the model at ``path`` over ``items`` into the cache; (folder, detail), or None
    with the reason appended when the model cannot be loaded or run."""
    try:
        seg = make_segmenter(str(path), None, **options)   # raw images: no resize
    except Exception as exc:  # noqa: BLE001 - a corrupt or foreign file: try the next model
        reasons.append(f"{path} could not be loaded ({exc})")
        return None
    target = write_target(root, MASKS_DIR)
    where = "" if target == root / MASKS_DIR else f" (the sequence folder {root} is read-only)"
    log.info("segmenting %d frames of %s with %s into %s%s", len(items), dataset.name, path, target, where)
    try:
        build_cache(target, seg, items, model_identity(path), _record_options(path, mask_opts, options),
                    progress=progress, progress_bar=progress_bar, label=f"segmenting {dataset.name}")
    except GassidyError as exc:
        reasons.append(f"{path} failed on {dataset.name} ({exc})")
        return None
    except OSError as exc:
        reasons.append(f"the masks of {path.name} could not be written to {target} ({exc})")
        return None
    except Exception as exc:  # noqa: BLE001 - a model backend's own failure: try the next model
        reasons.append(f"{path} failed on {dataset.name} ({type(exc).__name__}: {exc})")
        return None
    finally:
        seg.close()
    return target, f"masks of {path.name}, made ahead of SLAM into {target}{where}"


def _no_model(name: str, root: Path, search: ModelSearch, reasons: list[str]) -> SegmentationChoice:
    fix = f"gassidy segment --path {shlex.quote(str(root))} --seg-model FILE"
    looked = "; ".join(search.looked + reasons)
    warning = (
        f"No object masks for {name}: it has no masks/ folder and no segmentation model could be used "
        f"(looked at: {looked}). Every frame is processed with no objects, so whatever moves stays in the map. "
        f"Fix: segment it once with `{fix}`, or put a model in {models_dir()}/ (or set ${MODELS_ENV} to a "
        f"model file or folder), or pass --seg-model FILE. A model is {MODEL_HELP}.")
    return SegmentationChoice("none", f"none: no masks and no usable segmentation model for {name}", warning, fix)


def resolve_auto_model(sequence_root: Path | None = None) -> tuple[Path | None, str]:
    """The model ``--seg-model auto`` would use for the sequence folder ``sequence_root``,
    for commands that run one directly (``gassidy segment``): (path, "") or (None, a
    message naming where it looked)."""
    search = find_models(sequence_root)
    if search.candidates:
        return search.candidates[0], ""
    fetched, why = fetch_ultralytics_default()
    if fetched is not None:
        return fetched, ""
    looked = "; ".join(search.looked + search.skipped + ([why] if why and "not installed" not in why else []))
    return None, (f"--seg-model auto found no segmentation model (looked at: {looked}); put one in "
                  f"{models_dir()}/, set ${MODELS_ENV}, or pass --seg-model FILE. A model is {MODEL_HELP}")

