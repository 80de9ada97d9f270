"""A small parameter sweep through the Python API: the dynamic threshold θ.

What it shows: one config per value of ``dynamics.theta`` (an object is judged dynamic in
a frame when its P(dynamic) > θ), one run each over the same synthetic frames, and a table
of what θ changes: the ATE, how often the walker and the chair were excluded, and the
precision / recall of the exclusions against the scene's ground-truth motion labels.

    python examples/03_sweep_theta.py                            # θ = 0.99, 0.999, 0.9999; 30 frames at 160x120
    python examples/03_sweep_theta.py --theta 0.5,0.9,0.999 --variant moved_box
    python examples/03_sweep_theta.py --theta 0.9,0.999 --frames 6 --width 64 --height 48 --fast

The runs go one after another in this process. For larger grids, ``gassidy sweep`` runs
each point as its own process (several at a time, or as Ray tasks) and writes
sweep.md / sweep.json:

    gassidy sweep --dataset synthetic/walking --grid theta=0.99,0.999,0.9999 --frames 30 \\
        --set data.width=160 --set data.height=120 --out out/sweep_theta
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from gassidy_core.config import load_config
from gassidy_core.slam.pipeline import dataset_from_config, default_segmenter, run_sequence

#: The arguments tests/test_examples.py runs this example with.
TEST_ARGS = ["--theta", "0.9,0.999", "--frames", "6", "--width", "64", "--height", "48", "--fast"]

#: --fast: a handful of tracking and mapping iterations per frame (quick, rough).
FAST_SETS = ["tracking.coarse_iters=5", "tracking.fine_max_iters=5", "mapping.init_iters=10", "mapping.iters=5"]


def fmt(value, spec: str = ".2f") -> str:
    return "—" if value is None else format(value, spec)


def main() -> int:
    p = argparse.ArgumentParser(description="Sweep the dynamic threshold theta over a synthetic scene.")
    p.add_argument("--theta", default="0.99,0.999,0.9999", help="comma-separated values in (0, 1)")
    p.add_argument("--variant", default="walking", help="walking, moved_box, static or crowd (default walking)")
    p.add_argument("--frames", type=int, default=30, help="frames per run (default 30)")
    p.add_argument("--width", type=int, default=160, help="processing width (default 160)")
    p.add_argument("--height", type=int, default=120, help="processing height (default 120)")
    p.add_argument("--fast", action="store_true", help="few iterations per frame: quick, less accurate")
    p.add_argument("--out", default=None, help="parent folder of the runs (default: a new temporary folder)")
    args = p.parse_args()

    base = [f"data.max_frames={args.frames}", f"data.width={args.width}", f"data.height={args.height}",
            "tracking.resolution_scale=1.0", "keyframes.max_gap=5"] + (FAST_SETS if args.fast else [])
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gassidy_example_03_"))
    rows = []
    for theta in args.theta.split(","):
        # A θ outside (0, 1) is refused here, with the key and the allowed range.
        cfg = load_config("synthetic", base + [f"dynamics.theta={theta}"])
        dataset = dataset_from_config(f"synthetic/{args.variant}", cfg)
        run_dir = out / f"theta_{theta}"
        print(f"θ = {theta}: {len(dataset)} frames -> {run_dir}", flush=True)
        m = run_sequence(dataset, default_segmenter(dataset), cfg, run_dir, progress=False).metrics
        dec = m.get("decisions") or {}
        excluded = ", ".join(f"{name} {c['excluded']}/{c['pairs']}" for name, c in m["exclusion_by_class"].items())
        ate = m["trajectory"].get("ate_rmse_cm")
        print(f"  ATE RMSE {fmt(ate)} cm; excluded: {excluded or 'no objects'}", flush=True)
        rows.append((theta, ate, excluded or "no objects", dec.get("precision"), dec.get("recall")))

    print()
    print("| θ | ATE RMSE (cm) | excluded (frames / frames in view) | precision | recall |")
    print("|---|---:|---|---:|---:|")
    for theta, ate, excluded, precision, recall in rows:
        print(f"| {theta} | {fmt(ate)} | {excluded} | {fmt(precision)} | {fmt(recall)} |")
    print(f"\nruns in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
