"""The built-in synthetic scenes as a :class:`~gassidy_core.data.base.Dataset`, generated
lazily frame by frame (nothing is written to disk), and the ``synthetic/<variant>`` names
that :func:`gassidy_core.data.open_dataset` routes here.

    ds = SyntheticDataset("walking", n_frames=60, width=320, height=240)
    ds = open_dataset("synthetic/moved_box", max_frames=20, width=80, height=60)

Frames carry what a written sequence keeps beside the images: ``extras["instances"]`` (the
exact instances, read by :class:`~gassidy_core.segmentation.GroundTruthSegmenter`),
``extras["label"]`` (the labels.json entry ``{"present", "moving"}``),
``extras["instance_ids"]`` (uint16 [H, W] id image) and ``extras["depth_true_m"]``.
"""
from __future__ import annotations

import inspect
from pathlib import Path

import cv2
import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.data.base import Dataset, Trajectory
from gassidy_core.data.frame import Frame
from gassidy_core.data.synthetic.sequence import TUM_FR3_INTRINSICS, VARIANTS, SyntheticGenerator
from gassidy_core.errors import DatasetError
from gassidy_core.segmentation.base import Instance

__all__ = ["SyntheticDataset", "open_synthetic", "DEFAULT_N_FRAMES", "PREFIX"]

PREFIX = "synthetic"
DEFAULT_N_FRAMES = 60
_NATIVE_W, _NATIVE_H = TUM_FR3_INTRINSICS.width, TUM_FR3_INTRINSICS.height


class SyntheticDataset(Dataset):
    """A synthetic variant (walking, moved_box, static, crowd) seen through the usual
    dataset options.

    ``n_frames`` is the length of the generated sequence: the motion of the scene depends on
    it (a moved box moves during the middle of the sequence), so the same ``n_frames`` and
    ``seed`` always give the same frames. ``start`` / ``stride`` / ``max_frames`` then select
    from it like every loader. ``width`` / ``height``: the processing resolution (default
    640x480; giving one keeps the 4:3 aspect). The camera renders at that resolution
    directly — cheaper than rendering large and shrinking — unless ``source_width`` /
    ``source_height`` give a larger sensor, whose frames are then resized as other loaders
    resize theirs. ``ds[i]`` equals frame ``start + i * stride`` of
    ``generate_sequence(variant, n_frames, source size, seed)``.

    ``labels`` is the labels.json dict ``{rgb stem: {"present", "moving"}}`` of the frames
    generated so far (a label needs the frame's render, so it fills as frames are read);
    :meth:`label` gives one frame's entry.
    """

    has_masks = True

    def __init__(self, variant: str = "walking", n_frames: int = DEFAULT_N_FRAMES, width: int | None = None,
                 height: int | None = None, seed: int = 0, *, start: int = 0, stride: int = 1,
                 max_frames: int = 0, source_width: int | None = None, source_height: int | None = None,
                 fps: float = 30.0, camera_path: str | Path | None = None) -> None:
        super().__init__(start=start, stride=stride, max_frames=max_frames, width=width, height=height)
        if variant not in VARIANTS:
            raise DatasetError(f"synthetic variant {variant!r} is unknown; choose one of "
                               f"{', '.join(f'{PREFIX}/{v}' for v in VARIANTS)}")
        if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
            raise DatasetError(f"synthetic n_frames must be an integer >= 1, got {n_frames!r}")
        src_w, src_h = _source_size(width, height, source_width, source_height)
        self.variant = variant
        self.seed = int(seed)
        self.name = f"{PREFIX}/{variant}"
        self.root = None
        self.generator = SyntheticGenerator(variant, int(n_frames), src_w, src_h, self.seed, camera_path, fps)
        self._labels: dict[str, dict] = {}

    # ---- Dataset API -------------------------------------------------------------------
    @property
    def source_intrinsics(self) -> Intrinsics:
        return self.generator.intrinsics

    def _num_raw(self) -> int:
        return self.generator.n_frames

    def _load_raw(self, raw_index: int) -> Frame:
        sf = self.generator.render_frame(raw_index)
        frame = sf.frame
        frame.extras.update(label=sf.label, depth_timestamp=sf.depth_timestamp, raw_index=raw_index)
        self._labels[frame.stem] = sf.label
        return frame

    def _to_processing(self, frame: Frame) -> Frame:
        src_hw = frame.depth_m.shape
        frame = super()._to_processing(frame)
        hw = frame.depth_m.shape
        if hw != src_hw:
            # keep the ground truth aligned with the resized pixels (nearest: ids stay ids)
            _resize_extras(frame.extras, hw)
        return frame

    def gt_trajectory(self) -> Trajectory:
        gen = self.generator
        stamps = np.array([gen.timestamp(k) for k in range(gen.n_frames)], dtype=np.float64)
        return Trajectory(stamps, np.asarray(gen.cameras, dtype=np.float64).copy())

    @property
    def instances_classes(self) -> dict[int, str]:
        return dict(self.generator.instances_classes)

    @property
    def labels(self) -> dict[str, dict]:
        """labels.json entries of the frames generated so far (see the class docstring)."""
        return dict(self._labels)

    def label(self, i: int) -> dict:
        """The labels.json entry ``{"present": [...], "moving": [...]}`` of frame ``i``."""
        stem = f"{self.generator.timestamp(self._selected()[i]):.6f}"
        if stem not in self._labels:
            self[i]
        return self._labels[stem]


