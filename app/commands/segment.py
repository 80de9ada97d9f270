"""`gassidy segment`: run a segmenter over a sequence once and write its mask folder
(masks/<rgb stem>.png + masks/instances.json), which later runs of that sequence use
by themselves (or read with --masks). ``--seg-model auto`` takes the model the default
segmenter would find (gassidy_core/segmentation/models.py)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from gassidy_core.errors import GassidyError, SegmentationError
# The image listing and the frame loop live in the core: the default segmenter's
# ahead-of-SLAM pass runs the same loop (gassidy_core/segmentation/mask_cache.py).
from gassidy_core.segmentation.precompute import RGB_LAYOUT as _LAYOUT
from gassidy_core.segmentation.precompute import list_rgb_images, segment_images

__all__ = ["list_rgb_images", "register", "run"]


def _prepare_out(out: Path, overwrite: bool) -> None:
    from gassidy_core.segmentation.mask_cache import RECORD_FILE
    from gassidy_core.segmentation.mask_folder import INSTANCES_FILE

    if not out.exists():
        return
    if not out.is_dir():
        raise SegmentationError(f"output {out} exists and is not a folder")
    # A default-segmenter cache's record goes too: the folder is then the user's masks.
    old = sorted(out.glob("*.png")) + [out / n for n in (INSTANCES_FILE, RECORD_FILE) if (out / n).exists()]
    if not old:
        return
    if not overwrite:
        raise SegmentationError(
            f"output folder {out} already holds {len(old)} mask file(s); pass --overwrite to "
            "replace them or choose another --out"
        )
    for p in old:
        p.unlink()


def _model_path(seg_model: str, sequence_root: Path) -> str:
    """``auto``: the model the default segmenter would use (GassidyError naming the places
    looked at when there is none); anything else as given."""
    from gassidy_core.segmentation.auto import AUTO, resolve_auto_model

    if seg_model.strip().lower() != AUTO:
        return seg_model
    path, why = resolve_auto_model(sequence_root)
    if path is None:
        raise SegmentationError(why)
    return str(path)


def _default_out(root: Path) -> Path:
    """DIR/masks, or the sequence's folder in the user cache when DIR is read-only (where
    ``--seg-model auto`` runs look for it too)."""
    from gassidy_core.segmentation.auto import MASKS_DIR
    from gassidy_core.segmentation.mask_cache import folder_writable, user_cache_dir

    if folder_writable(root):
        return root / MASKS_DIR
    out = user_cache_dir(root)
    print(f"segment: {root} is read-only; writing the masks to {out} (runs find them there)", flush=True)
    return out


def run(args: argparse.Namespace) -> int:
    from gassidy_core.segmentation.factory import make_segmenter

    try:
        root = Path(args.path)
        items = list_rgb_images(root)
        if args.limit:
            items = items[: args.limit]
        out = Path(args.out) if args.out else _default_out(root)
        model = _model_path(args.seg_model, root)
        segmenter = make_segmenter(
            model, None, classes=args.classes, conf=args.conf, iou=args.iou,
            threads=args.threads, max_age=args.max_age,
        )
        _prepare_out(out, args.overwrite)
        step = max(1, len(items) // 10)
        print(f"segment: {len(items)} frames from {root} with {model} -> {out}", flush=True)

        def report(done: int, total: int, n_inst: int) -> None:
            if done % step == 0 or done == total:
                print(f"  {done}/{total} frames, {n_inst} instances", flush=True)

        try:
            stats = segment_images(segmenter, items, out, on_frame=report)
        finally:
            segmenter.close()
        ms = np.array(stats.seconds) * 1000.0
        print(
            f"wrote {len(items)} masks and {out / 'instances.json'} ({len(stats.classes)} objects: "
            f"{_summary(stats.classes)}); per-frame segmentation time: median {np.median(ms):.1f} ms, "
            f"mean {ms.mean():.1f} ms"
        )
        return 0
    except GassidyError as exc:
        print(f"gassidy segment: error: {exc}", file=sys.stderr)
        return 2


def _summary(classes: dict[int, str]) -> str:
    counts: dict[str, int] = {}
    for name in classes.values():
        counts[name] = counts.get(name, 0) + 1
    return ", ".join(f"{n} {c}" for c, n in sorted(counts.items())) or "none"


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "segment",
        help="run an instance segmenter over a sequence and write its mask folder",
        description=(
            "Run an instance segmenter over a sequence once and write DIR/masks/<rgb stem>.png "
            "(16-bit, pixel = persistent instance id, 0 = none) and DIR/masks/instances.json "
            "(id -> class name). " + _LAYOUT + "."
        ),
    )
    p.add_argument("--path", required=True, metavar="DIR", help="sequence folder (rgb.txt or rgb/*.png)")
    p.add_argument("--seg-model", required=True, metavar="FILE",
                   help="*.tflite (LiteRT: pip install ai-edge-litert) or *.pt/*.onnx (ultralytics), or auto: "
                        "the model the default segmenter finds ($GASSIDY_MODELS, ~/.cache/gassidy/models/, "
                        "models/ beside the data, ultralytics' weights)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="mask folder to write (default: DIR/masks, or ~/.cache/gassidy/masks/<name>-<hash>/ "
                        "when DIR is read-only; runs look in both)")
    p.add_argument("--classes", metavar="NAMES", default=None, help="comma-separated class names to keep, e.g. person,chair (default: all)")
    p.add_argument("--conf", type=float, default=0.25, help="detection confidence threshold (default 0.25)")
    p.add_argument("--iou", type=float, default=0.45, help="NMS IoU threshold (default 0.45)")
    p.add_argument("--threads", type=int, default=2, help="LiteRT interpreter threads (default 2)")
    p.add_argument("--max-age", type=int, default=None,
                   help="frames an unseen object keeps its id (*.tflite models; default 30, about 1 s at 30 Hz)")
    p.add_argument("--limit", type=int, default=0, help="process only the first N frames (default all)")
    p.add_argument("--overwrite", action="store_true", help="replace the mask files already in --out")
    p.set_defaults(func=run)
    return p
