"""Errors the library raises on bad input. Each message names the file, frame or key and
what is wrong; the CLI prints it and exits non-zero without a traceback."""
from __future__ import annotations


class GassidyError(Exception):
    """Base class: a problem with the user's input or environment, not a bug."""


class ConfigError(GassidyError, ValueError):
    """An unknown config key, a value of the wrong type or out of its allowed range."""


class DatasetError(GassidyError):
    """A dataset folder, index file or image that cannot be used."""


class SegmentationError(GassidyError):
    """A mask file or segmentation model that cannot be used."""


class RunFolderError(GassidyError):
    """A run output folder (map.ply, decisions.jsonl, trajectory.txt, camera.json) that
    cannot be used, e.g. by `gassidy export`."""
