"""Run Gassidy on the built-in synthetic scene from Python, and read the result.

What it shows: the three calls behind ``gassidy run`` (a config, a dataset with its
objects, ``run_sequence``), a small event consumer that notes which objects were kept
out of tracking and mapping, and where the run wrote its files.

    python examples/00_run_a_sequence.py                 # 30 frames at 160x120: about a minute on 2 cores
    python examples/00_run_a_sequence.py --variant moved_box --frames 60 --out runs/moved_box
    python examples/00_run_a_sequence.py --frames 8 --width 64 --height 48 --fast   # seconds; a rough trajectory

The same run from the shell:

    gassidy run --dataset synthetic/walking --frames 30 --set data.width=160 --set data.height=120 \\
        --set tracking.resolution_scale=1.0 --set keyframes.max_gap=5 --out runs/example_00
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from gassidy_core.config import load_config
from gassidy_core.slam.events import EventBus, FrameProcessed
from gassidy_core.slam.pipeline import dataset_from_config, default_segmenter, run_sequence

#: The arguments tests/test_examples.py runs this example with.
TEST_ARGS = ["--frames", "8", "--width", "64", "--height", "48", "--fast"]

#: --fast: a handful of tracking and mapping iterations per frame (the test suite's
#: settings): seconds instead of a minute, with a much rougher trajectory.
FAST_SETS = ["tracking.coarse_iters=5", "tracking.fine_max_iters=5", "mapping.init_iters=10", "mapping.iters=5"]


class ExclusionLog:
    """An event consumer: for every object, the frames in which it was excluded.

    The SLAM core publishes one FrameProcessed per frame on the bus (and KeyframeAdded,
    RunFinished, ...); a subscriber is called in the SLAM thread, so it must be quick."""

    def __init__(self) -> None:
        self.classes: dict[int, str] = {}
        self.seen: dict[int, int] = {}
        self.excluded: dict[int, list[int]] = {}

    def __call__(self, event) -> None:
        if not isinstance(event, FrameProcessed):
            return
        for obj in event.objects:
            self.classes[obj.id] = obj.class_name
            self.seen[obj.id] = self.seen.get(obj.id, 0) + 1
            if obj.excluded:
                self.excluded.setdefault(obj.id, []).append(event.frame)


def main() -> int:
    p = argparse.ArgumentParser(description="Run Gassidy on a built-in synthetic scene through the Python API.")
    p.add_argument("--variant", default="walking", help="walking, moved_box, static or crowd (default walking)")
    p.add_argument("--frames", type=int, default=30, help="frames to process (default 30)")
    p.add_argument("--width", type=int, default=160, help="processing width in pixels (default 160)")
    p.add_argument("--height", type=int, default=120, help="processing height in pixels (default 120)")
    p.add_argument("--fast", action="store_true", help="few iterations per frame: quick, less accurate")
    p.add_argument("--out", default=None, help="output folder (default: a new temporary folder)")
    args = p.parse_args()

    # 1. The config: configs/synthetic.yaml plus overrides, written as for `--set`. An
    #    unknown key or a value out of range raises ConfigError naming the key.
    overrides = [f"data.max_frames={args.frames}", f"data.width={args.width}", f"data.height={args.height}",
                 "tracking.resolution_scale=1.0", "keyframes.max_gap=5"]
    if args.fast:
        overrides += FAST_SETS
    cfg = load_config("synthetic", overrides)

    # 2. The dataset, opened with the config's data section (frames, size), and where its
    #    objects come from: for a synthetic scene, the ground-truth instance masks.
    dataset = dataset_from_config(f"synthetic/{args.variant}", cfg)
    segmenter = default_segmenter(dataset)

    # 3. The run, as `gassidy run` does it: the output folder is written frame by frame.
    #    Our consumer listens on the same event bus as the output writer.
    log = ExclusionLog()
    bus = EventBus()
    bus.subscribe(log)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gassidy_example_00_"))
    summary = run_sequence(dataset, segmenter, cfg, out, bus=bus, progress=False)

    # The result. summary.metrics is the "metrics" object of out/metrics.json.
    traj = summary.metrics["trajectory"]
    print(f"processed {summary.n_frames} frames of {dataset.name} at {args.width}x{args.height}")
    if traj.get("ate_rmse_cm") is not None:
        print(f"ATE RMSE {traj['ate_rmse_cm']:.2f} cm (after SE(3) alignment, {traj['pairs']} poses)")
    else:
        print(f"ATE: not available ({traj.get('note')})")
    print("objects:")
    for oid in sorted(log.classes):
        frames = log.excluded.get(oid, [])
        what = (f"excluded in {len(frames)} of {log.seen[oid]} frames (first at frame {frames[0]})"
                if frames else f"used in all {log.seen[oid]} frames")
        print(f"  {oid} {log.classes[oid]}: {what}")
    if not log.classes:
        print("  none")
    print(f"outputs in {out}:")
    for f in sorted(out.iterdir()):
        print(f"  {f.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
