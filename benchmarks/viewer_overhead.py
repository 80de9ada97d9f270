"""SLAM speed with and without the live viewer, on the built-in synthetic scene.

    python benchmarks/viewer_overhead.py --frames 30 --repeats 2 --json docs/benchmarks/viewer.json
    python benchmarks/viewer_overhead.py --frames 30 --client      # also with a headless Chromium tab

Modes, run on the same frames and config (the viewer's defaults: 160x120, tracking at
full processing size, a keyframe at least every 5 frames), alternating so that a change
in machine load hits every mode alike:

- ``headless``: ``run_sequence`` as ``gassidy run`` calls it (no thumbnails, no map copies),
  but in a worker thread like the viewer's (see run_headless);
- ``viewer``: the whole viewer (viser server, 240 px JPEG thumbnails, a map snapshot per
  keyframe, the 10 Hz update thread, map uploads at most every 2 s), no browser connected;
- ``viewer+client`` (``--client``): the same with a headless Chromium tab open. The tab
  renders the splats with software WebGL (SwiftShader) on the same CPU cores, so on a
  small machine this mode measures the browser's rendering too, not only the viewer's.

fps = processed frames / wall time of the frame loop (metrics.json ``speed.fps``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def viewer_argv(args, out: Path) -> list[str]:
    argv = ["--out", str(out), "--port", "0", "--frames", str(args.frames)]
    for kv in args.overrides:
        argv += ["--set", kv]
    return argv


def run_headless(args, out: Path) -> dict:
    from app.commands.source_args import source_opener
    from app.viewer.cli import build_parser, viewer_config
    from gassidy_core.slam.pipeline import run_sequence

    cfg, source, is_path = viewer_config(build_parser().parse_args(viewer_argv(args, out)))
    dataset, segmenter = source_opener(source, is_path, None, None, None)(cfg)
    result = {}

    def work():
        result["summary"] = run_sequence(dataset, segmenter, cfg, out, progress=False)

    # In a worker thread, as the viewer runs it: on this project's 2-core machines torch /
    # OpenMP ran several times faster in a worker thread than in the main thread under
    # load, which would otherwise be counted as (negative) viewer overhead.
    t = threading.Thread(target=work, name="headless-slam")
    t.start()
    t.join()
    summary = result["summary"]
    return {"n_frames": summary.n_frames, **summary.metrics["speed"]}


def run_viewer(args, out: Path, client: bool) -> dict:
    from app.viewer.cli import build_parser, build_viewer

    viewer = build_viewer(build_parser().parse_args(viewer_argv(args, out)))
    viewer.start()
    try:
        if client:
            from app.viewer.headless import chromium

            with chromium() as browser:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(f"http://127.0.0.1:{viewer.port}")
                viewer.session.join()
        else:
            viewer.session.join()
        uploads, ticks = viewer.map_uploads, viewer.ticks
    finally:
        viewer.close()
    s = viewer.session.summary
    if s is None:
        raise RuntimeError(f"viewer run failed: {viewer.session.error}")
    return {"n_frames": s.n_frames, **s.metrics["speed"], "map_uploads": uploads, "gui_ticks": ticks}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--repeats", type=int, default=1, help="runs of each mode, interleaved (default 1)")
    p.add_argument("--client", action="store_true", help="also run with a headless Chromium tab connected")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    modes = ["headless", "viewer"] + (["viewer+client"] if args.client else [])
    if args.client:
        from app.viewer.headless import missing_reason

        if missing_reason():
            print(f"viewer_overhead: --client: {missing_reason()}", file=sys.stderr)
            return 2
    work = Path(tempfile.mkdtemp(prefix="gassidy_viewer_bench_"))
    # Untimed: loads the CPU rasterizer and warms torch, which the first run would pay alone.
    run_headless(argparse.Namespace(frames=2, overrides=args.overrides), work / "warmup")
    records = []
    for rep in range(args.repeats):
        for mode in modes:
            out = work / f"{mode}_{rep}"
            t0 = time.perf_counter()
            rec = run_headless(args, out) if mode == "headless" else run_viewer(args, out, mode == "viewer+client")
            rec.update(mode=mode, repeat=rep, elapsed_s=time.perf_counter() - t0)
            records.append(rec)
            print(f"  {mode:<14} run {rep}: {rec['fps']:.3f} fps over {rec['n_frames']} frames", flush=True)
    print(f"# {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores; "
          f"synthetic/walking, {args.frames} frames at the viewer's defaults {args.overrides or ''}")
    print("| mode | fps (mean of runs) | mean ms / frame | slowdown vs headless |")
    print("|---|---:|---:|---:|")
    base = statistics.mean(r["fps"] for r in records if r["mode"] == "headless")
    table = {}
    for mode in modes:
        fps = statistics.mean(r["fps"] for r in records if r["mode"] == mode)
        ms = statistics.mean(r["stages_ms"].get("total", {}).get("mean_ms", float("nan"))
                             for r in records if r["mode"] == mode)
        slow = (base / fps - 1.0) * 100.0
        table[mode] = {"fps": fps, "slowdown_pct": slow}
        print(f"| {mode} | {fps:.3f} | {ms:.0f} | {'—' if mode == 'headless' else f'{slow:+.1f} %'} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"args": {k: (str(v) if isinstance(v, Path) else v)
                                                  for k, v in vars(args).items()},
                                         "summary": table, "records": records}, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
