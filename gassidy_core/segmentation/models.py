"""Where the default segmenter looks for a YOLO-seg model (``--seg-model auto``), in order:

1. ``$GASSIDY_MODELS``: a model file, or a folder searched as below;
2. ``<cache>/models/`` with ``<cache>`` = ``$GASSIDY_CACHE``, else
   ``$XDG_CACHE_HOME/gassidy``, else ``~/.cache/gassidy``;
3. a ``models/`` folder beside the data: ``<data root>/models/`` and
   ``<data root>/../models/``, the data root being the sequence folder's parent (a layout
   such as ``shared/data/<sequence>`` + ``shared/models/``);
4. when the ``yolo`` extra (ultralytics) is installed: ``yolov8n-seg.pt`` or
   ``yolo11n-seg.pt`` in ultralytics' own ``weights_dir``, and as the last resort
   ultralytics fetching ``yolov8n-seg.pt`` into it (never with ``$GASSIDY_OFFLINE`` set;
   offline it fails, and the search goes on without it).

A folder is searched at its top level for ``*.tflite`` and for ``*.pt`` / ``*.onnx`` whose
name contains "seg" (a detection-only ``yolov8n.pt`` has no masks). Names containing
"seg" come first, then by name, so the choice is the same on every run. A file whose
runtime is missing (LiteRT for ``.tflite``, ultralytics for ``.pt`` / ``.onnx``) is passed
over and the reason kept for the message that says why no model was used. Nothing here
loads a model.
"""
from __future__ import annotations

import importlib.util
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("gassidy.segmentation")

__all__ = ["MODELS_ENV", "CACHE_ENV", "OFFLINE_ENV", "MODEL_HELP", "cache_root", "models_dir",
           "ModelSearch", "find_models", "runtime_missing", "fetch_ultralytics_default", "is_model_file"]

MODELS_ENV = "GASSIDY_MODELS"
CACHE_ENV = "GASSIDY_CACHE"
OFFLINE_ENV = "GASSIDY_OFFLINE"
ULTRALYTICS_NAMES = ("yolov8n-seg.pt", "yolo11n-seg.pt")
ULTRALYTICS_DEFAULT = ULTRALYTICS_NAMES[0]
ULTRALYTICS_RELEASES = "https://github.com/ultralytics/assets/releases"
LITERT_EXTRA = "pip install -e '.[litert]'"
YOLO_EXTRA = "pip install -e '.[yolo]'"
#: Where to get a model, for messages and the README.
MODEL_HELP = (f"any Ultralytics *-seg.pt (e.g. {ULTRALYTICS_DEFAULT} from {ULTRALYTICS_RELEASES}; "
              f"needs {YOLO_EXTRA}) or a TFLite export of one (needs {LITERT_EXTRA})")


def cache_root() -> Path:
    """Gassidy's user cache: ``$GASSIDY_CACHE``, else ``$XDG_CACHE_HOME/gassidy``, else
    ``~/.cache/gassidy`` (models/ and masks/ live under it)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "gassidy"


def models_dir() -> Path:
    """The documented place to put a model: ``<cache>/models``."""
    return cache_root() / "models"


def _has_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def runtime_missing(path: Path) -> str | None:
    """Why ``path`` cannot be run here (its runtime is not installed), or None."""
    suffix = Path(path).suffix.lower()
    if suffix == ".tflite" and not _has_module("ai_edge_litert"):
        return f"{path} needs the LiteRT runtime ({LITERT_EXTRA})"
    if suffix in (".pt", ".onnx") and not _has_module("ultralytics"):
        return f"{path} needs ultralytics ({YOLO_EXTRA})"
    return None


def is_model_file(path: Path) -> bool:
    """A file the folder search takes: ``*.tflite``, or ``*.pt`` / ``*.onnx`` named "seg"."""
    name, suffix = path.name.lower(), path.suffix.lower()
    return path.is_file() and (suffix == ".tflite" or (suffix in (".pt", ".onnx") and "seg" in name))


@dataclass
class ModelSearch:
    """The result of one search. ``candidates``: usable model files, best first.
    ``looked``: each place, with what was there (for the no-model message). ``skipped``:
    files found but not usable here, with the reason."""

    candidates: list[Path] = field(default_factory=list)
    looked: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def _offer(self, path: Path) -> None:
        why = runtime_missing(path)
        if why:
            self.skipped.append(why)
        elif path not in self.candidates:
            self.candidates.append(path)

    def _search_folder(self, folder: Path, where: str) -> None:
        if not folder.is_dir():
            self.looked.append(f"{where} (no such folder)")
            return
        try:
            found = [p for p in folder.iterdir() if is_model_file(p)]
        except OSError as exc:
            self.looked.append(f"{where} (cannot be listed: {exc.strerror or exc})")
            return
        found.sort(key=lambda p: ("seg" not in p.name.lower(), p.name))
        self.looked.append(f"{where} ({len(found)} model file(s))" if found
                           else f"{where} (no *.tflite, *seg*.pt or *seg*.onnx)")
        for p in found:
            self._offer(p)


def data_models_dirs(sequence_root: Path) -> list[Path]:
    """The ``models/`` folders beside a sequence's data root (rule 3), without repeats."""
    data_root = Path(sequence_root).resolve().parent
    out: list[Path] = []
    for d in (data_root / "models", data_root.parent / "models"):
        if d not in out:
            out.append(d)
    return out


