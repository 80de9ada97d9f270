"""Writes synthetic frames as a TUM RGB-D folder, frame by frame (bounded memory).

Layout: rgb/<ts>.png (8-bit, BGR on disk as cv2 writes it), depth/<ts>.png (16-bit,
scale 5000, 0 = invalid), rgb.txt, depth.txt, groundtruth.txt (camera-to-world,
``timestamp tx ty tz qx qy qz qw``), intrinsics.json, masks/<rgb stem>.png (16-bit,
value = instance id, 0 = none), masks/instances.json ({id: class} of the ids that occur
in the mask files), labels.json ({rgb stem: {"present": [...], "moving": [...]}}),
sequence.json (generator, variant, seed, frames, resolution...).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from gassidy_core.data.synthetic.sensor import DEPTH_SCALE
from gassidy_core.errors import DatasetError


class TumWriter:
    """Open with the generator (for intrinsics, classes, meta), ``add`` frames, ``close``."""

    def __init__(self, out_dir: str | Path, generator):
        self.out = Path(out_dir)
        self.gen = generator
        try:
            for sub in ("rgb", "depth", "masks"):
                (self.out / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DatasetError(f"cannot create output folder {self.out}: {exc}") from None
        label = f"gassidy synthetic {generator.variant} seed {generator.seed}"
        self._rgb = open(self.out / "rgb.txt", "w")
        self._depth = open(self.out / "depth.txt", "w")
        self._gt = open(self.out / "groundtruth.txt", "w")
        self._rgb.write(f"# color images\n# file: '{label}'\n# timestamp filename\n")
        self._depth.write(f"# depth maps\n# file: '{label}'\n# timestamp filename\n")
        self._gt.write(f"# ground truth trajectory\n# file: '{label}'\n# timestamp tx ty tz qx qy qz qw\n")
        self.labels: dict[str, dict] = {}
        self.seen_ids: set[int] = set()
        self.count = 0

    def add(self, sf) -> None:
        """Write one SyntheticFrame (images, index lines, pose, labels)."""
        f = sf.frame
        ts = f"{f.timestamp:.6f}"
        dts = f"{sf.depth_timestamp:.6f}"
        ok = cv2.imwrite(str(self.out / "rgb" / f"{ts}.png"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        depth16 = np.clip(np.round(f.depth_m.astype(np.float64) * DEPTH_SCALE), 0, 65535).astype(np.uint16)
        ok &= cv2.imwrite(str(self.out / "depth" / f"{dts}.png"), depth16)
        ok &= cv2.imwrite(str(self.out / "masks" / f"{ts}.png"), sf.ids.astype(np.uint16))
        if not ok:
            raise DatasetError(f"could not write the images of frame {f.index} into {self.out}")
        self._rgb.write(f"{ts} rgb/{ts}.png\n")
        self._depth.write(f"{dts} depth/{dts}.png\n")
        T = f.gt_pose_c2w
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
        q = -q if q[3] < 0 else q  # same rotation; qw >= 0 reads more easily
        # 9 decimals: the read-back pose matches the exact one to ~1e-9 (6 gave ~1e-6)
        self._gt.write(f"{ts} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)) + "\n")
        for fh in (self._rgb, self._depth, self._gt):
            fh.flush()  # a crash loses nothing already written
        self.labels[ts] = sf.label
        self.seen_ids.update(sf.label["present"])
        self.count += 1

    def close(self) -> None:
        for fh in (self._rgb, self._depth, self._gt):
            fh.close()
        K = self.gen.intrinsics
        _dump(self.out / "intrinsics.json", {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width,
                                             "height": K.height, "distortion": [0.0] * 5, "depth_scale": DEPTH_SCALE})
        classes = self.gen.instances_classes
        _dump(self.out / "masks" / "instances.json", {str(i): classes[i] for i in sorted(self.seen_ids)})
        # one line per frame: long sequences stay readable and diff-able
        lines = [f"{json.dumps(k)}: {json.dumps(v)}" for k, v in self.labels.items()]
        (self.out / "labels.json").write_text("{\n" + ",\n".join(lines) + "\n}\n")
        meta = dict(self.gen.meta)
        meta["frames"] = self.count
        meta["instances"] = {str(i): c for i, c in sorted(classes.items())}
        _dump(self.out / "sequence.json", meta)


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n")


def write_sequence(out_dir: str | Path, generator, frames: Iterable | None = None, progress=None) -> Path:
    """Write ``frames`` (SyntheticFrames; default: generate them from ``generator`` while
    writing). ``progress(k, n)`` is called after each frame. Returns the folder."""
    writer = TumWriter(out_dir, generator)
    try:
        for k, sf in enumerate(frames if frames is not None else generator):
            writer.add(sf)
            if progress is not None:
                progress(k + 1, len(generator))
    finally:
        writer.close()
    return writer.out
