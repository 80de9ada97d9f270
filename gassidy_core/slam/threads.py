"""How many OpenMP threads the SLAM threads use, frame by frame (``slam.threads``).

On a small machine the rasterizer's parallel regions are short (a few milliseconds at the
tracking resolution), so libgomp's threads spin between them instead of sleeping. That
is the fastest way to run alone, and the slowest beside another busy process: a thread
spins on a core the other process wants while its partner waits to be scheduled (measured
on 2 cores: a frame 5.6x its time alone beside one ``while True: pass``). Sleeping waits
(``OMP_WAIT_POLICY=PASSIVE``) cure that but cost 15-35 % alone (docs/performance.md,
"Beside other processes").

So the team size follows the machine. :class:`CpuShare` reads, between frames, how many
cores processes other than this one kept busy since the last look (``/proc/stat`` minus
this process's own ``/proc/self/stat``), and :class:`ThreadBudget` gives the tracking
thread the cores left over: with one core left it runs one thread, which never waits for
a descheduled partner. While mapping runs on its own thread (``mapping.threaded``) that
thread takes half the cores and the tracker the rest.

Tracking and mapping give the same result with any team size (tested), so this costs
no reproducibility: the mapping thread's team also grows to every core while the tracker
waits for it at a deterministic join. ``slam.threads`` > 0 fixes both instead; on systems
without ``/proc`` "auto" keeps every core the process may use.
"""
from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass

# Another process busy on at least this many cores on average (over the last frame) takes
# one core away from the tracker; below it (a browser tab redrawing, the prefetch thread's
# decoding, which is ours anyway) the tracker keeps every core.
BUSY_CORE = 0.5


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def set_thread_team(n: int) -> None:
    """Use ``n`` OpenMP threads for torch ops and the rasterizer *in the calling thread*
    (libgomp keeps the team size per thread; other threads keep theirs)."""
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


@contextmanager
def thread_team(n: int):
    """``set_thread_team(n)`` for the ``with`` block, the calling thread's team after it."""
    import torch

    before = torch.get_num_threads()
    set_thread_team(n)
    try:
        yield
    finally:
        set_thread_team(before)


def _read_proc() -> tuple[int, int] | None:
    """(busy jiffies of the whole machine, jiffies of this process), or None off Linux."""
    try:
        with open("/proc/stat", "rb") as f:
            fields = f.readline().split()
        with open("/proc/self/stat", "rb") as f:
            stat = f.read()
    except OSError:
        return None
    if not fields or fields[0] != b"cpu":
        return None
    values = [int(v) for v in fields[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)     # idle + iowait
    busy = sum(values[:8]) - idle                                  # user .. steal, not guest (in user)
    after_name = stat.rsplit(b")", 1)[1].split()                  # the command may contain spaces
    own = int(after_name[11]) + int(after_name[12])                # utime + stime, all threads
    return busy, own


@dataclass
class CpuShare:
    """Cores other processes kept busy between two calls of :meth:`others_busy`."""

    _last: tuple[float, int, int] | None = None
    available: bool = True

    def others_busy(self) -> float:
        """Average cores used by other processes since the previous call (0.0 on the first
        call, or where ``/proc`` cannot be read: then :attr:`available` turns False)."""
        now = time.monotonic()
        sample = _read_proc()
        if sample is None:
            self.available = False
            return 0.0
        busy, own = sample
        last, self._last = self._last, (now, busy, own)
        if last is None:
            return 0.0
        elapsed = now - last[0]
        if elapsed <= 0:
            return 0.0
        ticks = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        others = (busy - last[1]) - (own - last[2])
        return max(0.0, others / ticks / elapsed)


class ThreadBudget:
    """The tracking thread's team size for the next frame.

    ``fixed`` > 0: always that many. Otherwise the usable cores, less those ``reserved``
    for the mapping thread while it maps, less one per core other processes kept busy over
    the last frame (from ``BUSY_CORE`` of one), and never below one."""

    def __init__(self, fixed: int = 0, cores: int | None = None, share: CpuShare | None = None):
        self.fixed = int(fixed)
        self.cores = cores or usable_cores()
        self.share = share or CpuShare()

    def tracker_threads(self, reserved: int = 0) -> int:
        """``reserved``: cores another thread of this process needs now (mapping)."""
        if self.fixed > 0:
            return self.fixed
        others = self.share.others_busy()
        free = self.cores - reserved
        if others >= BUSY_CORE:
            free -= max(1, int(others + 1 - BUSY_CORE))
        return max(1, free)

