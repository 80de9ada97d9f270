"""How another thread steers a running sequence (the viewer's controls, docs/design.md §8).

Information leaves the core only as events (:mod:`gassidy_core.slam.events`); requests
come in only through a :class:`RunControl` handed to
:func:`gassidy_core.slam.pipeline.run_sequence`. Every method is thread-safe and returns
at once: the SLAM thread reads the requests between frames, so a change never lands in
the middle of a frame.

    control = RunControl()
    threading.Thread(target=run_sequence, args=(ds, seg, cfg, out), kwargs={"control": control}).start()
    control.set_overrides(["dynamics.theta=0.99"])   # validated now; used from the next frame
    control.pause(); control.step(); control.resume(); control.stop()

Config changes are validated against the run's current config when they are made, so a
bad value raises :class:`~gassidy_core.errors.ConfigError` in the caller (the GUI shows
it) and never reaches the SLAM thread.
"""
from __future__ import annotations

import threading
from typing import Iterable

from gassidy_core.config import GassidyConfig, apply_overrides, config_to_dict
from gassidy_core.errors import ConfigError

__all__ = ["RunControl", "LIVE_KEYS", "config_changes"]

#: Config keys that may change while a run goes on. Others (resolution, seeding factors,
#: the segmenter) shape state built at the start and need a restart.
LIVE_KEYS = frozenset({
    "dynamics.theta", "dynamics.aic_rule", "dynamics.static_frames_to_return",
    "loss.lambda_lo", "loss.lambda_up",
    "tracking.coarse_iters", "tracking.fine_max_iters", "tracking.motion_model",
    "data.stride",
})


class RunControl:
    """Pause / step / stop and live config changes for one run (see the module docstring).

    ``data.stride`` is applied by the run loop (it skips frames of the opened dataset),
    every other live key by :meth:`SlamSystem.apply_config`.
    """

    def __init__(self, cfg: GassidyConfig | None = None) -> None:
        self._cond = threading.Condition()
        self._cfg = cfg              # the config the next frame will use
        self._pending: GassidyConfig | None = None
        self._paused = False
        self._steps = 0              # frames allowed while paused
        self._stop = threading.Event()

    # -------------------------------------------------------------- the steering side

    @property
    def config(self) -> GassidyConfig | None:
        with self._cond:
            return self._pending or self._cfg

    def set_overrides(self, overrides: Iterable[str]) -> GassidyConfig:
        """Validate ``section.key=value`` strings against the current config and queue the
        result for the next frame. Raises ConfigError (nothing queued) when a key is not
        live or a value is out of range."""
        overrides = list(overrides)
        for text in overrides:
            key = text.split("=", 1)[0].strip()
            if key not in LIVE_KEYS:
                raise ConfigError(f"'{key}' cannot change during a run (live keys: {', '.join(sorted(LIVE_KEYS))}); "
                                  "restart the run with it instead")
        with self._cond:
            base = self._pending or self._cfg
        if base is None:
            raise ConfigError("the run has not started yet; no config to change")
        new = apply_overrides(base, overrides)   # raises ConfigError naming the key and range
        with self._cond:
            self._pending = new
            self._cond.notify_all()
        return new

    def pause(self) -> None:
        with self._cond:
            self._paused = True

    def resume(self) -> None:
        with self._cond:
            self._paused = False
            self._steps = 0
            self._cond.notify_all()

    def step(self, frames: int = 1) -> None:
        """While paused: let ``frames`` more frames through, then hold again."""
        with self._cond:
            self._paused = True
            self._steps += max(int(frames), 0)
            self._cond.notify_all()

    def stop(self) -> None:
        """End the run after the current frame (outputs are closed as for Ctrl-C)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()

    @property
    def paused(self) -> bool:
        with self._cond:
            return self._paused

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    # -------------------------------------------------------------- the SLAM-thread side

    def start(self, cfg: GassidyConfig) -> None:
        """The run's resolved config (called by run_sequence before the first frame)."""
        with self._cond:
            if self._cfg is None:
                self._cfg = cfg

    def take_config(self) -> GassidyConfig | None:
        """The config queued since the last call, or None when nothing changed."""
        with self._cond:
            new, self._pending = self._pending, None
            if new is not None:
                self._cfg = new
            return new

    def wait_for_frame(self, poll_s: float = 0.25) -> bool:
        """Block while paused (and no step is granted); False when the run should stop."""
        with self._cond:
            while self._paused and self._steps == 0 and not self._stop.is_set():
                self._cond.wait(poll_s)
            if self._stop.is_set():
                return False
            if self._paused:
                self._steps -= 1
            return True


def config_changes(old: GassidyConfig, new: GassidyConfig) -> list[str]:
    """``section.key=value`` for every key whose value differs, in config order."""
    a, b = config_to_dict(old), config_to_dict(new)
    return [f"{sec}.{key}={b[sec][key]}" for sec in b for key in b[sec] if a[sec][key] != b[sec][key]]
