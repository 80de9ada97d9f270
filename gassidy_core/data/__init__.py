"""Datasets: everything the SLAM core consumes arrives as :class:`Frame` objects.

The loaders are imported lazily (``from gassidy_core.data import open_dataset`` works), so
importing :class:`Frame` alone stays cheap and free of import cycles.
"""

from gassidy_core.data.frame import Frame

_LAZY = {
    "Dataset": "gassidy_core.data.base", "Trajectory": "gassidy_core.data.base",
    "TUMDataset": "gassidy_core.data.tum", "associate": "gassidy_core.data.tum",
    "BonnDataset": "gassidy_core.data.bonn",
    "open_dataset": "gassidy_core.data.registry", "register_loader": "gassidy_core.data.registry",
    "Prefetcher": "gassidy_core.data.prefetch",
}

__all__ = ["Frame", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'gassidy_core.data' has no attribute {name!r}")
