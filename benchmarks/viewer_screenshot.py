"""The README screenshot of the running viewer: the built-in walking scene at the viewer's
default size, run until frame N, paused, and photographed by headless Chromium.

    python benchmarks/viewer_screenshot.py --frames 30 --out static/viewer_screenshot.png

Needs the Python ``playwright`` package and Debian's ``chromium`` (no browser download).
The outputs of the run go to a temporary folder.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=30, help="frames to process before the picture (default 30)")
    p.add_argument("--dataset", default=None, help="default: the built-in synthetic walking scene")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default="static/viewer_screenshot.png")
    p.add_argument("--size", default="1600x1000", help="browser window WxH (default 1600x1000)")
    p.add_argument("--camera", default="0.9,-0.9,-1.3:0.0,0.25,2.2",
                   help="viewing camera 'x,y,z:look_x,look_y,look_z' in the first camera's world (y down)")
    args = p.parse_args()

    from app.viewer.cli import build_parser, build_viewer
    from app.viewer.headless import chromium, missing_reason

    reason = missing_reason()
    if reason:
        print(f"viewer_screenshot: {reason}", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="gassidy_shot_"))
    argv = ["--out", str(work / "run"), "--port", "0", "--frames", str(args.frames + 5)]
    if args.dataset:
        argv += ["--dataset", args.dataset]
    for kv in args.overrides:
        argv += ["--set", kv]
    viewer = build_viewer(build_parser().parse_args(argv))
    viewer.start()
    w, h = (int(v) for v in args.size.split("x"))
    pos, look = ([float(v) for v in part.split(",")] for part in args.camera.split(":"))
    t0 = time.time()
    try:
        # The browser connects only once the run is paused: its software WebGL would
        # otherwise take CPU from the SLAM on a small machine (the picture is the same:
        # a new client receives the whole scene).
        while viewer.history.n_processed < args.frames and viewer.session.running:
            time.sleep(0.2)
        viewer.session.pause()
        print(f"viewer_screenshot: {viewer.history.n_processed} frames in {time.time() - t0:.0f} s; paused",
              flush=True)
        with chromium() as browser:
            page = browser.new_page(viewport={"width": w, "height": h})
            page.goto(f"http://127.0.0.1:{viewer.port}")
            wait_s = time.time() + 60
            while not viewer.server.get_clients() and time.time() < wait_s:
                time.sleep(0.2)
            time.sleep(2.0)
            for client in viewer.server.get_clients().values():
                client.camera.up_direction = (0.0, -1.0, 0.0)
                client.camera.position = tuple(pos)
                client.camera.look_at = tuple(look)
            viewer.map_throttle.reset()
            viewer._map_dirty = True  # noqa: SLF001 - make sure the newest map is on the page
            time.sleep(4.0)           # map upload, splat sorting, images
            # The "software WebGL" notice covers part of the view: close it.
            page.evaluate("""() => {
                for (const el of document.querySelectorAll('[class*="Notification-root"]')) el.remove();
            }""")
            time.sleep(1.0)
            out = Path(args.out)
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out))
    finally:
        viewer.close()
    print(f"viewer_screenshot: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
