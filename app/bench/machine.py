"""Where and from what a benchmark ran: CPU, cores, torch, the renderer backend, git.

``benchmarks/*.py`` and `gassidy bench` / `gassidy sweep` describe their machine with the
same function, so records from either compare.
"""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Any, Sequence

__all__ = ["cpu_model", "machine_info", "git_info", "kernel_speed_ms"]

REPO_ROOT = Path(__file__).resolve().parents[2]


def cpu_model() -> str:
    """The CPU's marketing name (/proc/cpuinfo on Linux), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _cpu_flags() -> list[str]:
    """The vector extensions the C++ kernel can use (they explain most speed differences)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    flags = next((ln.split(":", 1)[1].split() for ln in text.splitlines() if ln.startswith("flags")), [])
    return [f for f in ("avx2", "fma", "avx512f") if f in flags]


def machine_info(render_backend: str = "auto") -> dict[str, Any]:
    """CPU, cores, memory, OS, Python, torch (version, threads, CUDA) and the renderer
    backend ``render_backend`` resolves to on this machine's default device (loading the
    C++ kernel if needed; its build is cached)."""
    import torch

    from app.bench.runs import usable_cores

    info: dict[str, Any] = {
        "cpu": cpu_model(),
        "cpu_flags": _cpu_flags(),
        "logical_cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "memory_gb": _memory_gb(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "omp_num_threads_env": os.environ.get("OMP_NUM_THREADS"),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    try:
        from gassidy_core.render import resolve_backend

        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        info["render_backend"] = resolve_backend(render_backend, device)
    except Exception as exc:  # noqa: BLE001 - the report still says what it could not find
        info["render_backend"] = f"unknown ({type(exc).__name__}: {exc})"
    return info


def kernel_speed_ms(n: int = 13000, threads: int = 2, iters: int = 40) -> float | None:
    """How fast this machine is right now: the median ms of one tracking-style iteration
    (the CPU kernel's forward and pose-only backward) on a fixed seeded scene of ``n``
    Gaussians at 160x120 on ``threads`` threads, the crowd slice's map size and tracking
    resolution. The 2-core cloud machines Gassidy is measured on ran the same code up to
    twice as fast in one hour as in another, so speed records carry this figure, taken before and
    after the run: fps compare only between runs of similar calibration. None without the
    kernel."""
    import statistics
    import time

    import torch

    from gassidy_core.camera import Intrinsics
    from gassidy_core.render.cpu_backend import PoseOnlyRender, world_table
    from gassidy_core.render.model import RenderSettings
    from gassidy_core.slam.threads import thread_team

    try:
        intr = Intrinsics(fx=133.9, fy=134.8, cx=80.0, cy=61.9, width=160, height=120)
        g = torch.Generator().manual_seed(0)
        z = 1.5 + 2.5 * torch.rand(n, generator=g)
        u, v = torch.rand(n, generator=g) * intr.width, torch.rand(n, generator=g) * intr.height
        params = (torch.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1),
                  torch.randn(n, 4, generator=g), -4.2 + 0.35 * torch.randn(n, 3, generator=g),
                  torch.rand(n, 3, generator=g), 0.5 * torch.randn(n, generator=g) + 0.5)
        params = tuple(t.contiguous() for t in params)
        grads = (torch.randn(120, 160, 3, generator=g), torch.randn(120, 160, generator=g),
                 torch.randn(120, 160, generator=g))
        world, view = world_table(params), torch.eye(4)
        times = []
        with thread_team(threads):
            for k in range(iters + 5):
                t0 = time.perf_counter()
                r = PoseOnlyRender(params, view, intr, RenderSettings(), world=world, counts=False)
                r.viewmat_gradient(*grads)
                if k >= 5:
                    times.append((time.perf_counter() - t0) * 1e3)
        return round(statistics.median(times), 3)
    except RuntimeError:   # no kernel on this machine
        return None


def _memory_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 1024 ** 2, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def git_info(repo: str | Path = REPO_ROOT, *, outputs: Sequence[str | Path] = ()) -> dict[str, Any]:
    """{"commit", "dirty", "changed"}: HEAD and the tracked files that differ from it
    (untracked files such as outputs do not make a checkout dirty). commit None outside a
    git checkout or without git.

    ``outputs``: files or folders the caller itself writes (a bench's report folder, the
    results page and its plots). A change there says nothing about the code that ran, so
    it does not make the checkout dirty; such files are listed under "outputs_changed"."""

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True,
                              timeout=30).stdout

    try:
        commit = git("rev-parse", "HEAD").strip()
        status = git("status", "--porcelain", "--untracked-files=no").splitlines()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "changed": [],
                "note": f"{repo} is not a git checkout (or git is absent)"}
    changed = [ln[3:].split(" -> ")[-1] for ln in status if ln.strip()]
    mine = _within(changed, repo, outputs)
    info: dict[str, Any] = {"commit": commit, "dirty": len(changed) > len(mine),
                            "changed": [c for c in changed if c not in mine][:50]}
    if mine:
        info["outputs_changed"] = mine[:50]
    return info


def _within(changed: Sequence[str], repo: str | Path, outputs: Sequence[str | Path]) -> list[str]:
    """The entries of ``changed`` (paths relative to ``repo``) at or under one of ``outputs``."""
    root = Path(repo).resolve()
    inside = []
    for o in outputs:
        try:
            rel = Path(o).expanduser().resolve().relative_to(root).as_posix()
        except ValueError:   # outside the checkout: nothing tracked there
            continue
        if rel != ".":       # the whole checkout is no output folder
            inside.append(rel)
    return [c for c in changed if any(c == o or c.startswith(o + "/") for o in inside)]