def _source_size(width, height, source_width, source_height) -> tuple[int, int]:
    """The generated image size: the source size if given, else the processing size."""
    w, h = (source_width, source_height) if (source_width or source_height) else (width, height)
    for name, v in (("width", w), ("height", h)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 8):
            raise DatasetError(f"synthetic {name} must be an integer >= 8, got {v!r}")
    if w is None and h is None:
        return _NATIVE_W, _NATIVE_H
    if w is None:
        w = max(8, round(_NATIVE_W * h / _NATIVE_H))
    if h is None:
        h = max(8, round(_NATIVE_H * w / _NATIVE_W))
    return int(w), int(h)


def _resize_extras(extras: dict, hw: tuple[int, int]) -> None:
    h, w = hw

    def nearest(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)

    if "instance_ids" in extras:
        extras["instance_ids"] = nearest(extras["instance_ids"])
    if "depth_true_m" in extras:
        extras["depth_true_m"] = nearest(extras["depth_true_m"])
    if "instances" in extras:
        resized = []
        for inst in extras["instances"]:
            mask = nearest(inst.mask.astype(np.uint8)).astype(bool)
            if mask.any():  # an instance too small to survive the resize is not in view
                resized.append(Instance(inst.id, inst.class_name, inst.score, mask))
        extras["instances"] = resized


_OPTIONS = set(inspect.signature(SyntheticDataset.__init__).parameters) - {"self", "variant"}


def open_synthetic(name: str, data_root=None, **options) -> SyntheticDataset:
    """The loader behind ``synthetic/<variant>`` (``synthetic`` alone: walking).

    ``data_root`` is ignored (nothing is read). When ``n_frames`` is not given and
    ``max_frames`` is, the sequence is exactly as long as the selection needs, so
    ``open_dataset("synthetic/walking", max_frames=20)`` is the sequence
    ``gassidy synth --frames 20`` writes; otherwise it is :data:`DEFAULT_N_FRAMES` long.
    """
    text = str(name).strip("/")
    variant = text.split("/", 1)[1] if "/" in text else "walking"
    if variant not in VARIANTS:
        raise DatasetError(f"unknown dataset name {name!r}; synthetic names: "
                           f"{', '.join(f'{PREFIX}/{v}' for v in VARIANTS)}")
    unknown = sorted(set(options) - _OPTIONS)
    if unknown:
        raise DatasetError(f"unknown dataset option(s) {', '.join(unknown)} for {text}; "
                           f"allowed: {', '.join(sorted(_OPTIONS))}")
    start, stride, count = (options.get(k, d) for k, d in (("start", 0), ("stride", 1), ("max_frames", 0)))
    if "n_frames" not in options and all(type(v) is int for v in (start, stride, count)) \
            and count > 0 and start >= 0 and stride >= 1:  # bad values: the dataset reports them
        options["n_frames"] = start + stride * (count - 1) + 1
    return SyntheticDataset(variant, **options)
