"""The input arguments `gassidy run` and `gassidy-viewer` share: which sequence
(``--dataset`` / ``--path``), which masks (``--masks`` / ``--seg-model``), the shortcut
flags (``--baseline``, ``--frames``, ``--stride``, ``--data-root``, ``--download``), and how they become a
config, a dataset and a segmenter."""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from gassidy_core.config import GassidyConfig

__all__ = ["add_source_args", "add_shortcut_args", "download_if_asked", "resolved_config_args", "source_opener",
           "SourceOpener"]


def add_source_args(p: argparse.ArgumentParser, *, required: bool = True, default_note: str = "") -> None:
    """--dataset / --path (one of them, ``required`` or not) and --masks / --seg-model."""
    src = p.add_mutually_exclusive_group(required=required)
    src.add_argument("--dataset", metavar="NAME",
                     help="short name: synthetic/walking (also moved_box, static, crowd), tum/walk_xyz, bonn/balloon, ..."
                          + default_note)
    src.add_argument("--path", metavar="DIR", help="a sequence folder in TUM / BONN layout (e.g. from `gassidy synth`)")
    seg = p.add_mutually_exclusive_group()
    seg.add_argument("--masks", metavar="DIR",
                     help="precomputed mask folder (default: DIR/masks when the sequence folder has one)")
    seg.add_argument("--seg-model", metavar="FILE", default="auto",
                     help="segmentation model: *.tflite (LiteRT), *.pt / *.onnx (ultralytics), ground_truth, "
                          "none (no objects), or auto (default): the synthetic scene's ground truth, else "
                          "DIR/masks, else a model from $GASSIDY_MODELS, ~/.cache/gassidy/models/, a models/ "
                          "folder beside the data or ultralytics' weights, run once ahead of SLAM into a mask cache")


def add_shortcut_args(p: argparse.ArgumentParser) -> None:
    """--baseline, --frames, --stride, --data-root, --download."""
    p.add_argument("--baseline", action="store_true",
                   help="the static GS-SLAM-style baseline: same code, no masks, no lifecycle, no pruning "
                        "(= --set slam.dynamic=false)")
    p.add_argument("--frames", type=int, metavar="N", default=None, help="process at most N frames (data.max_frames)")
    p.add_argument("--stride", type=int, metavar="K", default=None, help="use every K-th frame (data.stride)")
    p.add_argument("--data-root", metavar="DIR", default=None,
                   help="where short names are looked up (default: $GASSIDY_DATA or ./data)")
    p.add_argument("--download", action="store_true",
                   help="download a TUM / BONN --dataset into the data root first when it is missing "
                        "(as `gassidy download NAME` does)")


def download_if_asked(args: argparse.Namespace, source: str | None = None) -> None:
    """--download: fetch the named TUM / BONN sequence (``source``, default --dataset) when
    the data root lacks it; a folder already there is used as it is. No-op without the
    flag, for --path and for names that need no download (the built-in synthetic scenes)."""
    from gassidy_core.data.registry import sequence_folder

    name = source or args.dataset
    if getattr(args, "download", False) and args.path is None and name and sequence_folder(name):
        from gassidy_core.data.download import ensure_sequence
        ensure_sequence(name, args.data_root)


def resolved_config_args(args: argparse.Namespace, source: str | None = None,
                         base_overrides: Sequence[str] = ()) -> argparse.Namespace:
    """The config arguments with the dataset's default config and the shortcut flags as
    overrides; the shortcuts win over --set because they are the more specific request,
    and --set wins over ``base_overrides`` (a command's own defaults, e.g. the viewer's
    small processing size). ``source``: the dataset name or folder (default: --path or
    --dataset)."""
    from gassidy_core.slam.pipeline import default_config_name

    overrides = list(base_overrides) + list(args.overrides)
    if args.frames is not None:
        overrides.append(f"data.max_frames={args.frames}")
    if args.stride is not None:
        overrides.append(f"data.stride={args.stride}")
    if args.baseline:
        overrides.append("slam.dynamic=false")
    config = args.config or default_config_name(source or args.path or args.dataset)
    return argparse.Namespace(config=config, overrides=overrides)


class SourceOpener:
    """cfg -> (dataset, segmenter or None) for one sequence; called once per run (the
    viewer's restart opens the input again with the config in force).

    After each call :attr:`choice` says where the run's objects come from, or why there
    are none (a :class:`~gassidy_core.segmentation.auto.SegmentationChoice`: the viewer's
    session shows it as a banner). Masks from the cache and the no-objects warning are
    printed to stderr too, when they change (a restart repeats nothing new). :attr:`progress`,
    when set, is called as ``progress(done, total)`` during an ahead-of-SLAM segmentation
    pass (the viewer's status line); ``progress_bar`` shows that pass as a tqdm bar."""

    def __init__(self, source: str, is_path: bool, data_root: str | None, masks: str | None,
                 seg_model: str | None, *, progress_bar: bool = True) -> None:
        self.source, self.is_path, self.data_root = source, is_path, data_root
        self.masks, self.seg_model = masks, seg_model
        self.progress_bar = progress_bar
        self.progress: Callable[[int, int], None] | None = None
        self.choice: Any = None
        self._printed: tuple[str, str] | None = None

    def __call__(self, cfg: GassidyConfig) -> tuple[Any, Any]:
        from gassidy_core.segmentation.auto import choose_segmenter
        from gassidy_core.slam.pipeline import dataset_from_config, dataset_labels

        dataset = dataset_from_config(self.source, cfg, self.data_root, is_path=self.is_path)
        # The baseline uses objects only for the metrics of labelled sequences: no pass otherwise.
        wanted = bool(cfg.slam.dynamic) or dataset_labels(dataset) is not None
        segmenter, self.choice = choose_segmenter(dataset, self.masks, self.seg_model, wanted=wanted,
                                                  progress=self.progress, progress_bar=self.progress_bar)
        # Said when it is news: where a pass put the masks, or why there are no objects.
        # Masks the user named or keeps beside the images go unmentioned, as before.
        shown = (self.choice.detail, self.choice.warning)
        if shown != self._printed and (self.choice.kind == "cache" or self.choice.warning):
            self._printed = shown
            print(f"objects: {self.choice.detail}", file=sys.stderr, flush=True)
            if self.choice.warning:
                print(f"warning: {self.choice.warning}", file=sys.stderr, flush=True)
        return dataset, segmenter


def source_opener(source: str, is_path: bool, data_root: str | None, masks: str | None,
                  seg_model: str | None, *, progress_bar: bool = True) -> SourceOpener:
    """The :class:`SourceOpener` of one sequence (``seg_model`` None: auto)."""
    return SourceOpener(source, is_path, data_root, masks, seg_model, progress_bar=progress_bar)
