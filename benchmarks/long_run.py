"""Does a frame cost more late in a long run than early? (issue 11, target 3)

    python benchmarks/long_run.py --frames 600 --json docs/benchmarks/long_run.json
    python benchmarks/long_run.py --frames 600 --set mapping.threaded=true --json out.json

Runs `SlamSystem` on the built-in synthetic walking scene (hand-held camera wobbling in
front of the same room, a person walking, ground-truth masks) for ``--frames`` frames at
the processing size, default config plus ``--set``. Frames are generated first, outside the
timing. Reports the mean frame time (``timing_ms.total``, which includes mapping on the
keyframes of a sequential run) over frames 1-100 and over the last 100, their ratio
(target: within 20 %), the Gaussian count along the run and the ATE.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--variant", default="walking")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import torch

    from gassidy_core.config import load_config
    from gassidy_core.data.synthetic import generate_sequence
    from gassidy_core.eval.trajectory import Trajectory, compute_ate
    from gassidy_core.slam.system import SlamSystem

    t0 = time.perf_counter()
    seq = generate_sequence(args.variant, n_frames=args.frames, width=args.width, height=args.height, seed=0)
    print(f"generated {len(seq.frames)} frames in {time.perf_counter() - t0:.0f} s", flush=True)
    cfg = load_config("synthetic", args.overrides)
    system = SlamSystem(cfg, seq.frames[0].intrinsics)
    totals, gaussians, keyframes = [], [], []
    t0 = time.perf_counter()
    for f in seq.frames:
        ev = system.process(f, f.extras["instances"])
        totals.append(ev.timing_ms["total"])
        gaussians.append(ev.n_gaussians)
        keyframes.append(ev.keyframe)
        if (ev.frame + 1) % 50 == 0:
            print(f"frame {ev.frame + 1}: {statistics.fmean(totals[-50:]):.0f} ms/frame over the last 50, "
                  f"{ev.n_gaussians} Gaussians, {system.n_keyframes} keyframes", flush=True)
    system.finish()
    wall = time.perf_counter() - t0
    gt = Trajectory(np.array([f.timestamp for f in seq.frames]), np.stack([f.gt_pose_c2w for f in seq.frames]))
    ate = compute_ate(gt, Trajectory(np.array(system.timestamps), np.stack(system.poses_c2w)))
    window = min(100, len(totals) // 2)
    early, late = totals[1:1 + window], totals[-window:]
    record = {
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                    "torch": torch.__version__},
        "command": " ".join(sys.argv), "frames": len(totals), "size": f"{args.width}x{args.height}",
        "overrides": args.overrides, "fps": round(len(totals) / wall, 3),
        "early_ms": round(statistics.fmean(early), 1), "late_ms": round(statistics.fmean(late), 1),
        "late_over_early": round(statistics.fmean(late) / statistics.fmean(early), 3),
        "early_keyframes": int(sum(keyframes[1:1 + window])), "late_keyframes": int(sum(keyframes[-window:])),
        "gaussians_at": {str(i + 1): gaussians[i] for i in range(99, len(gaussians), 100)},
        "ate_rmse_cm": round(ate.rmse_cm, 3), "keyframes": system.n_keyframes,
    }
    print(json.dumps(record, indent=1))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
