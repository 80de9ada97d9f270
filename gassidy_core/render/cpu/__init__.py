"""The compiled CPU kernels, built on first use and cached: the rasterizer
(rasterizer.cpp, which also holds the Python bindings) and the per-pixel-set loss sums of
tracking (segment_losses.cpp).

Built with ``torch.utils.cpp_extension.load`` (ninja) into torch's extension cache
(``TORCH_EXTENSIONS_DIR``, else torch's default root). The build is specialised to this CPU
(``-march=native``), so the cache key includes a hash of the CPU's feature flags: a home
directory shared by different machines never loads a binary built for another instruction
set. The key also holds the Python and torch versions and the sources' folder, so two
checkouts (or two environments) on one machine each keep their own build instead of
rebuilding each other's in turn.

A build holds a ``lock`` file in its folder while it compiles; one that was killed leaves
it behind, and torch then waits for it without a word. :func:`load_extension` says so,
naming the file, before it waits.
"""
from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import sys
import threading
from pathlib import Path

log = logging.getLogger("gassidy.render")

_SOURCES = tuple(Path(__file__).with_name(n) for n in ("rasterizer.cpp", "segment_losses.cpp"))
_lock = threading.Lock()
_module = None
_error: str | None = None


def _build_tag() -> str:
    """The build's cache key: the CPU's feature flags, the Python and torch versions, the
    sources' folder and their contents."""
    flags = platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags += line
                break
    except OSError:
        pass
    import torch

    where = f"{sys.version_info[0]}.{sys.version_info[1]} {torch.__version__} {_SOURCES[0].parent.resolve()}"
    digest = hashlib.sha1(flags.encode() + where.encode() + b"".join(p.read_bytes() for p in _SOURCES))
    return digest.hexdigest()[:10]


def extension_name() -> str:
    """The extension's name, which is also its build folder's: one per build key."""
    return f"gassidy_cpu_raster_{_build_tag()}"


def build_directory(name: str) -> Path:
    """Where the extension ``name`` is built: its own folder under ``TORCH_EXTENSIONS_DIR``
    (else torch's default root), as torch's own cache keeps one folder per extension."""
    from torch.utils.cpp_extension import get_default_build_root

    return Path(os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root()) / name


def warn_if_locked(build_dir: Path) -> None:
    """Log a warning when ``build_dir`` holds a build's lock file (torch waits for it to go,
    silently and for as long as it stays)."""
    lock = build_dir / "lock"
    if lock.exists():
        log.warning("waiting for the CPU rasterizer build that holds %s: another process is compiling it, or a "
                    "build that was interrupted left the file behind; if no other process is compiling, "
                    "delete it", lock)


def load_extension():
    """The compiled module, or raise RuntimeError saying why it cannot be built."""
    global _module, _error
    with _lock:
        if _module is not None:
            return _module
        if _error is not None:
            raise RuntimeError(_error)
        compiler = os.environ.get("CXX", "c++")
        if shutil.which(compiler) is None:
            _error = (
                f"no C++ compiler found ({compiler!r} is not on PATH); the CPU rasterizer needs one "
                "(e.g. `apt-get install g++`). Falling back to the slow reference renderer."
            )
            raise RuntimeError(_error)
        try:
            from torch.utils.cpp_extension import load

            log.info("loading the CPU rasterizer (compiled on first use, about a minute)...")
            name = extension_name()
            build_dir = build_directory(name)
            build_dir.mkdir(parents=True, exist_ok=True)
            warn_if_locked(build_dir)
            _module = load(
                name=name,
                sources=[str(p) for p in _SOURCES],
                build_directory=str(build_dir),
                extra_cflags=["-O3", "-march=native", "-fopenmp", "-fno-math-errno"],
                extra_ldflags=["-fopenmp"],
                verbose=False,
            )
        except Exception as exc:  # compiler errors, missing headers, ninja absent
            _error = f"could not build the CPU rasterizer ({type(exc).__name__}: {exc})"
            raise RuntimeError(_error) from exc
        return _module


def available() -> bool:
    try:
        load_extension()
        return True
    except RuntimeError:
        return False
