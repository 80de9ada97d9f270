"""`gassidy eval --gt GT.txt --est EST.txt [--json]`: ATE of a TUM trajectory file."""
from __future__ import annotations

import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval", help="ATE RMSE / std (cm) of an estimated TUM trajectory against ground truth",
        description="Associate poses by timestamp (each used once, nearest, within --max-dt), align the "
                    "estimate to the ground truth with SE(3) Umeyama (no scale) and print the absolute "
                    "trajectory error in cm, as the TUM benchmark and evo compute it.",
    )
    p.add_argument("--gt", required=True, help="ground-truth trajectory, TUM format (timestamp tx ty tz qx qy qz qw)")
    p.add_argument("--est", required=True, help="estimated trajectory, TUM format, camera-to-world")
    p.add_argument("--max-dt", type=float, default=0.02, help="association tolerance in seconds (default 0.02)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (ate_rmse_cm, ate_std_cm, ate_mean_cm, ate_median_cm, ate_max_cm, pairs)")
    p.set_defaults(func=run)


def run(args) -> int:
    from gassidy_core.errors import ConfigError
    from gassidy_core.eval.trajectory import compute_ate, load_tum_trajectory

    if not args.max_dt > 0:
        raise ConfigError(f"--max-dt must be > 0 seconds, got {args.max_dt}")
    gt = load_tum_trajectory(args.gt)
    est = load_tum_trajectory(args.est)
    result = compute_ate(gt, est, max_dt=args.max_dt)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(f"ATE RMSE {result.rmse_cm:.3f} cm  std {result.std_cm:.3f} cm  "
              f"(mean {result.mean_cm:.3f}, median {result.median_cm:.3f}, max {result.max_cm:.3f} cm; "
              f"{result.pairs} pairs of {len(est)} estimated poses)")
    return 0
