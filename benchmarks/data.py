"""Data-side speed: synthetic frame generation per variant, and per-frame instance
segmentation with the real int8 YOLOv8n-seg (LiteRT) on the real TUM frames.

    python benchmarks/data.py [--json FILE] [--frames N]

Synthesis runs in this process (numpy; pin it to one core with `taskset -c 0` to get the
one-core figure). Segmentation needs `pip install ai-edge-litert` and ../shared/models;
it is skipped with a line saying why when either is absent.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MODEL = SHARED / "models" / "yolov8n_320_quant_pc_ii_seg_coco-st.tflite"
FRAMES = SHARED / "data" / "tum_fr3_walking_xyz" / "frames"


def bench_synth(frames: int, width: int, height: int) -> list[dict]:
    from gassidy_core.data.synthetic import VARIANTS, SyntheticGenerator

    out = []
    for variant in VARIANTS:
        gen = SyntheticGenerator(variant, n_frames=frames + 1, width=width, height=height, seed=0)
        gen.render_frame(0)  # warm-up: textures and scene set-up
        t0 = time.perf_counter()
        for k in range(1, frames + 1):
            gen.render_frame(k)
        fps = frames / (time.perf_counter() - t0)
        out.append({"kind": "synth", "variant": variant, "width": width, "height": height, "fps": round(fps, 2)})
        print(f"synth {variant:<10} {width}x{height}: {fps:5.2f} frames/s", flush=True)
    return out


def bench_segment(repeats: int) -> list[dict]:
    try:
        import ai_edge_litert  # noqa: F401
    except ImportError:
        print("segment: skipped (ai-edge-litert is not installed: pip install ai-edge-litert)")
        return []
    if not MODEL.exists():
        print(f"segment: skipped ({MODEL} not found)")
        return []
    import cv2

    from gassidy_core.camera import Intrinsics
    from gassidy_core.data.frame import Frame
    from gassidy_core.segmentation.litert_yolo import LiteRTYoloSegmenter
    import numpy as np

    seg = LiteRTYoloSegmenter(MODEL, threads=2)
    out = []
    for path in sorted((FRAMES / "rgb").glob("*.png")):
        rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        frame = Frame(0, float(path.stem), rgb, np.zeros((h, w), np.float32),
                      Intrinsics(535.4, 539.2, 320.1, 247.6, w, h), rgb_path=path)
        seg.segment(frame)  # warm-up
        wall, cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            instances = seg.segment(frame)
            wall.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
        people = sum(1 for i in instances if i.class_name == "person")
        rec = {"kind": "segment", "frame": path.stem, "width": w, "height": h, "wall_ms": round(statistics.median(wall), 1),
               "cpu_ms": round(statistics.median(cpu), 1), "instances": len(instances), "persons": people}
        out.append(rec)
        print(f"segment {path.stem}: {rec['wall_ms']:.1f} ms wall, {rec['cpu_ms']:.1f} ms CPU (median of {repeats}), "
              f"{len(instances)} instances, {people} persons", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=10, help="synthetic frames per variant (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=10, help="segmentation runs per frame (default: %(default)s)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    records = bench_synth(args.frames, 640, 480) + bench_synth(args.frames, 320, 240) + bench_segment(args.repeats)
    if args.json:
        args.json.write_text(json.dumps(records, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