def find_models(sequence_root: Path | None = None) -> ModelSearch:
    """Every model the default segmenter may use, in the documented order (module
    docstring), for the sequence folder ``sequence_root`` (None: rule 3 is skipped);
    fetching is separate (:func:`fetch_ultralytics_default`)."""
    search = ModelSearch()
    env = os.environ.get(MODELS_ENV)
    if not env:
        search.looked.append(f"${MODELS_ENV} (not set)")
    else:
        p = Path(env).expanduser()
        if p.is_file():
            search.looked.append(f"${MODELS_ENV}={p}")
            if p.suffix.lower() in (".tflite", ".pt", ".onnx"):
                search._offer(p)
            else:
                search.skipped.append(f"{p} is not a *.tflite, *.pt or *.onnx model")
        else:
            search._search_folder(p, f"${MODELS_ENV}={p}")
    search._search_folder(models_dir(), str(models_dir()))
    for folder in data_models_dirs(sequence_root) if sequence_root is not None else ():
        if folder.is_dir():                       # absent: not worth a line in the message
            search._search_folder(folder, str(folder))
    weights = _ultralytics_weights_dir()
    if weights is None:
        search.looked.append("ultralytics' weights (ultralytics is not installed)")
    else:
        present = [weights / n for n in ULTRALYTICS_NAMES if (weights / n).is_file()]
        search.looked.append(f"{weights} (ultralytics' weights_dir: "
                             + (", ".join(p.name for p in present) if present else "none of "
                                + ", ".join(ULTRALYTICS_NAMES)) + ")")
        for p in present:
            search._offer(p)
    return search


def _ultralytics_weights_dir() -> Path | None:
    if not _has_module("ultralytics"):
        return None
    try:
        from ultralytics import settings  # type: ignore

        return Path(settings["weights_dir"]).expanduser()
    except Exception as exc:  # noqa: BLE001 - a broken install is "not installed" here
        log.debug("ultralytics' weights_dir is unknown: %s", exc)
        return None


def fetch_ultralytics_default() -> tuple[Path | None, str]:
    """(path, "") after ultralytics fetched ``yolov8n-seg.pt`` into its weights_dir, or
    (None, why not). Every failure is caught: offline this is the normal outcome."""
    weights = _ultralytics_weights_dir()
    if weights is None:
        return None, f"{ULTRALYTICS_DEFAULT} not fetched (ultralytics is not installed)"
    if os.environ.get(OFFLINE_ENV):
        return None, f"{ULTRALYTICS_DEFAULT} not fetched (${OFFLINE_ENV} is set)"
    target = weights / ULTRALYTICS_DEFAULT
    try:
        from ultralytics.utils.downloads import attempt_download_asset  # type: ignore

        log.info("fetching %s through ultralytics into %s", ULTRALYTICS_DEFAULT, weights)
        got = Path(attempt_download_asset(str(target)))
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - offline, proxy, disk: fall through
        return None, f"ultralytics could not fetch {ULTRALYTICS_DEFAULT} ({type(exc).__name__}: {exc})"
    if not got.is_file() or got.stat().st_size == 0:
        return None, f"ultralytics could not fetch {ULTRALYTICS_DEFAULT} (nothing at {got})"
    return got, ""
