"""Does a frame cost more late in a long run than early? (figures: docs/performance.md)

    python benchmarks/long_run.py --frames 600
    python benchmarks/long_run.py --frames 600 --interleaved --json docs/benchmarks/long_run_interleaved.json

Runs `SlamSystem` on the built-in synthetic walking scene (hand-held camera wobbling in
front of the same room, a person walking, ground-truth masks) for ``--frames`` frames at
the processing size, default config plus ``--set``. Frames are generated first, outside the
timing. Reports the mean frame time (``timing_ms.total``, which includes mapping on the
keyframes of a sequential run) over frames 1-100 and over the last 100, their ratio
(target: within 20 %), the Gaussian count along the run and the ATE.

On a machine whose speed drifts by tens of per cent between minutes, one run's first and last
100 frames are minutes apart, so their ratio is partly the machine's drift.
``--interleaved`` times the two windows against each other instead: one system ("late")
runs frames 0 .. N-101 untimed; a second ("early") starts on frame 0; then the two
alternate a frame at a time, early frames 1-100 and late frames N-100 .. N-1, so that any
drift hits both windows alike. Each system gives the same result as a run alone (the
deterministic mode's maps are joined at fixed frames, whatever the timing). Before each
frame the other system's mapping thread is let finish, so a frame shares the cores only
with its own mapping; the mapping thread's time is reported per frame beside the frame's
(``*_mapping_thread_ms``) and counted in the ratio of the work per frame
(``late_over_early_work``).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def report(record: dict, path: str | None) -> None:
    """Print the record and write it to ``path`` (if given) as JSON."""
    print(json.dumps(record, indent=1))
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(record, indent=1) + "\n")


def interleaved(frames, cfg, window: int) -> tuple[dict, dict]:
    """Early frames 1..window and the last ``window`` frames, alternately, on two systems.
    Returns the record and the two systems (``early``, ``late``), finished."""
    from gassidy_core.slam.system import SlamSystem

    n = len(frames)
    if n < 2 * window + 1:
        raise SystemExit(f"long_run: --interleaved needs at least {2 * window + 1} frames, got {n}")
    late_start = n - window
    late = SlamSystem(cfg, frames[0].intrinsics)
    t0 = time.perf_counter()
    for f in frames[:late_start]:
        ev = late.process(f, f.extras["instances"])
        if (ev.frame + 1) % 100 == 0:
            print(f"late system: frame {ev.frame + 1} of {late_start} (untimed warm-up) after "
                  f"{time.perf_counter() - t0:.0f} s, {ev.n_gaussians} Gaussians", flush=True)
    early = SlamSystem(cfg, frames[0].intrinsics)
    early.process(frames[0], frames[0].extras["instances"])
    times = {"early": [], "late": []}
    gaussians = {"early": [], "late": []}
    stages = {"early": {}, "late": {}}       # stage -> summed ms over the window
    fine_iters = {"early": [], "late": []}
    keyframes = {"early": 0, "late": 0}
    mapping_ms = {"early": 0.0, "late": 0.0}
    systems = {"early": early, "late": late}
    for name, system in systems.items():
        done = system.map_worker.wait_idle()  # a job of before the window, installed within it
        mapping_ms[name] = -system.mapping_wall_ms - (done.stats.time_ms if done is not None else 0.0)
    for k in range(window):
        for name, index in (("early", 1 + k), ("late", late_start + k)):
            system = systems[name]
            systems["late" if name == "early" else "early"].map_worker.wait_idle()
            f = frames[index]
            ev = system.process(f, f.extras["instances"])
            times[name].append(ev.timing_ms["total"])
            for stage, ms in ev.timing_ms.items():
                if stage != "total":
                    stages[name][stage] = stages[name].get(stage, 0.0) + ms
            fine_iters[name].append(ev.iterations[1])
            gaussians[name].append(ev.n_gaussians)
            keyframes[name] += int(ev.keyframe)
        if (k + 1) % 25 == 0:
            print(f"interleaved: {k + 1} of {window}: early {statistics.fmean(times['early']):.0f} ms, "
                  f"late {statistics.fmean(times['late']):.0f} ms per frame", flush=True)
    for name, system in systems.items():
        system.finish()
        mapping_ms[name] += system.mapping_wall_ms  # jobs of the window (the last one finished here)
    rec = {"frames": n, "window": window, "mode": "interleaved",
           "early_frames": [1, window], "late_frames": [late_start, n - 1]}
    for name in ("early", "late"):
        rec[f"{name}_ms"] = round(statistics.fmean(times[name]), 1)
        rec[f"{name}_median_ms"] = round(statistics.median(times[name]), 1)
        rec[f"{name}_mapping_thread_ms"] = round(mapping_ms[name] / window, 1)
        rec[f"{name}_keyframes"] = keyframes[name]
        rec[f"{name}_gaussians"] = [min(gaussians[name]), max(gaussians[name])]
        rec[f"{name}_stages_ms"] = {k: round(v / window, 1) for k, v in sorted(stages[name].items())}
        rec[f"{name}_fine_iterations"] = round(statistics.fmean(fine_iters[name]), 1)
    rec["late_over_early"] = round(rec["late_ms"] / rec["early_ms"], 3)
    rec["late_over_early_work"] = round((rec["late_ms"] + rec["late_mapping_thread_ms"])
                                        / (rec["early_ms"] + rec["early_mapping_thread_ms"]), 3)
    return rec, systems


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--variant", default="walking")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--interleaved", action="store_true",
                   help="time frames 1-100 and the last 100 alternately on two systems (see above)")
    p.add_argument("--window", type=int, default=100, help="frames per compared window")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from app.bench.machine import machine_info
    from gassidy_core.config import load_config
    from gassidy_core.data.synthetic import generate_sequence
    from gassidy_core.eval.trajectory import Trajectory, compute_ate
    from gassidy_core.slam.system import SlamSystem

    t0 = time.perf_counter()
    seq = generate_sequence(args.variant, n_frames=args.frames, width=args.width, height=args.height, seed=0)
    print(f"generated {len(seq.frames)} frames in {time.perf_counter() - t0:.0f} s", flush=True)
    cfg = load_config("synthetic", args.overrides)
    if args.interleaved:
        record, _ = interleaved(seq.frames, cfg, args.window)
        record.update({"command": " ".join(sys.argv), "size": f"{args.width}x{args.height}",
                       "overrides": args.overrides, "machine": machine_info()})
        report(record, args.json)
        return 0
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
        "machine": machine_info(),
        "command": " ".join(sys.argv), "frames": len(totals), "size": f"{args.width}x{args.height}",
        "overrides": args.overrides, "fps": round(len(totals) / wall, 3),
        "early_ms": round(statistics.fmean(early), 1), "late_ms": round(statistics.fmean(late), 1),
        "late_over_early": round(statistics.fmean(late) / statistics.fmean(early), 3),
        "early_keyframes": int(sum(keyframes[1:1 + window])), "late_keyframes": int(sum(keyframes[-window:])),
        "gaussians_at": {str(i + 1): gaussians[i] for i in range(99, len(gaussians), 100)},
        "ate_rmse_cm": round(ate.rmse_cm, 3), "keyframes": system.n_keyframes,
    }
    report(record, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
