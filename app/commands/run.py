"""`gassidy run`: the whole pipeline over one sequence, headless, into an output folder.

    gassidy run --dataset synthetic/walking --frames 60 --out runs/walking
    gassidy run --path data/rgbd_dataset_freiburg3_walking_xyz --masks masks/ --out runs/wxyz
    gassidy run --dataset tum/walk_xyz --baseline --set tracking.coarse_iters=20 --out runs/base
    gassidy run --dataset bonn/crowd --download --out runs/crowd     # fetches it first if missing

Exit codes: 0 done, 2 bad input (printed by app/cli.py as one line), 130 interrupted
(Ctrl-C), 143 terminated (SIGTERM, as cluster schedulers stop jobs). Either signal ends
the run cleanly after the current frame, so every output agrees on the frames done and
map.ply and metrics.json are written; a second signal aborts at once (the line files
still hold only whole lines).
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from contextlib import contextmanager

from app.commands.config_args import add_config_args, config_from_args
from app.commands.source_args import (
    add_shortcut_args, add_source_args, download_if_asked, resolved_config_args, source_opener)


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "run",
        help="run Gassidy (or the static baseline) over a sequence and write trajectory, decisions, map, metrics",
        description=(
            "Track and map a sequence headless. Writes OUT/trajectory.txt (TUM format, one line per frame), "
            "OUT/decisions.jsonl (one JSON object per frame), OUT/map.ply (3DGS PLY + object_id), "
            "OUT/config.yaml (the resolved config) and OUT/metrics.json, frame by frame so that a crash or "
            "Ctrl-C keeps every finished frame. The default config follows the dataset: configs/tum.yaml, "
            "bonn.yaml or synthetic.yaml."
        ),
    )
    add_source_args(p, required=True)
    add_config_args(p)
    add_shortcut_args(p)
    p.add_argument("--out", required=True, metavar="OUT", help="output folder (created)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def _resolved_args(args: argparse.Namespace) -> argparse.Namespace:
    """The config arguments with the dataset's default config and the shortcut flags as
    overrides (app/commands/source_args.py)."""
    return resolved_config_args(args)


def run(args: argparse.Namespace) -> int:
    from gassidy_core.slam.control import RunControl
    from gassidy_core.slam.pipeline import run_sequence

    cfg = config_from_args(_resolved_args(args))      # bad keys / values: before any output
    download_if_asked(args)                           # --download: fetch a missing TUM / BONN sequence
    # The default segmenter (--seg-model auto) may segment the sequence once here; it
    # prints where the objects come from, or a warning with the fix when there are none.
    dataset, segmenter = source_opener(args.path or args.dataset, args.path is not None, args.data_root,
                                       args.masks, args.seg_model, progress_bar=not args.quiet)(cfg)
    control = RunControl()
    try:
        with _stop_on_signals(control) as received:
            summary = run_sequence(dataset, segmenter, cfg, args.out, progress=not args.quiet, control=control)
    finally:
        if segmenter is not None:
            segmenter.close()
    _print_summary(summary)
    if summary.interrupted:
        return 143 if signal.SIGTERM in received else 130
    return 0


@contextmanager
def _stop_on_signals(control):
    """SIGINT / SIGTERM ask ``control`` to stop after the current frame (a second one
    raises KeyboardInterrupt: abort now); yields the list of signals received."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received  # signal handlers can only be installed from the main thread
        return

    def handler(signum, _frame):
        received.append(signum)
        if len(received) > 1:
            raise KeyboardInterrupt
        print(f"gassidy run: {signal.Signals(signum).name}: stopping after the current frame "
              "(send it again to abort now)", file=sys.stderr, flush=True)
        control.stop()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def _print_summary(summary) -> None:
    m = summary.metrics
    traj = m.get("trajectory") or {}
    speed = m.get("speed") or {}
    parts = [f"{summary.n_frames} frames"]
    if traj.get("ate_rmse_cm") is not None:
        parts.append(f"ATE RMSE {traj['ate_rmse_cm']:.2f} cm (std {traj['ate_std_cm']:.2f}, {traj['pairs']} pairs)")
    if speed.get("fps") is not None:
        parts.append(f"{speed['fps']:.2f} frames/s")
    dec = m.get("decisions")
    if dec and (dec.get("precision") is not None or dec.get("recall") is not None):
        parts.append(f"precision {_fmt(dec['precision'])} recall {_fmt(dec['recall'])}")
    state = "interrupted" if summary.interrupted else "done"
    print(f"{state}: {', '.join(parts)}; outputs in {summary.out_dir}")
