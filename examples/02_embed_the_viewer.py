"""Start the live viewer from Python, with an event consumer of your own beside it.

What it shows: the pieces ``gassidy-viewer`` is made of, put together in a script: a
``SlamSession`` (the SLAM thread, running ``run_sequence`` on a sequence you open), the
``LiveViewer`` (the viser web server and its update thread) and the typed events the SLAM
core publishes. Every event goes to the viewer's inbox and to ``DecisionPrinter``, which
prints each frame's decisions in the terminal while the browser shows them.

    python examples/02_embed_the_viewer.py                 # then open the printed address; Ctrl-C stops
    python examples/02_embed_the_viewer.py --variant crowd --frames 60 --port 8081
    python examples/02_embed_the_viewer.py --frames 6 --width 64 --height 48 --fast --exit-when-done

No browser is needed: the server serves whoever connects, and ``--exit-when-done`` closes
it when the run ends (what a script or a test wants). Without it the viewer stays up after
the run, so you can scrub back through the frames, until Ctrl-C.

If you only want the viewer as it ships, one call does it:

    from app.viewer import main
    main(["--dataset", "synthetic/walking", "--frames", "30", "--exit-when-done"])
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time

from app.viewer.history import EventInbox, RunHistory
from app.viewer.live import LiveViewer
from app.viewer.session import SlamSession
from gassidy_core.config import load_config
from gassidy_core.slam.events import FrameProcessed, KeyframeAdded, RunFinished
from gassidy_core.slam.pipeline import dataset_from_config, default_segmenter

#: The arguments tests/test_examples.py runs this example with (no browser).
TEST_ARGS = ["--frames", "6", "--width", "64", "--height", "48", "--fast", "--exit-when-done", "--port", "8571"]

#: --fast: a handful of tracking and mapping iterations per frame (quick, rough).
FAST_SETS = ["tracking.coarse_iters=5", "tracking.fine_max_iters=5", "mapping.init_iters=10", "mapping.iters=5"]


class DecisionPrinter:
    """One line per frame: pose flags and every object's P(dynamic) and decision.

    Called in the SLAM thread for every event, before the next frame starts: keep it quick
    (no waiting, no heavy work; copy the event into a queue of your own for that)."""

    def __call__(self, event) -> None:
        if isinstance(event, FrameProcessed):
            parts = []
            for o in event.objects:
                p = "  -  " if math.isnan(o.p_dynamic) else f"{o.p_dynamic:.3f}"
                state = "EXCLUDED" if o.excluded else ("dynamic" if o.dynamic_now else "static")
                parts.append(f"{o.class_name}#{o.id} P={p} {state}")
            kf = " keyframe" if event.keyframe else ""
            ate = f" ATE {event.ate_cm_so_far:.2f} cm" if event.ate_cm_so_far is not None else ""
            flags = f" [{', '.join(event.flags)}]" if event.flags else ""
            print(f"frame {event.frame:3d}{kf}{ate}: " + ("; ".join(parts) or "no objects") + flags, flush=True)
        elif isinstance(event, KeyframeAdded):
            print(f"          keyframe {event.keyframe_index} mapped: +{event.n_new_gaussians} Gaussians, "
                  f"{event.n_pruned} pruned", flush=True)
        elif isinstance(event, RunFinished):
            ate = event.metrics.get("trajectory", {}).get("ate_rmse_cm")
            print(f"run finished: {event.n_frames} frames" + (f", ATE RMSE {ate:.2f} cm" if ate is not None else ""),
                  flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description="The live viewer embedded in a script, with a custom event consumer.")
    p.add_argument("--variant", default="walking", help="synthetic scene: walking, moved_box, static, crowd")
    p.add_argument("--frames", type=int, default=30, help="frames to process (default 30)")
    p.add_argument("--width", type=int, default=160, help="processing width (default 160)")
    p.add_argument("--height", type=int, default=120, help="processing height (default 120)")
    p.add_argument("--fast", action="store_true", help="few iterations per frame: quick, less accurate")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if taken)")
    p.add_argument("--exit-when-done", action="store_true", help="close the viewer when the run ends")
    p.add_argument("--out", default=None, help="output folder (default: a new temporary folder)")
    args = p.parse_args()

    # The viewer's own settings for the built-in scene, plus slam.deterministic=false: live,
    # the tracker takes each keyframe's map as soon as it is ready instead of waiting.
    overrides = [f"data.max_frames={args.frames}", f"data.width={args.width}", f"data.height={args.height}",
                 "tracking.resolution_scale=1.0", "keyframes.max_gap=5", "slam.deterministic=false"]
    if args.fast:
        overrides += FAST_SETS
    cfg = load_config("synthetic", overrides)
    out = args.out or tempfile.mkdtemp(prefix="gassidy_example_02_")

    def open_source(cfg):
        """cfg -> (dataset, segmenter): called for each run (Restart in the browser calls it again)."""
        dataset = dataset_from_config(f"synthetic/{args.variant}", cfg)
        return dataset, default_segmenter(dataset)

    inbox, printer = EventInbox(), DecisionPrinter()

    def on_event(event) -> None:          # the session's one subscriber: hand each event to both
        inbox(event)
        printer(event)

    session = SlamSession(cfg, open_source, out, on_event, thumbnail_width=240, map_snapshots=True)
    viewer = LiveViewer(session, inbox, RunHistory(), host=args.host, port=args.port)
    viewer.start_updates()
    print(f"viewer: open http://localhost:{viewer.port} (outputs in {out}; Ctrl-C to stop)", flush=True)
    try:
        session.start()                   # opens the input here; raises GassidyError on bad input
        while session.running or not args.exit_when_done:
            time.sleep(0.2)
    except KeyboardInterrupt:
        print("Ctrl-C: closing the viewer (a run still going stops after its current frame)", flush=True)
    finally:
        viewer.close()                    # stops the run (outputs closed), the update thread, the server
    if session.error:
        print(f"the run ended with an error: {session.error}")
        return 1
    print(f"viewer closed; outputs in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
