"""Gassidy vs the static baseline on a synthetic sequence: ATE, exclusion precision /
recall against the ground-truth moving ids, fps and time per stage.

    python benchmarks/slam.py --variant walking --frames 60 --width 320 --height 240
    python benchmarks/slam.py --variant walking --frames 60 --input 640x480 --width 320 --height 240
    python benchmarks/slam.py --variant walking --frames 60 --width 160 --height 120 \\
        --set tracking.resolution_scale=1.0 --set keyframes.max_gap=5 --json out.json

Both modes run the same `SlamSystem` on the same frames (ground-truth masks), with the
synthetic config plus `--set` overrides; ATE over all frames after SE(3) Umeyama
alignment (gassidy_core.eval). ``--input WxH`` renders the scene at that sensor size and
resizes each frame to the processing size (``--width/--height``), as a TUM run at a
reduced resolution does; without it the scene is rendered at the processing size.
Frames are generated once, before timing.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def run_mode(frames, instances_classes: dict, labels: dict, overrides: list[str], baseline: bool) -> dict:
    from gassidy_core.config import load_config
    from gassidy_core.eval.decisions import score_sequence
    from gassidy_core.eval.trajectory import Trajectory, compute_ate
    from gassidy_core.slam.system import SlamSystem

    cfg = load_config("synthetic", list(overrides) + (["slam.dynamic=false"] if baseline else []))
    gt = Trajectory(np.array([f.timestamp for f in frames]), np.stack([f.gt_pose_c2w for f in frames]), "gt")
    system = SlamSystem(cfg, frames[0].intrinsics, gt_trajectory=gt)
    stages: dict[str, list[float]] = {}
    excluded: dict[str, set[int]] = {}
    t0 = time.perf_counter()
    for f in frames:
        ev = system.process(f, f.extras["instances"])
        for k, v in ev.timing_ms.items():
            stages.setdefault(k, []).append(v)
        excluded[f.stem] = {o.id for o in ev.objects if o.excluded}
    system.finish()   # the mapping thread's last keyframe
    wall = time.perf_counter() - t0
    est = Trajectory(np.array(system.timestamps), np.stack(system.poses_c2w), "estimate")
    ate = compute_ate(gt, est)
    rec = {
        "mode": "baseline" if baseline else "gassidy",
        "ate_rmse_cm": round(ate.rmse_cm, 3), "ate_max_cm": round(ate.max_cm, 3),
        "fps": round(len(frames) / wall, 3), "keyframes": system.n_keyframes,
        "gaussians": len(system.gaussians),
        "stage_mean_ms": {k: round(statistics.mean(v), 1) for k, v in stages.items()},
        "excluded_frames": {str(i): sum(i in e for e in excluded.values()) for i in instances_classes},
    }
    if not baseline:
        from gassidy_core.eval.decisions import FrameLabels

        truth = {stem: FrameLabels(frozenset(v["present"]), frozenset(v["moving"])) for stem, v in labels.items()}
        score = score_sequence(excluded, truth)
        rec["precision"], rec["recall"] = score.precision, score.recall
    return rec


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="walking")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--input", metavar="WxH", default=None,
                        help="sensor size to render at, resized to --width/--height (default: the processing size)")
    parser.add_argument("--mode", choices=("both", "gassidy", "baseline"), default="both")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)

    from gassidy_core.data.synthetic.dataset import SyntheticDataset

    src = dict(zip(("source_width", "source_height"), map(int, args.input.lower().split("x")))) if args.input else {}
    ds = SyntheticDataset(args.variant, n_frames=args.frames, width=args.width, height=args.height, seed=args.seed,
                          **src)
    frames = list(ds)
    labels = {f.stem: f.extras["label"] for f in frames}
    classes = ds.instances_classes
    moving = {i: sum(i in v["moving"] for v in labels.values()) for i in classes}
    from app.bench.machine import cpu_model, git_info, machine_info

    print(f"# {cpu_model()}; synthetic/{args.variant}, {args.frames} frames "
          f"{args.input or f'{args.width}x{args.height}'} -> {args.width}x{args.height}, "
          f"overrides {args.overrides or 'none'}")
    print(f"# frames moving per object: {moving} ({classes})")
    records = []
    modes = {"both": (False, True), "gassidy": (False,), "baseline": (True,)}[args.mode]
    for baseline in modes:
        rec = run_mode(frames, classes, labels, args.overrides, baseline)
        records.append(rec)
        pr = f", precision {rec['precision']}, recall {rec['recall']}" if "precision" in rec else ""
        print(f"{rec['mode']:<9} ATE {rec['ate_rmse_cm']:.2f} cm (max {rec['ate_max_cm']:.2f}), {rec['fps']:.2f} fps, "
              f"{rec['keyframes']} keyframes, {rec['gaussians']} Gaussians, excluded frames {rec['excluded_frames']}{pr}")
        print(f"          mean ms per frame: {rec['stage_mean_ms']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "machine": machine_info(),
                                          "git": git_info(), "records": records}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
