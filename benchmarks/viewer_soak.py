"""The viewer on a long synthetic run with headless browser tabs coming and going
(figures: docs/performance.md).

    python benchmarks/viewer_soak.py --minutes 20 --tabs 3 --json docs/benchmarks/viewer_soak.json
    python benchmarks/viewer_soak.py --minutes 2 --tabs 2            # a quick look

The viewer runs in this process exactly as ``gassidy-viewer`` builds it (``build_parser`` /
``build_viewer``: the built-in synthetic/walking scene at its default 160x120, or whatever
``--set`` says), on a sequence long enough for the whole soak (``--frames``, default about
5 frames a second of soak; the run is stopped when the time is up). The Playwright driver
and Chromium are separate processes, so this process's resident memory (VmRSS) is the
server, the update thread and the SLAM core.

Phases (fractions of ``--minutes``):

- 0 - 15 %: no tab (``fps_without_tabs``, first part; the first frame, which pays for the
  start-up, is left out);
- 15 - 85 %: ``--tabs`` tabs of one headless Chromium, driven from one thread by a
  round-robin scheduler, each on its own staggered cycle: open the page (``reconnect`` time:
  ``goto`` -> the client is registered with the server -> the status line shows the run),
  scrub the frame slider to random processed frames, tick "follow live" again, change θ
  (within its range; applied or refused, both counted), stay, close the page (the server
  must drop the client), wait, open it again (``fps_with_tabs``);
- 85 - 100 %: no tab again (``fps_without_tabs``, second part; the map is larger by then,
  so the two parts bracket the tab phase).

fps = frames processed in a phase / the phase's wall time, from the core's events; also
the mean per-frame SLAM time (decisions.jsonl ``timing_ms.total``) per phase. Chromium
renders the splats with software WebGL (SwiftShader) on the same CPU cores, so
``fps_with_tabs`` includes the browser's cost on a small machine.

Memory: VmRSS every ``--sample-s`` seconds (``rss_series``, with the load average, the
history's size, threads, open files, connected clients). Warm-up = the first 20 % of the
run; ``rss_growth_mb`` = end - end of warm-up, ``rss_growth_total_mb`` = end - start.
The viewer's history grows by design (every frame's decisions and loss flows are kept;
thumbnails only for the last 300 / 5000 frames, see app/viewer/history.py), so the target
is on ``rss_growth_beyond_history_mb`` = ``rss_growth_mb`` - the history's own growth over
the same span (measured: thumbnail bytes + a deep size of the frame records).

Lost frames: frames the core processed (its RunSummary, and the events counted on the
way to the viewer) vs lines in ``trajectory.txt`` and records in ``decisions.jsonl``,
checked at every sample while running (the writer writes and fsyncs each frame before the
viewer sees it, so the files are never behind) and after the viewer closed.
``lost_frames = frames_processed - frames_written``.

Server exceptions: ERROR records (or records with a traceback) of any logger (gassidy,
viser, websockets, asyncio, ...), uncaught thread exceptions (``threading.excepthook``) and
unraisable exceptions (``sys.unraisablehook``); the log is written to ``server.log`` in the
work folder. Refused requests (a WARNING from the panels) are counted apart.

Exit code 0 when the targets hold (no lost frame, no server exception, growth beyond the
history <= 50 MB, every tab reconnect worked), 1 otherwise, 2 bad input / no browser.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import random
import re
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GROWTH_TARGET_MB = 50.0
WARMUP_FRACTION = 0.20
TABS_FROM, TABS_UNTIL = 0.15, 0.85
FRAME_LABEL = re.compile(r"^\s*frame\s*$")
STATUS_TEXT = re.compile(r"frame \d+ / \d+")


# ----------------------------------------------------------------------------- process facts


def rss_mb(pid: int | str = "self") -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (the Playwright driver, Chromium and its helpers)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
        except (OSError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of the live processes ``pids`` (a closed tab's renderer
    takes its seconds with it: a lower bound)."""
    tick, total = os.sysconf("SC_CLK_TCK"), 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
        except (OSError, ValueError, IndexError):
            continue
    return total / tick


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def open_fds() -> int:
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return -1


def count_lines(path: Path) -> int:
    """Complete lines (the writer emits each line, newline included, in one write)."""
    try:
        with open(path, "rb") as f:
            return f.read().count(b"\n")
    except OSError:
        return 0


def deep_size(obj, seen: set[int] | None = None) -> int:
    """Bytes of an object graph (numpy buffers, bytes, containers, dataclasses). A
    dataclass is walked through its fields, never ``vars()``: on Python 3.11+ that would
    build the instance's ``__dict__`` and so grow the very memory being measured."""
    import dataclasses

    import numpy as np

    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    size = sys.getsizeof(obj)
    if isinstance(obj, np.ndarray):
        return size if obj.base is None else size + obj.nbytes
    if isinstance(obj, (str, bytes, int, float, bool, type(None))):
        return size
    if isinstance(obj, dict):
        return size + sum(deep_size(k, seen) + deep_size(v, seen) for k, v in obj.items())
    if isinstance(obj, (list, tuple, set)):
        return size + sum(deep_size(v, seen) for v in obj)
    if dataclasses.is_dataclass(obj):
        names = [f.name for f in dataclasses.fields(obj)]
        # + the instance's value slots (an inline array of pointers on 3.11+)
        return size + 8 * len(names) + 32 + sum(deep_size(getattr(obj, n), seen) for n in names)
    return size


