"""One `gassidy run` as an independent process, and the engines that run many.

    spec = RunSpec("synthetic/walking", out_dir="out/b/walking", frames=30, overrides=("data.width=160",))
    [result] = run_local([spec], jobs=1)
    result.metrics["trajectory"]["ate_rmse_cm"]

Every run is ``sys.executable -m app.cli run ...`` in a subprocess: its numbers are exactly
what the printed ``gassidy run`` command line gives, a crash of one run cannot take the
others down, and the same function runs unchanged as a Ray task on another machine.

Threads. The result of a run depends (in the last digits) on how many threads its
floating-point reductions were split over, so a run's thread count is part of its
recipe: ``RunSpec.threads`` sets ``OMP_NUM_THREADS`` (torch and the C++ kernel both read
it) and is printed in the command line. Runs in parallel get ``cores // jobs`` threads
each so that they do not oversubscribe the machine.
"""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from gassidy_core.slam.outputs import METRICS_FILE

__all__ = ["RunSpec", "RunResult", "execute", "run_local", "run_ray", "ray_unavailable_reason",
           "default_threads", "usable_cores", "ENGINES"]

ENGINES = ("local", "ray")
REPO_ROOT = Path(__file__).resolve().parents[2]  # so `-m app.cli` imports without `pip install -e`
_ERROR_TAIL = 4000  # characters of stderr kept with a failed run


@dataclass(frozen=True)
class RunSpec:
    """The arguments of one `gassidy run` (paths absolute, so the run can go anywhere)."""

    source: str                           # short name (synthetic/walking, tum/walk_xyz) or folder
    out_dir: str
    is_path: bool = False                 # ``source`` is a folder (--path), not a short name
    overrides: tuple[str, ...] = ()       # --set KEY=VALUE, in order
    baseline: bool = False
    frames: int | None = None
    config: str | None = None             # --config (None: the dataset's default)
    data_root: str | None = None
    masks: str | None = None
    seg_model: str | None = None
    threads: int | None = None            # OMP_NUM_THREADS of the run (None: inherit)
    tag: str = ""                         # what the caller calls it ("gassidy", "theta=0.99", ...)

    def cli_args(self) -> list[str]:
        """The arguments after ``gassidy``."""
        args = ["run", "--path" if self.is_path else "--dataset", self.source]
        if self.config:
            args += ["--config", self.config]
        for kv in self.overrides:
            args += ["--set", kv]
        if self.frames is not None:
            args += ["--frames", str(self.frames)]
        if self.baseline:
            args.append("--baseline")
        if self.data_root:
            args += ["--data-root", self.data_root]
        if self.masks:
            args += ["--masks", self.masks]
        if self.seg_model:
            args += ["--seg-model", self.seg_model]
        return args + ["--out", self.out_dir, "--quiet"]

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "app.cli", *self.cli_args()]

    def command_line(self) -> str:
        """What a user types to reproduce this run exactly."""
        env = f"OMP_NUM_THREADS={self.threads} " if self.threads else ""
        return env + "gassidy " + shlex.join(self.cli_args())


@dataclass
class RunResult:
    """How one run ended. ``metrics``: the ``metrics`` object of its metrics.json (None when
    the run wrote none); ``error``: the run's own message when it failed."""

    spec: RunSpec
    returncode: int
    wall_s: float
    metrics: dict[str, Any] | None = None
    n_frames: int | None = None
    error: str | None = None
    stderr_tail: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.returncode == 0 and self.error is None

