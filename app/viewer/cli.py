"""`gassidy-viewer`: run SLAM on a sequence and watch it live in the browser.

    gassidy-viewer                                   # the built-in synthetic walking scene
    gassidy-viewer --dataset synthetic/moved_box --frames 60
    gassidy-viewer --path data/rgbd_dataset_freiburg3_walking_xyz --seg-model yolov8n-seg.tflite --port 8081

Exit codes: 0 closed (Ctrl-C, or the run finished with --exit-when-done), 2 bad input.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time

from app.commands.config_args import add_config_args, config_from_args
from app.commands.source_args import (
    add_shortcut_args, add_source_args, download_if_asked, resolved_config_args, source_opener)

__all__ = ["main", "build_parser", "build_viewer", "viewer_config", "SYNTHETIC_DEFAULT", "SYNTHETIC_SETS"]

SYNTHETIC_DEFAULT = "synthetic/walking"
#: The built-in scene at a processing size that is live on a 2-core CPU (about 0.5 frames/s,
#: the quick-look size of the README's first commands); every --set given wins over these.
SYNTHETIC_SETS = ("data.width=160", "data.height=120", "tracking.resolution_scale=1.0", "keyframes.max_gap=5")
#: Every live run: the tracker takes each keyframe's map as soon as the mapping thread has
#: it, so no frame waits for mapping (headless runs join it at fixed frames, reproducibly).
LIVE_SETS = ("slam.deterministic=false",)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gassidy-viewer",
        description=(
            "Run Gassidy on a sequence in a background thread and show it live in the browser (viser): the "
            "Gaussian map, trajectories, camera, per-object loss flows, decisions, with controls for θ, the λ "
            "range, pause / step, stride, restart and export. Outputs are written to OUT as by `gassidy run`."),
    )
    add_source_args(p, required=False, default_note=f" (default: {SYNTHETIC_DEFAULT}, at 160x120)")
    add_config_args(p)
    add_shortcut_args(p)
    p.add_argument("--out", metavar="OUT", default="runs/viewer", help="output folder (default: runs/viewer)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if taken)")
    p.add_argument("--thumbnail-width", type=int, default=240, metavar="PX",
                   help="width of the images sent to the browser (default 240)")
    p.add_argument("--map-interval", type=float, default=2.0, metavar="S",
                   help="upload the map at most every S seconds (default 2; only after keyframes)")
    p.add_argument("--paused", action="store_true", help="start paused (press Resume or Step in the browser)")
    p.add_argument("--exit-when-done", action="store_true",
                   help="close the server when the run ends (default: keep it up until Ctrl-C)")
    return p


def viewer_config(args: argparse.Namespace):
    """(config, source, is_path): :data:`LIVE_SETS`, and the built-in scene with
    :data:`SYNTHETIC_SETS` when no input is named; --set and the shortcut flags win. Raises
    ConfigError on bad keys."""
    builtin = args.dataset is None and args.path is None
    source = args.path or args.dataset or SYNTHETIC_DEFAULT
    cfg = config_from_args(resolved_config_args(args, source, LIVE_SETS + (SYNTHETIC_SETS if builtin else ())))
    return cfg, source, args.path is not None


def build_viewer(args: argparse.Namespace):
    """The LiveViewer for parsed arguments (not started). Raises GassidyError on bad input."""
    from app.viewer.history import EventInbox, RunHistory
    from app.viewer.live import LiveViewer
    from app.viewer.session import SlamSession

    cfg, source, _ = viewer_config(args)
    download_if_asked(args, source)          # --download: fetch a missing TUM / BONN sequence first
    open_source = source_opener(source, args.path is not None, args.data_root, args.masks, args.seg_model)
    inbox, history = EventInbox(), RunHistory()
    session = SlamSession(cfg, open_source, args.out, inbox, thumbnail_width=args.thumbnail_width,
                          map_snapshots=True, start_paused=args.paused)
    return LiveViewer(session, inbox, history, host=args.host, port=args.port, map_interval_s=args.map_interval)


def main(argv: list[str] | None = None) -> int:
    from gassidy_core.errors import GassidyError

    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("gassidy").setLevel(logging.INFO)  # the core's notes, not the web server's chatter
    try:
        viewer = build_viewer(args)
    except GassidyError as exc:
        print(f"gassidy-viewer: error: {exc}", file=sys.stderr)
        return 2
    # The address first: opening the input may segment the sequence ahead of SLAM (seconds
    # to minutes), and the page shows that pass's progress meanwhile.
    viewer.start_updates()
    shown_host = "localhost" if args.host in ("127.0.0.1", "localhost") else args.host
    print(f"gassidy-viewer: open http://{shown_host}:{viewer.port} (outputs in {args.out}; Ctrl-C to stop)",
          flush=True)
    try:
        viewer.session.start()
    except GassidyError as exc:
        viewer.close()
        print(f"gassidy-viewer: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        viewer.close()
        print("gassidy-viewer: stopped before the run started", file=sys.stderr)
        return 130
    try:
        while True:
            time.sleep(0.2)
            if args.exit_when_done and not viewer.session.running:
                break
    except KeyboardInterrupt:
        print("gassidy-viewer: stopping after the current frame…", file=sys.stderr, flush=True)
    finally:
        viewer.close()
    err = viewer.session.error
    if err:
        print(f"gassidy-viewer: the run ended with an error: {err}", file=sys.stderr)
    print(f"gassidy-viewer: stopped; outputs in {args.out}", flush=True)
    return 0
