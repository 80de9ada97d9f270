"""Speed on a real sequence: fps, time per stage, the longest frame, ATE and exclusion rates,
Gassidy and the static baseline on the same frames (figures: docs/performance.md).

    GASSIDY_DATA=../shared/data python benchmarks/real_speed.py --json docs/benchmarks/speed_crowd_320.json
    python benchmarks/real_speed.py --width 640 --height 480 --json docs/benchmarks/speed_crowd_640.json
    python benchmarks/real_speed.py --set mapping.threaded=false      # compare a setting

The sequence (default: the BONN crowd slice in ``$GASSIDY_DATA``, ``../shared/data`` if
unset) is decoded and segmented first (``--masks DIR``, default the mask cache the default
segmenter fills, else ``out/masks_crowd``), outside the timing; then each mode runs
`SlamSystem` frame by frame with the dataset's config plus ``--set``. ``fps`` is frames
over wall time, the mapping thread's work included (its last keyframe is waited for).
``stage_ms``: mean per frame of each ``timing_ms`` entry (``mapping`` runs inline, on the
frame; ``map_wait``: the frame waited for the mapping thread; ``mapping_thread``: the
mapping thread's own time per frame). The CPU kernel is built before the timing.
``max_frame_ms``: the longest frame after the
first (the map's initialisation). ``excluded``: per class, the share of its (object,
frame) sightings that were excluded; ``sightings``: per class, [excluded, seen] counts, the
rates' numerators and denominators (a class seen in 5 frames moves its rate in steps of 20 %).
``calibration_ms``: :func:`app.bench.machine.kernel_speed_ms` just before and after the run,
the machine's speed at the time (a fixed kernel workload; the 2-core cloud machines ran the
same code up to twice as fast in one hour as in another): compare fps only between runs of similar
calibration.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load_frames(path: Path, masks: Path | None, width: int, height: int, n: int, overrides: list[str]):
    from gassidy_core.config import load_config
    from gassidy_core.slam.pipeline import dataset_from_config, default_config_name, default_segmenter

    cfg = load_config(default_config_name(path), overrides + [f"data.width={width}", f"data.height={height}",
                                                               f"data.max_frames={n}"])
    ds = dataset_from_config(str(path), cfg)
    seg = default_segmenter(ds, masks=masks) if masks else default_segmenter(ds)
    frames = [(f, seg.segment(f) if seg is not None else []) for f in ds]
    return ds, frames


def build_kernel() -> None:
    """Build (or load) the compiled CPU kernel before any timing: a first build takes about
    a minute, and torch rebuilds it when the interpreter or the build flags changed."""
    from gassidy_core.render.cpu import available

    available()


def run_mode(ds, frames, overrides: list[str], baseline: bool) -> dict:
    from gassidy_core.config import load_config
    from gassidy_core.eval.trajectory import Trajectory, compute_ate
    from gassidy_core.slam.pipeline import default_config_name
    from gassidy_core.slam.system import SlamSystem

    f0 = frames[0][0]
    cfg = load_config(default_config_name(ds.root), overrides + (["slam.dynamic=false"] if baseline else []))
    system = SlamSystem(cfg, f0.intrinsics)
    stages: dict[str, float] = {}
    totals, threads, fine_iters = [], [], []
    seen: dict[str, int] = {}
    excl: dict[str, int] = {}
    t0 = time.perf_counter()
    for f, inst in frames:
        ev = system.process(f, inst)
        for k, v in ev.timing_ms.items():
            stages[k] = stages.get(k, 0.0) + v
        totals.append(ev.timing_ms["total"])
        fine_iters.append(ev.iterations[1])
        threads.append(getattr(ev, "threads", 0))  # (0: a version without thread budgets)
        for o in ev.objects:
            seen[o.class_name] = seen.get(o.class_name, 0) + 1
            excl[o.class_name] = excl.get(o.class_name, 0) + int(o.excluded)
    if hasattr(system, "finish"):
        system.finish()
    wall = time.perf_counter() - t0
    n = len(frames)
    gt = ds.gt_trajectory()
    ate = compute_ate(Trajectory(np.asarray(gt.timestamps), np.asarray(gt.poses_c2w), "gt"),
                      Trajectory(np.array(system.timestamps), np.stack(system.poses_c2w), "estimate"))
    stage_ms = {k: round(v / n, 1) for k, v in sorted(stages.items())}
    if getattr(system, "mapping_wall_ms", 0.0):
        stage_ms["mapping_thread"] = round(system.mapping_wall_ms / n, 1)
    half = min(50, n // 2)
    return {
        "mode": "baseline" if baseline else "gassidy", "frames": n, "fps": round(n / wall, 3),
        "ate_rmse_cm": round(ate.rmse_cm, 2), "keyframes": system.n_keyframes, "gaussians": len(system.gaussians),
        "stage_ms": stage_ms, "max_frame_ms": round(max(totals[1:]), 0),
        "first_frames_ms": round(statistics.fmean(totals[1:1 + half]), 0),
        "last_frames_ms": round(statistics.fmean(totals[-half:]), 0),
        "threads": sorted(set(threads)),
        "fine_iterations_mean": round(statistics.fmean(fine_iters), 1),
        "excluded": {c: round(excl[c] / seen[c], 3) for c in sorted(seen)} if not baseline else {},
        "sightings": {c: [excl[c], seen[c]] for c in sorted(seen)} if not baseline else {},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    data = Path(os.environ.get("GASSIDY_DATA", ROOT.parent / "shared" / "data"))
    p.add_argument("--path", type=Path, default=data / "rgbd_bonn_crowd")
    p.add_argument("--masks", type=Path, default=None, help="mask folder (default: what the default segmenter finds)")
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--mode", choices=("both", "gassidy", "baseline"), default="both")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    if not args.path.is_dir():
        print(f"real_speed: no sequence at {args.path} (set GASSIDY_DATA or --path)", file=sys.stderr)
        return 2
    sys.path.insert(0, str(ROOT))
    from app.bench.machine import cpu_model, git_info, kernel_speed_ms, machine_info

    ds, frames = load_frames(args.path, args.masks, args.width, args.height, args.frames, args.overrides)
    build_kernel()
    print(f"# {cpu_model()}; {ds.name}, {len(frames)} frames at {args.width}x{args.height}, "
          f"overrides {args.overrides or 'none'}", flush=True)
    records = []
    for baseline in {"both": (False, True), "gassidy": (False,), "baseline": (True,)}[args.mode]:
        before = kernel_speed_ms()
        rec = run_mode(ds, frames, args.overrides, baseline)
        rec["calibration_ms"] = [before, kernel_speed_ms()]
        records.append(rec)
        print(json.dumps(rec), flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"command": " ".join(["python", "benchmarks/real_speed.py"] + sys.argv[1:]),
                                         "args": {k: str(v) for k, v in vars(args).items()},
                                         "machine": machine_info(), "git": git_info(), "peak_rss_mb": round(peak_mb),
                                         "records": records}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