def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_threads(jobs: int) -> int | None:
    """Threads per run for ``jobs`` parallel runs: all cores shared out; None for one job
    (the run keeps torch's own default, as a plain `gassidy run` would)."""
    if jobs <= 1:
        return None
    return max(1, usable_cores() // jobs)


def _error_line(stderr: str, returncode: int) -> str:
    """The run's own message: its 'gassidy run: error:' line, else the last line (a
    traceback's exception), else the exit code."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    for ln in reversed(lines):
        if ln.startswith("gassidy run: error:"):
            return ln[len("gassidy run: error:"):].strip()
    if returncode < 0:
        return f"killed by signal {-returncode}" + (f" (last output: {lines[-1]})" if lines else "")
    return lines[-1] if lines else f"exit code {returncode}"


def execute(spec: RunSpec, timeout_s: float | None = None) -> RunResult:
    """Run ``spec`` as a subprocess and read its metrics.json. Never raises for a failing
    run: the failure is in the result (exit code, message, stderr tail)."""
    metrics_file = Path(spec.out_dir) / METRICS_FILE
    if metrics_file.is_file():  # a failed rerun must not be credited with the last run's numbers
        metrics_file.unlink()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p)
    if spec.threads:
        env["OMP_NUM_THREADS"] = str(spec.threads)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(spec.argv(), capture_output=True, text=True, env=env, timeout=timeout_s)
        rc, stderr = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        return RunResult(spec, 124, time.perf_counter() - t0, error=f"timed out after {timeout_s:.0f} s",
                         stderr_tail=err[-_ERROR_TAIL:])
    except OSError as exc:
        return RunResult(spec, 127, time.perf_counter() - t0, error=f"cannot start {sys.executable}: {exc}")
    wall = time.perf_counter() - t0
    result = RunResult(spec, rc, wall, stderr_tail=stderr[-_ERROR_TAIL:] if rc else "")
    if metrics_file.is_file():
        try:
            doc = json.loads(metrics_file.read_text())
            result.metrics, result.n_frames = doc.get("metrics"), doc.get("n_frames")
            if doc.get("error"):
                result.error = str(doc["error"])
        except (OSError, ValueError) as exc:
            result.error = f"{metrics_file} is unreadable: {exc}"
    if rc != 0 and result.error is None:
        result.error = _error_line(stderr, rc)
    elif rc == 0 and result.metrics is None:
        result.error = f"the run exited 0 but wrote no {metrics_file}"
    return result


Progress = Callable[[int, int, RunResult], None]


def run_local(specs: Sequence[RunSpec], jobs: int = 1, progress: Progress | None = None,
              timeout_s: float | None = None) -> list[RunResult]:
    """Run ``specs`` with up to ``jobs`` at a time (threads only wait on the subprocesses).
    Results in the order of ``specs``; ``progress(done, total, result)`` after each."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    results: list[RunResult | None] = [None] * len(specs)
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(execute, s, timeout_s): i for i, s in enumerate(specs)}
        for done, fut in enumerate(as_completed(futures), 1):
            i = futures[fut]
            results[i] = fut.result()
            if progress is not None:
                progress(done, len(specs), results[i])
    return [r for r in results if r is not None]


def ray_unavailable_reason() -> str | None:
    """Why the Ray engine cannot run here, or None."""
    try:
        import ray  # noqa: F401
    except ImportError as exc:
        return f"ray is not importable ({exc}); install the extra: pip install -e '.[ray]'"
    return None


def run_ray(specs: Sequence[RunSpec], address: str | None = None, progress: Progress | None = None,
            timeout_s: float | None = None, num_cpus: int | None = None) -> list[RunResult]:
    """Submit every spec as a Ray task running :func:`execute` (the same subprocess).

    ``address``: an existing cluster ("auto", "ray://host:10001", "host:6379"); None starts
    a local Ray instance for this call and stops it afterwards. Each task asks for
    ``spec.threads`` CPUs (1 if unset), so Ray packs as many runs on a node as its cores
    allow. On a cluster every node needs this checkout installed (``pip install -e .``,
    or a Ray ``runtime_env``) and ``out_dir`` should be on a shared filesystem; the table
    needs none of that, since each task returns its metrics."""
    reason = ray_unavailable_reason()
    if reason:
        from gassidy_core.errors import GassidyError

        raise GassidyError(f"--engine ray: {reason}")
    import ray

    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=num_cpus or usable_cores(), **kwargs)
        started = True
    try:
        refs = {}
        for i, s in enumerate(specs):
            task = ray.remote(num_cpus=s.threads or 1, max_retries=0)(execute)
            refs[task.remote(s, timeout_s)] = i
        results: list[RunResult | None] = [None] * len(specs)
        pending, done_count = list(refs), 0
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            ref = ready[0]
            i = refs[ref]
            try:
                results[i] = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - a lost worker costs that point only
                results[i] = RunResult(specs[i], 1, 0.0, error=f"Ray task failed: {type(exc).__name__}: {exc}")
            done_count += 1
            if progress is not None:
                progress(done_count, len(specs), results[i])
        return [r for r in results if r is not None]
    finally:
        if started:
            ray.shutdown()
