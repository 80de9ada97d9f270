"""The running viewer: a viser server, the SLAM session, and one update thread between them.

Threads. The SLAM thread publishes events into the :class:`EventInbox` (an append, never
a wait). The update thread wakes at most ``max_rate_hz`` times a second (sooner is never
needed: a person reads at that rate), drains the inbox into the :class:`RunHistory`, and
makes every viser call of the scene and the panels. viser sends each client's messages
from its own event loop, so a slow or closed tab delays only itself. GUI callbacks run in
viser's thread pool and only forward requests (RunControl) or set what to show.

Throttling. The map (the heaviest message) is uploaded only when a snapshot arrived (the
core publishes one per keyframe) and at most every ``map_interval_s`` seconds; the newest
snapshot wins. Images travel as JPEG thumbnails ``thumbnail_width`` pixels wide.
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from app.viewer.export import export_file, export_mesh
from app.viewer.history import EventInbox, RunHistory, decode_image
from app.viewer.panels import Panels
from app.viewer.scene import SceneView, Throttle
from app.viewer.session import SlamSession
from app.viewer.views import status_markdown

__all__ = ["LiveViewer"]

log = logging.getLogger("gassidy.viewer")


def excluded_now(snapshot, last) -> frozenset[int]:
    """The objects to treat as excluded in the shown map: those excluded at the newest
    frame, plus those excluded at the snapshot's frame that the newest frame does not show
    in use (an object out of view keeps its state)."""
    if snapshot is None:
        return frozenset()
    ids = set(snapshot.excluded_ids)
    for o in last.objects if last is not None else ():
        (ids.add if o.excluded else ids.discard)(o.id)
    return frozenset(ids)


class LiveViewer:
    def __init__(self, session: SlamSession, inbox: EventInbox, history: RunHistory, *, host: str = "127.0.0.1",
                 port: int = 8080, max_rate_hz: float = 10.0, map_interval_s: float = 2.0) -> None:
        import viser

        self.session, self.inbox, self.history = session, inbox, history
        self.server = viser.ViserServer(host=host, port=port, label="Gassidy", verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False, brand_color=(230, 90, 30))
        self.server.gui.main_panel.dock_right()
        self.server.initial_camera.position = (0.0, -1.2, -2.2)
        self.server.initial_camera.look_at = (0.0, 0.0, 1.5)
        self.server.initial_camera.up = (0.0, -1.0, 0.0)
        self.period_s = 1.0 / float(max_rate_hz)
        self.map_throttle = Throttle(map_interval_s)
        self.scene = SceneView(self.server)
        self.panels = Panels(self.server, self)
        self._lock = threading.Lock()
        self._flush_lock = threading.Lock()
        self._follow = True
        self._shown: int | None = None      # history position shown when not following
        self._redraw = False                # the shown frame or a display option changed
        self._map_dirty = False             # a snapshot is waiting for the throttle
        self._drawn_excluded: frozenset[int] | None = None   # the exclusions the shown map was drawn with
        self._pending_mesh = None           # an exported mesh for the update thread to draw
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="gassidy-viewer-update", daemon=True)
        self.ticks = 0
        self.map_uploads = 0

    # ------------------------------------------------------------------ lifecycle

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def start(self) -> None:
        self.start_updates()
        self.session.start()

    def start_updates(self) -> None:
        """The browser side alone: the update thread (the server is up since __init__).
        ``session.start()`` may then take a while (a segmentation pass ahead of SLAM) while
        the page already shows its progress."""
        self._thread.start()

    def close(self, join_timeout_s: float = 60.0) -> None:
        """Stop the run (its outputs are closed by run_sequence), then the GUI thread and
        the server."""
        self.session.stop(join_timeout_s)
        self._stop.set()
        self._wake.set()
        self._thread.join(10.0)
        self.flush()
        self.server.stop()

    def restart(self) -> None:
        self.session.restart()
        self.wake()

    def wake(self) -> None:
        self._wake.set()

    # ------------------------------------------------------------------ requests from the GUI

    def show_position(self, position: int) -> int:
        """Show the processed frame at ``position`` (clamped to those processed, e.g. a
        number typed into the slider's box while it was moving); returns the position shown."""
        position = min(max(int(position), 0), max(self.history.n_processed - 1, 0))
        with self._lock:
            self._follow, self._shown, self._redraw = False, position, True
        self.wake()
        return position

    def set_follow(self, follow: bool) -> None:
        with self._lock:
            self._follow, self._redraw = follow, True
        self.wake()

    def set_excluded_mode(self, mode: str) -> None:
        self.scene.excluded_mode = mode
        with self._lock:
            self._map_dirty = True
        self.map_throttle.reset()  # the user asked: draw now
        self.wake()

    def set_show_gt(self, visible: bool) -> None:
        self.scene.set_gt_visible(visible)

    def export(self, what: str) -> Path:
        with self.history.lock:
            snap, finished = self.history.snapshot, self.history.finished is not None
        if what == "mesh":   # written here, drawn by the update thread (the scene's only user)
            path, mesh = export_mesh(self.session.out_dir, snapshot=snap, run_finished=finished)
            with self._lock:
                self._pending_mesh = mesh
            self.wake()
            return path
        return export_file(self.session.out_dir, what, snapshot=snap, run_finished=finished)

    # ------------------------------------------------------------------ the update thread

    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.period_s)   # a GUI request wakes it early
            self._wake.clear()
            if self._stop.is_set():
                break
            t0 = time.monotonic()
            try:
                self.flush()
            except Exception:  # noqa: BLE001 - a display bug must not end the display
                log.exception("viewer update failed")
            # Never more than max_rate_hz updates a second, however many events arrive.
            if self._stop.wait(max(self.period_s - (time.monotonic() - t0), 0.0)):
                break

    def flush(self) -> None:
        """One update: drain the inbox and redraw what changed (also called by close()
        and the tests, hence the lock)."""
        with self._flush_lock:
            self._flush()

    def _flush(self) -> None:
        events, snap = self.inbox.drain()
        changed = self.history.ingest(events, snap)
        self.ticks += 1
        h = self.history
        if "run" in changed:
            self.scene.clear()
            self.map_throttle.reset()
            self._drawn_excluded = None
            self.panels.reset_controls()
            with self._lock:
                self._follow, self._shown, self._redraw = True, None, True
        if "map" in changed:
            self._map_dirty = True
        with self._lock:
            follow, shown, redraw = self._follow, self._shown, self._redraw
            self._redraw = False
            mesh, self._pending_mesh = self._pending_mesh, None
        if mesh is not None:
            self.scene.draw_mesh(mesh)
        n = h.n_processed
        if "frames" in changed or "run" in changed:
            self.panels.set_n_frames(n, n - 1 if follow and n else None)
        rec = h.frame_at(n - 1 if follow or shown is None else shown)
        if rec is not None and ("frames" in changed or redraw):
            self.panels.show_frame(rec)
            image = decode_image(rec.rgb_jpeg) if rec.rgb_jpeg else None
            self.scene.draw_camera(rec.pose_c2w, h.info.intrinsics, image)
        if "frames" in changed and n:
            last = h.frame_at(n - 1)
            self.scene.draw_trajectories(h.estimated_positions(), h.gt_positions(last.timestamp))
        if "keyframes" in changed or ("run" in changed and h.keyframe_poses):
            self.scene.draw_keyframes(h.keyframe_poses, h.info.intrinsics)
        excluded = excluded_now(h.snapshot, h.frame_at(n - 1) if n else None)
        if h.snapshot is not None and excluded != self._drawn_excluded:
            self._map_dirty = True          # an object excluded (or back) since the map was drawn
        if self._map_dirty and h.snapshot is not None and (self.map_throttle.due() or "finished" in changed):
            self.scene.draw_map(h.snapshot, excluded)
            self._drawn_excluded = excluded
            self.map_throttle.done()
            self._map_dirty = False
            self.map_uploads += 1
        self.panels.set_banner(self.session.segmentation)
        self.panels.set_status(status_markdown(h, shown=rec, state=self.state(), error=self.session.error))

    def state(self) -> str:
        h = self.history
        preparing = self.session.preparing   # the opener's segmentation pass, ahead of SLAM
        if preparing:
            return preparing
        if h.finished is not None and not self.session.running:
            if h.finished.error or self.session.error:
                return "failed"
            return "stopped" if h.finished.interrupted else "finished"
        if not self.session.running:
            return "starting" if h.n_processed == 0 and self.session.error is None else "stopped"
        return "paused" if self.session.control.paused else "running"