def history_bytes(history) -> tuple[int, int]:
    """(thumbnail bytes, whole FrameRecord bytes) of the viewer's history right now."""
    frames = list(history.frames)  # append-only list: a copy without the lock is consistent enough
    images = sum(f.image_bytes() for f in frames)
    seen: set[int] = set()
    return images, sum(deep_size(f, seen) for f in frames)


# ----------------------------------------------------------------------------- exception capture


class ServerLog(logging.Handler):
    """Counts exceptions and refusals in the server's log records; keeps the first few."""

    def __init__(self, path: Path) -> None:
        super().__init__(level=logging.INFO)
        self.file = open(path, "w", encoding="utf-8")
        self.lock_ = threading.Lock()
        self.exceptions: list[str] = []
        self.warnings: list[str] = []
        self.refusals = 0
        self.fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s [%(threadName)s]: %(message)s")

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.fmt.format(record)
        except Exception:  # noqa: BLE001
            text = f"{record.levelname} {record.name}: {record.msg!r}"
        with self.lock_:
            self.file.write(text + "\n")
            self.file.flush()
            if record.levelno >= logging.ERROR or record.exc_info:
                self.exceptions.append(text[:2000])
            elif record.levelno >= logging.WARNING:
                if "refused" in record.getMessage():
                    self.refusals += 1
                else:
                    self.warnings.append(text[:500])

    def add(self, text: str) -> None:
        with self.lock_:
            self.file.write(text + "\n")
            self.file.flush()
            self.exceptions.append(text[:2000])

    def close(self) -> None:
        with self.lock_:
            self.file.close()
        super().close()


def install_hooks(log: ServerLog):
    """Route uncaught thread / unraisable exceptions into ``log``; returns an undo function."""
    import traceback

    prev_thread, prev_unraisable = threading.excepthook, sys.unraisablehook

    def thread_hook(args):
        log.add(f"uncaught in thread {getattr(args.thread, 'name', '?')}: "
                + "".join(traceback.format_exception(args.exc_type, args.exc_value, args.exc_traceback)))
        prev_thread(args)

    def unraisable_hook(u):
        log.add(f"unraisable ({u.err_msg or 'exception ignored'} in {u.object!r}): "
                + "".join(traceback.format_exception(u.exc_type, u.exc_value, u.exc_traceback)))
        prev_unraisable(u)

    threading.excepthook, sys.unraisablehook = thread_hook, unraisable_hook

    def undo():
        threading.excepthook, sys.unraisablehook = prev_thread, prev_unraisable

    return undo


# ----------------------------------------------------------------------------- frame counting


class FrameCounter:
    """Wraps the session's event subscriber (the EventInbox): the perf_counter time of
    every FrameProcessed the core published, and the number of runs started."""

    def __init__(self, inner) -> None:
        from gassidy_core.slam.events import FrameProcessed, RunStarted

        self.inner, self._fp, self._rs = inner, FrameProcessed, RunStarted
        self.times: list[float] = []
        self.runs = 0

    def __call__(self, event) -> None:
        if isinstance(event, self._fp):
            self.times.append(time.perf_counter())
        elif isinstance(event, self._rs):
            self.runs += 1
        self.inner(event)

    @property
    def n(self) -> int:
        return len(self.times)

    def between(self, a: float, b: float) -> int:
        return sum(1 for t in self.times if a < t <= b)


# ----------------------------------------------------------------------------- sampling


class Sampler(threading.Thread):
    def __init__(self, viewer, counter: FrameCounter, out: Path, t0: float, period_s: float) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self.viewer, self.counter, self.out, self.t0, self.period_s = viewer, counter, out, t0, period_s
        self.samples: list[dict] = []
        self.live_gaps: list[dict] = []   # a sample where the files were behind the core
        self.stop_ = threading.Event()
        self.errors: list[str] = []

    def sample(self) -> dict:
        from gassidy_core.slam.outputs import DECISIONS_FILE, TRAJECTORY_FILE

        processed = self.counter.n                       # read first: the files are written before
        traj = max(count_lines(self.out / TRAJECTORY_FILE) - 1, 0)   # the header line
        dec = count_lines(self.out / DECISIONS_FILE)
        h = self.viewer.history
        img_b, hist_b = history_bytes(h)
        kids = descendants(os.getpid())
        browser_rss = sum(r for r in (rss_mb(p) for p in kids) if r)
        s = {"t_s": round(time.perf_counter() - self.t0, 2), "rss_mb": rss_mb(),
             "load1": round(os.getloadavg()[0], 2), "frames_processed": processed,
             "trajectory_lines": traj, "decisions_lines": dec, "history_frames": h.n_processed,
             "history_images_mb": round(img_b / 2**20, 3), "history_mb": round(hist_b / 2**20, 3),
             "n_gaussians": h.n_gaussians, "threads": threading.active_count(), "open_fds": open_fds(),
             "clients": len(self.viewer.server.get_clients()), "child_processes": len(kids),
             "browser_rss_mb": round(browser_rss, 1), "cpu_s": round(sum(os.times()[:2]), 2),
             "browser_cpu_s": round(cpu_s(kids), 2)}
        if min(traj, dec) < processed:
            self.live_gaps.append(s)
        return s

    def run(self) -> None:
        while True:
            try:
                self.samples.append(self.sample())
            except Exception as exc:  # noqa: BLE001 - a sampling hiccup must not end the soak
                self.errors.append(f"{type(exc).__name__}: {exc}")
            if self.stop_.wait(self.period_s):
                break


