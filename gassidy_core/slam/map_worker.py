"""Mapping off the tracking path (``mapping.threaded``): MonoGS's front-end / back-end split.

The worker owns the map that mapping optimises (the *master*). With ``threaded`` it runs
each keyframe's :meth:`~gassidy_core.slam.mapping.Mapper.add_keyframe` on its own thread
and publishes a copy of the master when done; the tracker keeps tracking on the copy it
has and takes the new one between frames (:class:`~gassidy_core.slam.system.SlamSystem`
decides when: as soon as it is ready, or at a fixed frame in the deterministic mode).
Without ``threaded`` every call runs inline on the caller's map, exactly the sequential
pipeline.

One job at a time: the tracker asks for no keyframe while one is being mapped (as MonoGS's
front end waits for its back end), so the keyframe rate follows what mapping can do.

Edits between keyframes (``mapping.prune_moved_on``: an excluded object's probation
Gaussians removed as soon as it moves on) name the Gaussians by uid, the ones the tracker
saw and judged: they reach the master before the next job, and the tracker re-applies
those issued after a job was submitted to that job's copy when it takes it. The Gaussians
that job added are not touched: nobody has judged them yet. (Pruning by object id instead
removed a stopped box's fresh probation copy on arrival, judged on the stale copy the
tracker still had, so the box could never come back.) Gaussians the tracker seeds between
keyframes (``mapping.fill_frames``) travel the same way, in the order issued: into the
master before the next job, and onto the copy of a job that was running when they were
issued, so the tracker keeps them when it takes that copy.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import torch
from torch import Tensor

from gassidy_core.config import LossConfig, MappingConfig
from gassidy_core.gaussians import GaussianMap
from gassidy_core.slam.mapping import Keyframe, Mapper, MappingStats
from gassidy_core.slam.threads import set_thread_team

log = logging.getLogger("gassidy.slam")


@dataclass
class MappingResult:
    """A finished keyframe job."""

    job: int                 # 0-based count of jobs (keyframes after the first)
    keyframe: Keyframe
    stats: MappingStats
    gmap: GaussianMap        # the master after the job (a copy when threaded)


@dataclass
class _Job:
    job: int
    keyframe: Keyframe
    excluded: set[int]
    edits: list[Tensor | GaussianMap]
    mapping_cfg: MappingConfig
    loss_cfg: LossConfig


def apply_map_edits(gmap: GaussianMap, edits: list[Tensor | GaussianMap]) -> int:
    """Apply the edits in order: uids [K] int64 remove the Gaussians with those uids (those
    still there), a GaussianMap is appended; returns how many were removed."""
    removed = 0
    for edit in edits:
        if isinstance(edit, GaussianMap):
            gmap.add(edit)
            continue
        mask = torch.isin(gmap.uids, edit)
        if bool(mask.any()):
            removed += gmap.prune(mask)
    return removed


class MapWorker:
    """Runs the mapper's jobs, inline or on its own thread.

    ``team_threads``: the OpenMP team of the mapping thread (threaded only);
    ``waiting_threads``: its team while the tracker waits for the job (the tracker's cores
    are idle then; 0 = ``team_threads``). The mapper picks the team up between its
    iterations; mapping's result does not depend on it (tested).
    """

    def __init__(self, mapper: Mapper, gmap: GaussianMap, threaded: bool, team_threads: int = 1,
                 waiting_threads: int = 0):
        self.mapper = mapper
        self.master = gmap
        self.threaded = bool(threaded)
        self.team_threads = int(team_threads)
        self.waiting_threads = int(waiting_threads) or self.team_threads
        self._tracker_waiting = False
        self.n_submitted = 0
        self._edits: list[tuple[int, Tensor | GaussianMap]] = []  # (jobs submitted when issued, uids or new)
        self._cond = threading.Condition()
        self._pending: _Job | None = None      # submitted, not yet finished
        self._done: MappingResult | None = None  # finished, not yet taken
        self._error: BaseException | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        if self.threaded:
            self._thread = threading.Thread(target=self._work, name="gassidy-mapping", daemon=True)
            self._thread.start()

    # ---------------------------------------------------------------- tracker side

    @property
    def running(self) -> bool:
        """The mapping thread is working on a job now (a finished job waiting to be taken
        leaves its cores free)."""
        with self._cond:
            return self._pending is not None

    def initialize(self, kf: Keyframe, mapping_cfg: MappingConfig,
                   loss_cfg: LossConfig) -> tuple[GaussianMap, MappingStats]:
        """The first keyframe, inline (there is nothing to track against before it)."""
        self.mapper.cfg, self.mapper.loss_cfg = mapping_cfg, loss_cfg
        stats = self.mapper.initialize(self.master, kf)
        return (self.master.clone() if self.threaded else self.master), stats

    def edit_prune(self, uids: Tensor) -> None:
        """Remove the Gaussians with these uids (of the tracker's copy) from the master
        before the next job; inline, at once."""
        uids = uids.detach().clone()
        if self.threaded:
            with self._cond:
                self._edits.append((self.n_submitted, uids))
        else:
            apply_map_edits(self.master, [uids])

    def edit_add(self, new: GaussianMap) -> None:
        """Append these Gaussians (seeded by the tracker) to the master before the next job;
        inline, at once (the tracker's map is the master). Threaded, the caller adds them
        to its own copy too."""
        if not len(new):
            return
        if self.threaded:
            with self._cond:
                self._edits.append((self.n_submitted, new.clone()))
        else:
            self.master.add(new)

    def submit(self, kf: Keyframe, excluded: set[int], mapping_cfg: MappingConfig,
               loss_cfg: LossConfig) -> MappingResult | None:
        """Map a keyframe. Inline: runs it and returns the result. Threaded: queues it and
        returns None (one job at a time: raises if one is still untaken)."""
        self.raise_error()
        job = self.n_submitted
        self.n_submitted += 1
        if not self.threaded:
            self.mapper.cfg, self.mapper.loss_cfg = mapping_cfg, loss_cfg
            stats = self.mapper.add_keyframe(self.master, kf, excluded)
            return MappingResult(job, kf, stats, self.master)
        with self._cond:
            if self._pending is not None or self._done is not None:
                raise RuntimeError("a mapping job is still running; take its result first")
            edits = [edit for issued, edit in self._edits if issued == job]
            self._pending = _Job(job, kf, set(excluded), edits, mapping_cfg, loss_cfg)
            self._cond.notify_all()
        return None

    def take(self, wait: bool) -> MappingResult | None:
        """The finished job's result (its copy of the map with the edits issued since it was
        submitted applied), or None when none is finished and ``wait`` is False (or none is
        pending at all)."""
        self.raise_error()
        if not self.threaded:
            return None
        with self._cond:
            self._tracker_waiting = wait
            while wait and self._done is None and self._pending is not None and self._error is None:
                self._cond.wait()
            self._tracker_waiting = False
            result, self._done = self._done, None
            if result is not None:
                self._edits = [(issued, edit) for issued, edit in self._edits if issued > result.job]
                later = [edit for _, edit in self._edits]
        self.raise_error()
        if result is not None:
            apply_map_edits(result.gmap, later)
        return result

    def wait_idle(self) -> MappingResult | None:
        """Wait until the job being mapped (if any) is finished, without taking it: the
        finished, untaken result (None if there is none). A benchmark timing two systems in
        turn uses it so that one system's frames do not share the cores with the other's
        mapping; inline, there is never a job to wait for."""
        with self._cond:
            while self._pending is not None and self._error is None:
                self._cond.wait()
            return self._done

    def raise_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError(f"mapping thread failed: {type(error).__name__}: {error}") from error

    def close(self) -> None:
        """Stop the thread (after the job it is running)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    # ---------------------------------------------------------------- mapping thread

    def _team(self) -> int:
        """The mapping thread's team now (read by the mapper between iterations)."""
        return self.waiting_threads if self._tracker_waiting else self.team_threads

    def _work(self) -> None:
        set_thread_team(self.team_threads)
        self.mapper.team = self._team
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._pending is None:
                    return
                job = self._pending
            try:
                apply_map_edits(self.master, job.edits)
                self.mapper.cfg, self.mapper.loss_cfg = job.mapping_cfg, job.loss_cfg
                stats = self.mapper.add_keyframe(self.master, job.keyframe, job.excluded)
                result = MappingResult(job.job, job.keyframe, stats, self.master.clone())
            except BaseException as exc:  # noqa: BLE001 - handed to the tracker thread
                log.exception("mapping of keyframe %d failed", job.keyframe.index)
                with self._cond:
                    self._error, self._pending = exc, None
                    self._cond.notify_all()
                return
            with self._cond:
                self._done, self._pending = result, None
                self._cond.notify_all()
