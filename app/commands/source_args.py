"""The input arguments `gassidy run` and `gassidy-viewer` share: which sequence
(``--dataset`` / ``--path``), which masks (``--masks`` / ``--seg-model``), the shortcut
flags (``--baseline``, ``--frames``, ``--stride``, ``--data-root``), and how they become a
config, a dataset and a segmenter."""
from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

from gassidy_core.config import GassidyConfig

__all__ = ["add_source_args", "add_shortcut_args", "resolved_config_args", "source_opener"]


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
    seg.add_argument("--seg-model", metavar="FILE",
                     help="segmentation model: *.tflite (LiteRT), *.pt / *.onnx (ultralytics), or ground_truth")


def add_shortcut_args(p: argparse.ArgumentParser) -> None:
    """--baseline, --frames, --stride, --data-root."""
    p.add_argument("--baseline", action="store_true",
                   help="the static GS-SLAM-style baseline: same code, no masks, no lifecycle, no pruning "
                        "(= --set slam.dynamic=false)")
    p.add_argument("--frames", type=int, metavar="N", default=None, help="process at most N frames (data.max_frames)")
    p.add_argument("--stride", type=int, metavar="K", default=None, help="use every K-th frame (data.stride)")
    p.add_argument("--data-root", metavar="DIR", default=None,
                   help="where short names are looked up (default: $GASSIDY_DATA or ./data)")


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


def source_opener(source: str, is_path: bool, data_root: str | None, masks: str | None,
                  seg_model: str | None) -> Callable[[GassidyConfig], tuple[Any, Any]]:
    """cfg -> (dataset, segmenter or None) for one sequence; called once per run (the
    viewer's restart opens the input again with the config in force)."""
    def open_source(cfg: GassidyConfig) -> tuple[Any, Any]:
        from gassidy_core.slam.pipeline import dataset_from_config, default_segmenter

        dataset = dataset_from_config(source, cfg, data_root, is_path=is_path)
        return dataset, default_segmenter(dataset, masks, seg_model)
    return open_source
