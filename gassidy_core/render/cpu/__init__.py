"""The compiled CPU kernels, built on first use and cached: the rasterizer
(rasterizer.cpp, which also holds the Python bindings) and the per-pixel-set loss sums of
tracking (segment_losses.cpp).

Built with ``torch.utils.cpp_extension.load`` (ninja) into torch's extension cache. The
build is specialised to this CPU (``-march=native``), so the cache key includes a hash of
the CPU's feature flags: a home directory shared by different machines never loads a
binary built for another instruction set.
"""
from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
import threading
from pathlib import Path

log = logging.getLogger("gassidy.render")

_SOURCES = tuple(Path(__file__).with_name(n) for n in ("rasterizer.cpp", "segment_losses.cpp"))
_lock = threading.Lock()
_module = None
_error: str | None = None


def _cpu_tag() -> str:
    flags = platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags += line
                break
    except OSError:
        pass
    digest = hashlib.sha1(flags.encode() + b"".join(p.read_bytes() for p in _SOURCES)).hexdigest()[:10]
    return digest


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
            _module = load(
                name=f"gassidy_cpu_raster_{_cpu_tag()}",
                sources=[str(p) for p in _SOURCES],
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
