"""`gassidy segment`: run a segmenter over a sequence once and write its mask folder
(masks/<rgb stem>.png + masks/instances.json), which later runs read with --masks."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.data.frame import Frame
from gassidy_core.errors import DatasetError, GassidyError, SegmentationError

_LAYOUT = (
    "expected DIR/rgb.txt (TUM: '<timestamp> <relative image path>' per line, '#' comments) "
    "or a folder DIR/rgb/ of PNG images"
)


def list_rgb_images(root: Path) -> list[tuple[float | None, Path]]:
    """(timestamp or None, path) of the sequence's rgb images, in order."""
    if not root.is_dir():
        raise DatasetError(f"sequence folder {root} does not exist; {_LAYOUT}")
    index = root / "rgb.txt"
    items: list[tuple[float | None, Path]] = []
    if index.is_file():
        for lineno, line in enumerate(index.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) < 2:
                raise DatasetError(f"{index}:{lineno}: expected '<timestamp> <image path>', got {line!r}")
            try:
                ts = float(parts[0])
            except ValueError:
                raise DatasetError(f"{index}:{lineno}: timestamp {parts[0]!r} is not a number") from None
            items.append((ts, root / parts[1]))
        if not items:
            raise DatasetError(f"{index} lists no images; {_LAYOUT}")
        return items
    folder = root / "rgb"
    pngs = sorted(folder.glob("*.png")) if folder.is_dir() else []
    if not pngs:
        raise DatasetError(f"{root}: no rgb.txt and no PNG images in {folder}; {_LAYOUT}")
    for p in pngs:
        try:
            ts: float | None = float(p.stem)
        except ValueError:
            ts = None
        items.append((ts, p))
    return items


def _load_frame(index: int, ts: float | None, path: Path) -> Frame:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{path}: cannot read the rgb image (missing, empty or corrupt)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    # Segmenters use only rgb and the file stem; the camera here is a placeholder.
    intr = Intrinsics(fx=float(max(w, h)), fy=float(max(w, h)), cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
    return Frame(
        index=index,
        timestamp=float(ts if ts is not None else index),
        rgb=rgb,
        depth_m=np.zeros((h, w), dtype=np.float32),
        intrinsics=intr,
        rgb_path=path,
    )


def _prepare_out(out: Path, overwrite: bool) -> None:
    from gassidy_core.segmentation.mask_folder import INSTANCES_FILE

    if not out.exists():
        return
    if not out.is_dir():
        raise SegmentationError(f"output {out} exists and is not a folder")
    old = sorted(out.glob("*.png")) + ([out / INSTANCES_FILE] if (out / INSTANCES_FILE).exists() else [])
    if not old:
        return
    if not overwrite:
        raise SegmentationError(
            f"output folder {out} already holds {len(old)} mask file(s); pass --overwrite to "
            "replace them or choose another --out"
        )
    for p in old:
        p.unlink()


def run(args: argparse.Namespace) -> int:
    from gassidy_core.segmentation.factory import make_segmenter
    from gassidy_core.segmentation.mask_folder import MaskFolderWriter

    try:
        root = Path(args.path)
        items = list_rgb_images(root)
        if args.limit:
            items = items[: args.limit]
        out = Path(args.out) if args.out else root / "masks"
        segmenter = make_segmenter(
            args.seg_model, None, classes=args.classes, conf=args.conf, iou=args.iou,
            threads=args.threads, max_age=args.max_age,
        )
        _prepare_out(out, args.overwrite)
        times: list[float] = []
        n_inst = 0
        step = max(1, len(items) // 10)
        print(f"segment: {len(items)} frames from {root} with {args.seg_model} -> {out}", flush=True)
        try:
            with MaskFolderWriter(out) as writer:
                for i, (ts, path) in enumerate(items):
                    frame = _load_frame(i, ts, path)
                    t0 = time.perf_counter()
                    instances = segmenter.segment(frame)
                    times.append(time.perf_counter() - t0)
                    n_inst += len(instances)
                    writer.write(frame.stem, instances, shape=frame.rgb.shape[:2])
                    if (i + 1) % step == 0 or i + 1 == len(items):
                        print(f"  {i + 1}/{len(items)} frames, {n_inst} instances", flush=True)
        finally:
            segmenter.close()
        ms = np.array(times) * 1000.0
        n_obj = len(writer.classes)
        print(
            f"wrote {len(items)} masks and {out / 'instances.json'} ({n_obj} objects: "
            f"{_summary(writer.classes)}); per-frame segmentation time: median {np.median(ms):.1f} ms, "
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
                   help="*.tflite (LiteRT: pip install ai-edge-litert) or *.pt/*.onnx (ultralytics); never downloaded")
    p.add_argument("--out", metavar="DIR", default=None, help="mask folder to write (default: DIR/masks)")
    p.add_argument("--classes", metavar="NAMES", default=None, help="comma-separated class names to keep, e.g. person,chair (default: all)")
    p.add_argument("--conf", type=float, default=0.25, help="detection confidence threshold (default 0.25)")
    p.add_argument("--iou", type=float, default=0.45, help="NMS IoU threshold (default 0.45)")
    p.add_argument("--threads", type=int, default=2, help="LiteRT interpreter threads (default 2)")
    p.add_argument("--max-age", type=int, default=30, help="frames an unseen object stays matchable (default 30)")
    p.add_argument("--limit", type=int, default=0, help="process only the first N frames (default all)")
    p.add_argument("--overwrite", action="store_true", help="replace the mask files already in --out")
    p.set_defaults(func=run)
    return p
