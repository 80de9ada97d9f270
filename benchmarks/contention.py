"""Frame cost under CPU contention: the same `gassidy run` alone and beside busy processes.

    python benchmarks/contention.py --frames 12 --json docs/benchmarks/contention.json
    python benchmarks/contention.py --env OMP_WAIT_POLICY=ACTIVE     # compare a threading setting

Each mode runs `gassidy run` as a subprocess on the built-in synthetic walking scene at
the viewer's size (160x120, tracking at full processing size, a keyframe at least every 5
frames); "busy" starts ``--busy`` processes running ``while True: pass`` first and stops
them after. Modes alternate (alone, busy, alone, busy, ...) so that a drift in machine
load hits both alike. Per-frame time is read from ``decisions.jsonl`` (``timing_ms.total``);
the first frame (the map's initialisation) is left out, keyframes are kept, and the
figure is the median over frames, then the mean over repeats. The target: beside one
busy process, a frame costs at most 2.5x its time alone (figures: docs/performance.md).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETS = ("data.width=160", "data.height=120", "tracking.resolution_scale=1.0", "keyframes.max_gap=5")


def frame_times_ms(out: Path) -> list[float]:
    rows = [json.loads(line) for line in (out / "decisions.jsonl").read_text().splitlines() if line.strip()]
    return [float(r["timing_ms"]["total"]) for r in rows[1:]]


def run_once(args, out: Path, env: dict[str, str]) -> dict:
    cmd = [sys.executable, "-m", "app.cli", "run", "--dataset", "synthetic/walking", "--frames", str(args.frames),
           "--quiet", "--out", str(out)]
    for kv in SETS + tuple(args.overrides):
        cmd += ["--set", kv]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=Path(__file__).resolve().parents[1],
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    times = frame_times_ms(out)
    return {"wall_s": time.perf_counter() - t0, "median_frame_ms": statistics.median(times),
            "mean_frame_ms": statistics.fmean(times), "frames": len(times) + 1}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--busy", type=int, default=1, help="busy processes beside the run (default 1)")
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                   help="environment of the runs (e.g. OMP_NUM_THREADS=2, OMP_WAIT_POLICY=ACTIVE)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", default=None, help="write the result here")
    args = p.parse_args()

    env = dict(os.environ)
    env.update(kv.split("=", 1) for kv in args.env)
    work = Path(tempfile.mkdtemp(prefix="gassidy_contention_"))
    runs: dict[str, list[dict]] = {"alone": [], "busy": []}
    for rep in range(args.repeats):
        for mode in ("alone", "busy"):
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)] \
                if mode == "busy" else []
            try:
                time.sleep(0.5 if hogs else 0.0)
                res = run_once(args, work / f"{mode}{rep}", env)
            finally:
                for h in hogs:
                    h.kill()
                    h.wait()
            res["loadavg_1min_after"] = os.getloadavg()[0]
            runs[mode].append(res)
            print(f"{mode:5s} #{rep}: median {res['median_frame_ms']:.0f} ms/frame, mean {res['mean_frame_ms']:.0f}, "
                  f"wall {res['wall_s']:.1f} s", flush=True)
    alone = statistics.fmean(r["median_frame_ms"] for r in runs["alone"])
    busy = statistics.fmean(r["median_frame_ms"] for r in runs["busy"])
    result = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
        "settings": {"frames": args.frames, "repeats": args.repeats, "busy_processes": args.busy,
                     "env": args.env, "sets": list(SETS) + args.overrides},
        "median_frame_ms_alone": alone, "median_frame_ms_busy": busy, "slowdown": busy / alone,
        "runs": runs,
    }
    print(f"alone {alone:.0f} ms/frame, beside {args.busy} busy process(es) {busy:.0f} ms/frame: "
          f"{busy / alone:.2f}x (target <= 2.5x)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
