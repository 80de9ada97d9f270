"""Gaussian maps as standard 3DGS PLY files (the layout SuperSplat, the INRIA viewer and
gsplat's tools read), with Gassidy's object and keyframe ids as extra properties.

One binary little-endian ``vertex`` element per Gaussian, properties in this order:
``x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2
rot_3`` (float32), then ``object_id keyframe_id`` (int32). Conventions, as the INRIA
code writes them:

- ``f_dc = (rgb - 0.5) / C0``, the SH degree-0 coefficient that renders ``rgb``
  (``C0 = 1 / (2 sqrt(pi))``); no ``f_rest_*`` (our colours are view-independent);
- ``opacity`` is the logit, ``scale_k`` the log of the standard deviation;
- ``rot_0..3`` is the quaternion (w, x, y, z); normals are zero.

Files from other tools load too: missing ``object_id`` / ``keyframe_id`` become 0
(everything is background), ``f_rest_*`` (higher SH bands) are ignored with a log
message, quaternions are normalised and DC colours clamped to [0, 1].
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from gassidy_core.gaussians import GaussianMap

__all__ = ["SH_C0", "PLY_PROPERTIES", "save_ply", "load_ply"]

log = logging.getLogger("gassidy.ply")

#: The SH degree-0 basis function, 1 / (2 sqrt(pi)).
SH_C0 = 0.28209479177387814

_FLOAT_PROPS = (
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)  # fmt: skip
_ID_PROPS = ("object_id", "keyframe_id")
#: Every property written, in file order.
PLY_PROPERTIES = _FLOAT_PROPS + _ID_PROPS
#: Properties a file must have to be read (normals are not needed).
_REQUIRED = tuple(p for p in _FLOAT_PROPS if p not in ("nx", "ny", "nz"))

_INT32 = np.iinfo(np.int32)


def save_ply(gmap: GaussianMap, path: str | os.PathLike) -> Path:
    """Write ``gmap`` as a binary 3DGS PLY; returns the path. The file is written next to
    the target and renamed into place, so a crash never leaves a truncated map."""
    gmap.validate()
    path = Path(path)
    n = len(gmap)

    def f32(t: torch.Tensor) -> np.ndarray:
        return t.detach().to("cpu", torch.float32).numpy()

    ids = {name: gmap.object_ids if name == "object_id" else gmap.keyframe_ids for name in _ID_PROPS}
    for name, t in ids.items():
        if n and (int(t.min()) < _INT32.min or int(t.max()) > _INT32.max):
            raise ValueError(f"{name} values do not fit the PLY's int32 property (range {int(t.min())}..{int(t.max())})")

    dtype = [(p, "<f4") for p in _FLOAT_PROPS] + [(p, "<i4") for p in _ID_PROPS]
    vertex = np.zeros(n, dtype=dtype)
    columns = {
        "xyz": f32(gmap.means),
        "f_dc": (f32(gmap.colors) - 0.5) / np.float32(SH_C0),
        "scale": f32(gmap.log_scales),
        "rot": f32(gmap.quats),
    }
    for axis, name in enumerate("xyz"):
        vertex[name] = columns["xyz"][:, axis]
    for k in range(3):
        vertex[f"f_dc_{k}"] = columns["f_dc"][:, k]
        vertex[f"scale_{k}"] = columns["scale"][:, k]
    for k in range(4):
        vertex[f"rot_{k}"] = columns["rot"][:, k]
    vertex["opacity"] = f32(gmap.opacity_logits)
    for name, t in ids.items():
        vertex[name] = t.detach().cpu().numpy().astype(np.int32)

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(str(tmp))
    os.replace(tmp, path)
    return path


def load_ply(
    path: str | os.PathLike, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> GaussianMap:
    """Read a 3DGS PLY (ours or another tool's) into a :class:`GaussianMap`.

    Raises ValueError naming the file and the property when a required one is missing.
    """
    path = Path(path)
    try:
        ply = PlyData.read(str(path))
    except FileNotFoundError:
        raise
    except Exception as exc:  # plyfile raises several types for malformed headers
        raise ValueError(f"{path}: not a readable PLY file ({exc})") from exc
    if "vertex" not in ply:
        raise ValueError(f"{path}: no 'vertex' element; not a Gaussian splat PLY")
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    for prop in _REQUIRED:
        if prop not in names:
            raise ValueError(f"{path}: required vertex property '{prop}' is missing (has: {', '.join(names)})")
    rest = [p for p in names if p.startswith("f_rest_")]
    if rest:
        log.info("%s: ignoring %d higher-order SH coefficients (f_rest_*); colours use the DC term only", path, len(rest))

    def col(*props: str) -> torch.Tensor:
        arr = np.stack([np.asarray(vertex[p], dtype=np.float32) for p in props], -1)
        return torch.from_numpy(arr).to(device=device, dtype=dtype)

    n = vertex.count
    colors = col("f_dc_0", "f_dc_1", "f_dc_2") * SH_C0 + 0.5
    out_of_range = int(((colors < 0) | (colors > 1)).any(-1).sum()) if n else 0
    if out_of_range:
        log.info("%s: clamped the DC colour of %d Gaussians to [0, 1]", path, out_of_range)
    quats = col("rot_0", "rot_1", "rot_2", "rot_3")
    norm = quats.norm(dim=-1, keepdim=True)
    identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype, device=quats.device)
    quats = torch.where(norm > 0, quats / norm.clamp_min(1e-30), identity)  # zero quaternion -> identity

    def ids(prop: str) -> torch.Tensor:
        if prop not in names:
            return torch.zeros(n, dtype=torch.int64, device=device)
        return torch.from_numpy(np.asarray(vertex[prop]).astype(np.int64)).to(device)

    if n and "object_id" not in names:
        log.info("%s: no object_id property; every Gaussian is background (id 0)", path)
    gmap = GaussianMap(
        means=col("x", "y", "z"),
        log_scales=col("scale_0", "scale_1", "scale_2"),
        quats=quats,
        colors=colors.clamp(0.0, 1.0),
        opacity_logits=col("opacity").reshape(n),
        object_ids=ids("object_id"),
        keyframe_ids=ids("keyframe_id"),
    )
    gmap.validate()
    return gmap
