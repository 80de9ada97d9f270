"""The SLAM run behind the viewer: one background thread running
:func:`~gassidy_core.slam.pipeline.run_sequence`, its :class:`RunControl`, and restart.

The session is the only part of the viewer that talks to the core, and only through the
two sanctioned doors: events out (an :class:`~gassidy_core.slam.events.EventBus` whose
subscriber is the viewer's :class:`~app.viewer.history.EventInbox`) and requests in (the
``RunControl``). Restart stops the current run after its frame, waits for its outputs to
be closed, and starts a new run from frame 0 into the same output folder with the
parameters in force at that moment (the live changes included).
"""
from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from gassidy_core.config import GassidyConfig
from gassidy_core.errors import GassidyError
from gassidy_core.slam.control import RunControl
from gassidy_core.slam.events import EventBus

__all__ = ["SlamSession", "OpenSource", "RunFn"]

log = logging.getLogger("gassidy.viewer")

#: cfg -> (dataset, segmenter or None): opens the input of one run (app/commands/source_args.py).
#: An opener may also offer ``choice`` (where the objects come from, read after each call)
#: and a settable ``progress(done, total)`` (its segmentation pass), as SourceOpener does.
OpenSource = Callable[[GassidyConfig], tuple[Any, Any]]
#: run_sequence's signature (tests pass a stand-in).
RunFn = Callable[..., Any]


class SlamSession:
    """Owns the SLAM thread. Every method is called from the viewer's threads (GUI
    callbacks, the update loop, the main thread) and returns quickly, except
    :meth:`stop` / :meth:`restart`, which wait up to ``join_timeout_s`` for the current
    frame to finish."""

    def __init__(self, cfg: GassidyConfig, open_source: OpenSource, out_dir: str | Path,
                 subscriber: Callable[[Any], None], *, thumbnail_width: int = 240, map_snapshots: bool = True,
                 run_fn: RunFn | None = None, start_paused: bool = False) -> None:
        self.base_cfg = cfg
        self.open_source = open_source
        self.out_dir = Path(out_dir)
        self.subscriber = subscriber
        self.thumbnail_width = int(thumbnail_width)
        self.map_snapshots = bool(map_snapshots)
        self._run_fn = run_fn
        self._start_paused = start_paused
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.control = RunControl(cfg)
        self.runs_started = 0
        self.error: str | None = None       # the last run's error message, shown in the status line
        self.summary: Any = None            # the last run's RunSummary
        #: Where the current run's objects come from (a SegmentationChoice, or None when the
        #: opener does not say): the viewer shows its warning as a banner.
        self.segmentation: Any = None
        #: "segmenting frame i / N" while the opener segments the sequence ahead of SLAM.
        self.preparing: str | None = None
        if hasattr(open_source, "progress"):
            open_source.progress = self._preparation_progress

    # ------------------------------------------------------------------ lifecycle

    def start(self, cfg: GassidyConfig | None = None) -> None:
        """Open the input and start a run in a new thread. Input errors (bad path, bad
        mask folder) raise GassidyError here, in the caller, before any thread exists."""
        cfg = cfg or self.base_cfg
        try:
            dataset, segmenter = self.open_source(cfg)
        finally:
            self.preparing = None
        self.segmentation = getattr(self.open_source, "choice", None)
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                if segmenter is not None:
                    segmenter.close()
                raise RuntimeError("SlamSession.start: a run is still going; stop() or restart() it first")
            self.control = RunControl(cfg)
            if self._start_paused and self.runs_started == 0:
                self.control.pause()
            self.error, self.summary = None, None
            self.runs_started += 1
            self._thread = threading.Thread(target=self._run, args=(dataset, segmenter, cfg, self.control),
                                            name=f"gassidy-slam-{self.runs_started}", daemon=True)
            self._thread.start()

    def _run(self, dataset, segmenter, cfg: GassidyConfig, control: RunControl) -> None:
        from gassidy_core.slam.pipeline import run_sequence

        bus = EventBus()
        bus.subscribe(self.subscriber)
        run = self._run_fn or run_sequence
        try:
            self.summary = run(dataset, segmenter, cfg, self.out_dir, bus=bus, progress=False, control=control,
                               thumbnail_width=self.thumbnail_width, map_snapshots=self.map_snapshots)
        except GassidyError as exc:
            self.error = str(exc)
            log.error("the run ended with an error: %s", exc)
        except Exception as exc:  # noqa: BLE001 - a core bug: show it, keep the viewer up
            self.error = f"{type(exc).__name__}: {exc}"
            log.exception("the run failed")
        finally:
            if segmenter is not None:
                try:
                    segmenter.close()
                except Exception:  # noqa: BLE001
                    log.exception("closing the segmenter failed")

    def _preparation_progress(self, done: int, total: int) -> None:
        self.preparing = f"segmenting frame {done} / {total}"

    def stop(self, join_timeout_s: float = 60.0) -> bool:
        """Ask the run to end after its current frame and wait for it (outputs closed by
        run_sequence). True when no run thread is left."""
        with self._lock:
            thread, control = self._thread, self.control
        control.stop()
        if thread is not None:
            thread.join(join_timeout_s)
            return not thread.is_alive()
        return True

    def restart(self, join_timeout_s: float = 60.0) -> GassidyConfig:
        """Stop the current run and start over from frame 0 with the current parameters
        (the run's config with every live change applied). Returns that config."""
        cfg = self.current_config()
        if not self.stop(join_timeout_s):
            raise RuntimeError(f"the current run did not stop within {join_timeout_s:.0f} s; restart refused")
        self.start(cfg)
        return cfg

    # ------------------------------------------------------------------ state

    @property
    def running(self) -> bool:
        with self._lock:
            return self._thread is not None and self._thread.is_alive()

    def join(self, timeout_s: float | None = None) -> None:
        with self._lock:
            thread = self._thread
        if thread is not None:
            thread.join(timeout_s)

    def current_config(self) -> GassidyConfig:
        return self.control.config or self.base_cfg

    # ------------------------------------------------------------------ controls

    def set_overrides(self, overrides: Iterable[str]) -> GassidyConfig:
        """Validate and queue live changes (from the next frame). Raises ConfigError, with
        a message for the GUI, when a key is not live or a value is out of range; nothing
        is applied then. After the run has ended the change applies to the next restart."""
        # After the run ended the change still lands in the control's config, which is
        # what restart() uses: the GUI says so.
        return self.control.set_overrides(list(overrides))

    def pause(self) -> None:
        self.control.pause()

    def resume(self) -> None:
        self.control.resume()

    def step(self, frames: int = 1) -> None:
        self.control.step(frames)