# ----------------------------------------------------------------------------- the tabs


def wait_until(pred, timeout_s: float, page=None, step_s: float = 0.1):
    deadline = time.perf_counter() + timeout_s
    while True:
        v = pred()
        if v or time.perf_counter() > deadline:
            return v
        if page is not None and not page.is_closed():
            page.wait_for_timeout(step_s * 1000)   # lets Playwright deliver its events
        else:
            time.sleep(step_s)


def number_box(page, label):
    """The number box of the viser input labelled ``label`` (a str, or a regex): a
    slider's companion box, or the input itself (tests/test_viewer_browser.py's trick)."""
    uuid = page.locator("label", has_text=label).first.get_attribute("for")
    target = page.locator(f'[id="{uuid}"]')
    if target.evaluate("e => e.tagName") == "INPUT":
        return target
    return target.locator("xpath=following-sibling::div//input").first


class Tab:
    """One tab's schedule: off -> (connect) -> on, a few actions -> (close) -> off ..."""

    def __init__(self, index: int, browser, viewer, url: str, stats: dict, first_at: float, stay_s: float,
                 off_s: float, action_s: float, timeout_s: float, rng: random.Random) -> None:
        self.i, self.browser, self.viewer, self.url, self.stats = index, browser, viewer, url, stats
        self.next_at, self.stay_s, self.off_s, self.action_s = first_at, stay_s, off_s, action_s
        self.timeout_s, self.rng = timeout_s, rng
        self.page = None
        self.client_id: int | None = None
        self.close_at = 0.0
        self.actions: list[str] = []
        self.cycles = 0
        self.thetas = [0.99, 0.995, 0.999, 0.98]

    # ---------------------------------------------------------------- steps

    def step(self, now: float) -> None:
        if self.page is None:
            self.connect()
        elif now >= self.close_at or not self.actions:
            self.disconnect()
        else:
            self.act(self.actions.pop(0))
            self.next_at = min(time.perf_counter() + self.action_s, self.close_at)

    def connect(self) -> None:
        from playwright.sync_api import Error as PwError

        server = self.viewer.server
        before = set(server.get_clients())
        t0 = time.perf_counter()
        rec = {"tab": self.i, "cycle": self.cycles, "t_s": round(t0 - self.stats["t0"], 2)}
        try:
            self.page = self.browser.new_page(viewport=self.stats["viewport"])
            self.page.goto(self.url, wait_until="domcontentloaded", timeout=self.timeout_s * 1000)
            new = wait_until(lambda: set(server.get_clients()) - before, self.timeout_s, self.page)
            t_client = time.perf_counter()
            if not new:
                raise TimeoutError(f"no new client registered within {self.timeout_s:.0f} s")
            self.client_id = min(new)
            self.page.get_by_text(STATUS_TEXT).first.wait_for(timeout=self.timeout_s * 1000)
            t_ready = time.perf_counter()
            rec.update(ok=True, client_s=round(t_client - t0, 3), ready_s=round(t_ready - t0, 3))
        except (PwError, TimeoutError) as exc:
            rec.update(ok=False, error=f"{type(exc).__name__}: {str(exc)[:300]}")
            self.stats["tab_errors"].append(rec["error"])
            self.stats["connects"].append(rec)
            self._close_page()
            self.next_at = time.perf_counter() + self.off_s
            return
        self.stats["connects"].append(rec)
        self.cycles += 1
        self.actions = self.plan()
        self.close_at = time.perf_counter() + self.stay_s
        self.next_at = time.perf_counter() + self.action_s

    def plan(self) -> list[str]:
        """This visit's actions; each visit starts one further along, so even a short
        visit with time for one action changes θ every other time."""
        acts = ["scrub", "theta", "follow", "scrub", "scrub", "theta", "follow"]
        k = (self.cycles - 1) % len(acts)
        acts = acts[k:] + acts[:k]
        n = max(int(self.stay_s // max(self.action_s, 1e-3)), 1)
        return (acts * (n // len(acts) + 1))[:n]

    def disconnect(self) -> None:
        if not getattr(self.viewer, "_follow", True):
            self.act("follow")   # leave the viewer following live, as the no-tab phases need
        cid = self.client_id
        t0 = time.perf_counter()
        self._close_page()
        gone = wait_until(lambda: cid not in self.viewer.server.get_clients(), self.timeout_s)
        self.stats["disconnects"].append({"tab": self.i, "t_s": round(t0 - self.stats["t0"], 2), "dropped": bool(gone),
                                          "drop_s": round(time.perf_counter() - t0, 3)})
        self.client_id = None
        self.next_at = time.perf_counter() + self.off_s

    def _close_page(self) -> None:
        if self.page is not None:
            try:
                self.page.close()
            except Exception as exc:  # noqa: BLE001
                self.stats["tab_errors"].append(f"close: {type(exc).__name__}: {exc}")
        self.page = None

    # ---------------------------------------------------------------- actions

    def act(self, what: str) -> None:
        from playwright.sync_api import Error as PwError

        a = self.stats["actions"].setdefault(what, {"ok": 0, "failed": 0, "refused": 0, "skipped": 0,
                                                     "seconds_max": 0.0, "seconds_total": 0.0})
        t0 = time.perf_counter()
        try:
            result = getattr(self, f"_{what}")()
        except (PwError, TimeoutError) as exc:
            result = "failed"
            self.stats["tab_errors"].append(f"tab {self.i} {what}: {type(exc).__name__}: {str(exc)[:300]}")
        a[result] += 1
        dt = time.perf_counter() - t0
        a["seconds_max"] = round(max(a["seconds_max"], dt), 3)
        a["seconds_total"] = round(a["seconds_total"] + dt, 3)

    def _scrub(self) -> str:
        v = self.viewer
        n = v.history.n_processed
        if n < 2:
            return "skipped"
        pos = self.rng.randrange(0, n - 1)
        if getattr(v, "_follow", False):
            # Untick "follow live" first: while following, the server moves the slider on
            # every frame, and a value typed meanwhile can merge with it ("14" + "2" = 142).
            self.page.get_by_text("follow live", exact=True).first.click(timeout=self.timeout_s * 1000)
            if not wait_until(lambda: not getattr(v, "_follow", True), self.timeout_s, self.page):
                return "failed"
        box = number_box(self.page, FRAME_LABEL)
        for _ in range(3):
            box.fill(str(pos), timeout=self.timeout_s * 1000)
            if box.input_value(timeout=self.timeout_s * 1000) == str(pos):
                break
            self.stats["fill_retries"] += 1
        box.press("Enter", timeout=self.timeout_s * 1000)
        ok = wait_until(lambda: getattr(v, "_shown", None) == pos and not getattr(v, "_follow", True),
                        self.timeout_s, self.page)
        if ok:   # the page shows that frame: the status line says so
            self.page.get_by_text(re.compile(r"showing frame \d+")).first.wait_for(timeout=self.timeout_s * 1000)
        return "ok" if ok else "failed"

    def _follow(self) -> str:
        v = self.viewer
        if getattr(v, "_follow", True):
            return "skipped"
        self.page.get_by_text("follow live", exact=True).first.click(timeout=self.timeout_s * 1000)
        return "ok" if wait_until(lambda: getattr(v, "_follow", False), self.timeout_s, self.page) else "failed"

    def _theta(self) -> str:
        from app.viewer.panels import THETA_LABEL

        s = self.viewer.session
        now = s.current_config().dynamics.theta
        value = self.rng.choice([t for t in self.thetas if t != now])
        refusals = self.stats["log"].refusals
        box = number_box(self.page, THETA_LABEL)
        for _ in range(3):
            box.fill(f"{value}", timeout=self.timeout_s * 1000)
            if box.input_value(timeout=self.timeout_s * 1000) == f"{value}":
                break
            self.stats["fill_retries"] += 1
        box.press("Enter", timeout=self.timeout_s * 1000)
        applied = wait_until(lambda: s.current_config().dynamics.theta == value
                             or self.stats["log"].refusals > refusals, self.timeout_s, self.page)
        if not applied:
            return "failed"
        if s.current_config().dynamics.theta == value:
            self.stats["theta_values"].append(value)
            return "ok"
        return "refused"


def drive_tabs(viewer, n_tabs: int, t_start: float, t_end: float, stats: dict, args) -> None:
    """All tabs from this one thread (Playwright's sync API is not thread-safe)."""
    from app.viewer.headless import chromium

    span = t_end - t_start
    cycle = args.cycle_s or min(max(span / 4.0, 20.0), 120.0)
    stay, off = 0.75 * cycle, 0.25 * cycle
    action = args.action_s or max(min(stay / 5.0, 20.0), 3.0)
    stats["schedule"] = {"cycle_s": cycle, "stay_s": stay, "off_s": off, "action_s": action}
    url = f"http://127.0.0.1:{viewer.port}"
    rng = random.Random(args.seed)
    wait_until(lambda: time.perf_counter() >= t_start, t_start - time.perf_counter() + 1, step_s=0.5)
    with chromium() as browser:
        stats["browser_version"] = browser.version
        tabs = [Tab(i, browser, viewer, url, stats, t_start + i * cycle / max(n_tabs, 1), stay, off, action,
                    args.tab_timeout_s, rng) for i in range(n_tabs)]
        while True:
            now = time.perf_counter()
            if now >= t_end or not viewer.session.running:
                break
            tab = min(tabs, key=lambda t: t.next_at)
            if tab.next_at > now:
                idle = min(tab.next_at - now, 0.5, t_end - now)
                open_page = next((t.page for t in tabs if t.page is not None), None)
                if open_page is not None:
                    open_page.wait_for_timeout(idle * 1000)
                else:
                    time.sleep(idle)
                continue
            try:
                tab.step(now)
            except Exception as exc:  # noqa: BLE001 - a driver surprise: note it, go on with the soak
                stats["tab_errors"].append(f"tab {tab.i} step: {type(exc).__name__}: {str(exc)[:300]}")
                tab._close_page()
                tab.client_id, tab.next_at = None, time.perf_counter() + tab.off_s
        for t in tabs:
            if t.page is not None:
                t.disconnect()
    stats["clients_after_tabs"] = len(viewer.server.get_clients())


# ----------------------------------------------------------------------------- the run


def viewer_argv(args, out: Path) -> list[str]:
    frames = args.frames or max(300, int(args.minutes * 60 * 5))
    argv = ["--out", str(out), "--port", "0", "--frames", str(frames)]
    for kv in args.overrides:
        argv += ["--set", kv]
    return argv


def fps_between(counter: FrameCounter, a: float, b: float) -> float | None:
    return counter.between(a, b) / (b - a) if b > a else None


def ms_between(counter: FrameCounter, records: list[dict], a: float, b: float) -> float | None:
    """Mean SLAM time per frame (decisions ``timing_ms.total``) of the frames published in [a, b)."""
    ms = [r.get("timing_ms", {}).get("total") for r, t in zip(records, counter.times) if a < t <= b]
    ms = [m for m in ms if isinstance(m, (int, float))]
    return statistics.mean(ms) if ms else None


def soak(args) -> dict:
    """Run the soak for parsed arguments; returns the result dict (the JSON)."""
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gassidy_viewer_soak_"))
    work.mkdir(parents=True, exist_ok=True)
    out = work / "run"
    log = ServerLog(work / "server.log")
    root, core = logging.getLogger(), logging.getLogger("gassidy")
    levels = root.level, core.level
    root.addHandler(log)
    if root.level > logging.WARNING or root.level == logging.NOTSET:
        root.setLevel(logging.WARNING)
    core.setLevel(logging.INFO)   # as gassidy-viewer does
    undo_hooks = install_hooks(log)
    try:
        return _soak(args, work, out, log, rss_before=rss_mb())
    finally:
        undo_hooks()
        root.removeHandler(log)
        log.close()
        root.setLevel(levels[0])
        core.setLevel(levels[1])


def _soak(args, work: Path, out: Path, log: ServerLog, rss_before: float | None) -> dict:
    from app.viewer.cli import build_parser, build_viewer
    from app.viewer.history import IMAGE_FRAMES, MASK_FRAMES
    from gassidy_core.slam.outputs import DECISIONS_FILE, TRAJECTORY_FILE, read_decisions, read_trajectory_lines

    t_begin = time.perf_counter()
    viewer = build_viewer(build_parser().parse_args(viewer_argv(args, out)))
    counter = FrameCounter(viewer.session.subscriber)
    viewer.session.subscriber = counter
    viewer.start()
    t_launch = time.perf_counter()
    w, h = (int(v) for v in args.viewport.lower().split("x"))
    stats: dict = {"connects": [], "disconnects": [], "actions": {}, "tab_errors": [], "log": log,
                   "theta_values": [], "viewport": {"width": w, "height": h}, "fill_retries": 0}
    sampler = Sampler(viewer, counter, out, t_launch, args.sample_s)
    sampler.start()
    print(f"viewer_soak: {args.minutes:g} min, {args.tabs} tab(s), viewer on port {viewer.port}, work folder {work}",
          flush=True)
    # The clock starts at the first processed frame: loading torch, building the CPU
    # rasterizer and the first map are start-up, not soak.
    wait_until(lambda: counter.n > 0 or not viewer.session.running, args.startup_timeout_s, step_s=0.2)
    if counter.n == 0:
        sampler.stop_.set()
        viewer.close()
        raise RuntimeError(f"no frame processed within {args.startup_timeout_s:.0f} s of the start "
                           f"(session error: {viewer.session.error})")
    t0 = counter.times[0]
    stats["t0"] = t_launch
    total_s = args.minutes * 60.0
    t_tabs0, t_tabs1, t_end = t0 + TABS_FROM * total_s, t0 + TABS_UNTIL * total_s, t0 + total_s
    t_warm = t0 + WARMUP_FRACTION * total_s
    t_tabs_closed = t_tabs1
    run_ended_early = False
    try:
        if args.tabs > 0:
            drive_tabs(viewer, args.tabs, t_tabs0, t_tabs1, stats, args)
            t_tabs_closed = time.perf_counter()
        last_print = 0.0
        while time.perf_counter() < t_end:
            if not viewer.session.running:
                run_ended_early = True
                break
            time.sleep(0.5)
            if time.perf_counter() - last_print > 60:
                last_print = time.perf_counter()
                s = sampler.samples[-1] if sampler.samples else {}
                print(f"  t={s.get('t_s', 0):.0f}s frames={s.get('frames_processed')} rss={s.get('rss_mb', 0):.0f}MB "
                      f"load={s.get('load1')}", flush=True)
        t_stop = time.perf_counter()
        final_live = sampler.sample()   # the last sample with the viewer still up
        sampler.samples.append(final_live)
    finally:
        sampler.stop_.set()
        sampler.join(30)
        viewer.close()
    t_closed = time.perf_counter()
    rss_closed = rss_mb()

    summary = viewer.session.summary
    frames_processed = summary.n_frames if summary is not None else counter.n
    traj = read_trajectory_lines(out / TRAJECTORY_FILE)
    dec = read_decisions(out / DECISIONS_FILE)
    frames_written = min(len(traj.records), len(dec.records))
    dec_frames = [r.get("frame") for r in dec.records]
    contiguous = dec_frames == list(range(len(dec_frames)))
    stamps_match = all(abs(a[0] - b.get("timestamp", float("nan"))) < 1e-5 for a, b in zip(traj.records, dec.records))
    theta_changes = [r["frame"] for r in dec.records if any(p.startswith("dynamics.theta=")
                                                            for p in r.get("params_changed", []))]

    # fps per phase, from the core's own event times; the first frame (start-up) left out.
    a0 = t0
    fps_a = fps_between(counter, a0, t_tabs0)
    fps_b = fps_between(counter, t_tabs0, t_tabs_closed) if args.tabs else None
    fps_c = fps_between(counter, t_tabs_closed, t_stop)
    n_without = counter.between(a0, t_tabs0) + counter.between(t_tabs_closed, t_stop)
    s_without = max(t_tabs0 - a0, 0) + max(t_stop - t_tabs_closed, 0)
    if not args.tabs:   # no tab at all: the whole run is "without tabs"
        n_without, s_without = counter.between(a0, t_stop), t_stop - a0
    fps_without = n_without / s_without if s_without > 0 else None
    records = dec.records
    ms_a, ms_b, ms_c = (ms_between(counter, records, a, b) for a, b in
                        ((a0, t_tabs0), (t_tabs0, t_tabs_closed), (t_tabs_closed, t_stop)))

    # memory
    samples = sampler.samples
    warm = next((s for s in samples if s["t_s"] >= t_warm - t_launch), samples[-1])
    start = next((s for s in samples if s["t_s"] >= t0 - t_launch), samples[-1])   # the first frame is in
    launch, end = samples[0], final_live
    after = [s for s in samples if s["t_s"] >= warm["t_s"]]
    slope = None
    if len(after) >= 3:
        xs, ys = [s["t_s"] / 60 for s in after], [s["rss_mb"] for s in after]
        mx, my = statistics.mean(xs), statistics.mean(ys)
        den = sum((x - mx) ** 2 for x in xs)
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / den if den else None
    rss_growth = end["rss_mb"] - warm["rss_mb"]
    hist_growth = end["history_mb"] - warm["history_mb"]
    hist_end_frames = max(end["history_frames"], 1)
    per_frame_record = (end["history_mb"] - end["history_images_mb"]) * 2**20 / hist_end_frames

    def cores_used(a: float, b: float) -> dict | None:
        """CPU cores busy on average in [a, b]: this process, and the browser (live processes)."""
        inside = [s for s in samples if a - t_launch <= s["t_s"] <= b - t_launch]
        if len(inside) < 2 or inside[-1]["t_s"] <= inside[0]["t_s"]:
            return None
        dt = inside[-1]["t_s"] - inside[0]["t_s"]
        return {"server_and_slam": r((inside[-1]["cpu_s"] - inside[0]["cpu_s"]) / dt, 2),
                "browser": r(max(inside[-1]["browser_cpu_s"] - inside[0]["browser_cpu_s"], 0.0) / dt, 2),
                "load1_mean": r(statistics.mean(s["load1"] for s in inside), 2)}

    connects = stats["connects"]
    ok_connects = [c for c in connects if c.get("ok")]
    reconnects = [c for c in ok_connects if c["cycle"] > 0]
    ready = [c["ready_s"] for c in ok_connects]
    exceptions = list(log.exceptions)
    if summary is None and viewer.session.error:
        exceptions.append(f"session error: {viewer.session.error}")
    loads = [s["load1"] for s in samples]

    def r(x, nd=3):
        return None if x is None else round(x, nd)

    result = {
        "frames_processed": frames_processed,
        "frames_written": frames_written,
        "lost_frames": frames_processed - frames_written,
        "rss_mb_start": r(start["rss_mb"], 1),
        "rss_mb_end": r(end["rss_mb"], 1),
        "rss_growth_mb": r(rss_growth, 1),
        "server_exceptions": len(exceptions),
        "fps_with_tabs": r(fps_b),
        "fps_without_tabs": r(fps_without),
        # ------------------------------------------------------------------ details
        "minutes": args.minutes, "tabs": args.tabs,
        "frames": {"events_counted": counter.n, "history_frames": viewer.history.n_processed,
                   "trajectory_lines": len(traj.records), "decisions_records": len(dec.records),
                   "torn_lines": [x for x in (traj.torn_line, dec.torn_line) if x],
                   "decisions_frames_contiguous": contiguous, "timestamps_match": stamps_match,
                   "runs_started": counter.runs, "run_interrupted_by_soak": bool(summary and summary.interrupted),
                   "run_ended_before_time": run_ended_early, "sequence_frames": viewer.history.info.n_frames,
                   "live_checks": len(samples), "live_checks_files_behind": len(sampler.live_gaps),
                   "theta_changes_in_decisions": len(theta_changes)},
        "fps": {"without_tabs_start": r(fps_a), "with_tabs": r(fps_b), "without_tabs_end": r(fps_c),
                "without_tabs": r(fps_without),
                "slam_ms_per_frame": {"without_tabs_start": r(ms_a, 1), "with_tabs": r(ms_b, 1),
                                      "without_tabs_end": r(ms_c, 1)},
                "cpu_cores_used": {"without_tabs_start": cores_used(a0, t_tabs0),
                                   "with_tabs": cores_used(t_tabs0, t_tabs_closed),
                                   "without_tabs_end": cores_used(t_tabs_closed, t_stop)},
                "phases_s": {"without_tabs_start": r(t_tabs0 - a0, 1), "with_tabs": r(t_tabs_closed - t_tabs0, 1),
                             "without_tabs_end": r(t_stop - t_tabs_closed, 1)}},
        "memory": {"rss_mb_before_viewer": r(rss_before, 1), "rss_mb_at_launch": r(launch["rss_mb"], 1),
                   "startup_s": r(t0 - t_launch, 1), "rss_mb_start": r(start["rss_mb"], 1),
                   "rss_mb_warm": r(warm["rss_mb"], 1), "warmup_s": r(warm["t_s"], 1),
                   "rss_mb_end": r(end["rss_mb"], 1), "rss_mb_max": r(max(s["rss_mb"] for s in samples), 1),
                   "rss_mb_after_close": r(rss_closed, 1),
                   "rss_growth_mb": r(rss_growth, 1), "rss_growth_total_mb": r(end["rss_mb"] - start["rss_mb"], 1),
                   "rss_slope_mb_per_min_after_warmup": r(slope, 2),
                   "history_growth_mb": r(hist_growth, 2),
                   "rss_growth_beyond_history_mb": r(rss_growth - hist_growth, 1),
                   "n_gaussians_warm": warm["n_gaussians"], "n_gaussians_end": end["n_gaussians"],
                   "threads_warm": warm["threads"], "threads_end": end["threads"],
                   "open_fds_warm": warm["open_fds"], "open_fds_end": end["open_fds"]},
        "history_bound": {
            "image_frames": IMAGE_FRAMES, "mask_frames": MASK_FRAMES,
            "documented": "every frame's record (pose, decisions, loss flows: about 1.6 KB + 0.45 KB per object "
                          "as Python objects) for the whole run; mask PNG (0.5-3 KB) for the last mask_frames "
                          "frames; RGB / rendered / depth JPEG (5-15 KB each) for the last image_frames frames: "
                          "'at most about 15 MB of thumbnails' (app/viewer/history.py)",
            "worst_case_thumbnail_mb": round((IMAGE_FRAMES * 3 * 15e3 + MASK_FRAMES * 3e3) / 2**20, 1),
            "history_frames_end": end["history_frames"], "history_mb_end": end["history_mb"],
            "history_images_mb_end": end["history_images_mb"],
            "record_bytes_per_frame_measured": round(per_frame_record),
            "thumbnail_bytes_per_frame_measured": round(end["history_images_mb"] * 2**20
                                                        / min(hist_end_frames, IMAGE_FRAMES)),
        },
        "tabs_detail": {"connects": len(ok_connects), "reconnects": len(reconnects),
                        "failed_connects": len(connects) - len(ok_connects),
                        "reconnect_ready_s": {"median": r(statistics.median(ready)) if ready else None,
                                              "max": r(max(ready)) if ready else None,
                                              "min": r(min(ready)) if ready else None},
                        "client_registered_s_median": r(statistics.median([c["client_s"] for c in ok_connects]))
                        if ok_connects else None,
                        "disconnects": len(stats["disconnects"]),
                        "disconnects_not_dropped": sum(1 for d in stats["disconnects"] if not d["dropped"]),
                        "drop_s_max": r(max((d["drop_s"] for d in stats["disconnects"]), default=None)),
                        "clients_after_tabs": stats.get("clients_after_tabs"),
                        "actions": stats["actions"], "theta_values_applied": stats["theta_values"],
                        "tab_errors": stats["tab_errors"][:20], "n_tab_errors": len(stats["tab_errors"]),
                        "schedule": stats.get("schedule"), "browser": stats.get("browser_version"),
                        "viewport": args.viewport, "fill_retries": stats["fill_retries"],
                        "connect_log": connects, "disconnect_log": stats["disconnects"]},
        "server_log": {"path": str(work / "server.log"), "exceptions": exceptions[:20],
                       "refusals": log.refusals, "warnings": len(log.warnings), "first_warnings": log.warnings[:10],
                       "sampler_errors": sampler.errors},
        "machine": {"cpu": cpu_model(), "cores": len(os.sched_getaffinity(0)),
                    "python": platform.python_version(), "load1_mean": r(statistics.mean(loads), 2) if loads else None,
                    "load1_max": max(loads) if loads else None, "loadavg_at_end": os.getloadavg()},
        "settings": {"argv": viewer_argv(args, out),
                     "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}, "sample_s": args.sample_s, "warmup_fraction": WARMUP_FRACTION,
                     "tabs_from": TABS_FROM, "tabs_until": TABS_UNTIL, "work": str(work),
                     "elapsed_s": r(t_closed - t_begin, 1)},
        "rss_series": samples,
    }
    result["targets"] = {
        "zero_lost_frames": result["lost_frames"] == 0 and contiguous and not sampler.live_gaps,
        "no_server_exception": result["server_exceptions"] == 0,
        "memory_flat": (rss_growth - hist_growth) <= GROWTH_TARGET_MB,
        "tabs_reconnected": args.tabs == 0 or (len(reconnects) > 0 and len(connects) == len(ok_connects)
                                              and stats.get("clients_after_tabs") == 0),
    }
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=20.0, help="soak length (default 20)")
    p.add_argument("--tabs", type=int, default=3, help="headless browser tabs (default 3; 0: none)")
    p.add_argument("--json", type=Path, default=None, help="write the result here")
    p.add_argument("--frames", type=int, default=0,
                   help="length of the synthetic sequence (default: 5 per second of soak, at least 300)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config overrides, as for gassidy-viewer")
    p.add_argument("--out", default=None, help="work folder (run outputs, server.log); default a temp folder")
    p.add_argument("--sample-s", type=float, default=5.0, help="memory sampling period (default 5 s)")
    p.add_argument("--cycle-s", type=float, default=0.0,
                   help="a tab's connect-stay-close-wait cycle (default: a quarter of the tab phase, 20-120 s)")
    p.add_argument("--action-s", type=float, default=0.0, help="seconds between a tab's actions (default: auto)")
    p.add_argument("--tab-timeout-s", type=float, default=60.0, help="limit for one page operation (default 60)")
    p.add_argument("--startup-timeout-s", type=float, default=600.0,
                   help="limit for the first frame (torch, the CPU rasterizer; default 600)")
    p.add_argument("--viewport", default="1280x800", metavar="WxH", help="tab size (default 1280x800)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.minutes <= 0 or args.tabs < 0:
        p.error("--minutes must be > 0 and --tabs >= 0")
    if args.tabs:
        from app.viewer.headless import missing_reason

        if missing_reason():
            print(f"viewer_soak: {missing_reason()}", file=sys.stderr)
            return 2
    res = soak(args)
    m, t = res["memory"], res["tabs_detail"]
    print(f"# {res['machine']['cpu']}, {res['machine']['cores']} cores, load1 mean {res['machine']['load1_mean']} "
          f"(max {res['machine']['load1_max']})")
    print(f"frames: processed {res['frames_processed']}, written {res['frames_written']}, lost {res['lost_frames']}")
    print(f"fps: without tabs {res['fps_without_tabs']} (start {res['fps']['without_tabs_start']}, end "
          f"{res['fps']['without_tabs_end']}), with {res['tabs']} tabs {res['fps_with_tabs']}")
    print(f"RSS MB: start {res['rss_mb_start']}, warm {m['rss_mb_warm']}, end {res['rss_mb_end']}, max "
          f"{m['rss_mb_max']}; growth after warm-up {res['rss_growth_mb']} (history {m['history_growth_mb']}, "
          f"beyond it {m['rss_growth_beyond_history_mb']}); slope {m['rss_slope_mb_per_min_after_warmup']} MB/min")
    print(f"tabs: {t['connects']} connects ({t['reconnects']} reconnects, {t['failed_connects']} failed), ready in "
          f"median {t['reconnect_ready_s']['median']} s / max {t['reconnect_ready_s']['max']} s; actions "
          f"{t['actions']}; tab errors {t['n_tab_errors']}; clients left {t['clients_after_tabs']}")
    print(f"server exceptions: {res['server_exceptions']}, refusals {res['server_log']['refusals']}; "
          f"targets {res['targets']}")
    for e in res["server_log"]["exceptions"][:3]:
        print("  " + e.splitlines()[0][:300])
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1, default=str) + "\n")
        print(f"wrote {args.json}")
    return 0 if all(res["targets"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
