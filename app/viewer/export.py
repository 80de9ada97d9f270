"""The export buttons: copies of the run's outputs into ``OUT/export/``.

``RunWriter`` already writes trajectory.txt and decisions.jsonl line by line into the
run's folder, so exporting them is a copy of what is on disk now (whole lines only: the
writer appends each line in one write). map.ply is written by the core when the run
ends; while a run is going the export writes the viewer's newest map snapshot instead
(same 3DGS PLY layout, scales and rotations recovered from the covariances;
``keyframe_id`` is 0 there because snapshots do not carry it).

"mesh" writes what `gassidy export` writes (background.glb / .ply, trajectory.glb,
scene.glb, export.json; gassidy_core/run_export.py) into the same folder, from map.ply once
the run has finished and from the newest map snapshot while it goes on (the keyframe
poses, decisions and camera are on disk from the first frame).
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from gassidy_core.slam.outputs import DECISIONS_FILE, MAP_FILE, TRAJECTORY_FILE

__all__ = ["EXPORT_DIR", "export_file", "export_mesh", "snapshot_to_map", "ExportError", "WHAT"]

EXPORT_DIR = "export"
WHAT = ("map", "trajectory", "decisions", "mesh")


class ExportError(RuntimeError):
    """Nothing to export yet (the message says why)."""


def snapshot_to_map(snapshot):
    """A :class:`~gassidy_core.gaussians.GaussianMap` from a MapSnapshot: each covariance
    ``R diag(s²) Rᵀ`` is split by an eigendecomposition into its scales and rotation."""
    import torch

    from gassidy_core.gaussians import GaussianMap
    from gassidy_core.geometry import rotmat_to_quat

    cov = np.asarray(snapshot.covariances, np.float64)
    evals, evecs = np.linalg.eigh(cov)                              # [N, 3], [N, 3, 3]
    flip = np.linalg.det(evecs) < 0                                 # a rotation needs det +1
    evecs[flip, :, 0] *= -1
    scales = np.sqrt(np.clip(evals, 1e-12, None))
    op = np.clip(np.asarray(snapshot.opacities, np.float64).reshape(-1), 1e-6, 1 - 1e-6)
    f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    n = len(cov)
    return GaussianMap(
        means=f32(snapshot.means), log_scales=f32(np.log(scales)),
        quats=rotmat_to_quat(torch.as_tensor(evecs, dtype=torch.float64)).to(torch.float32),
        colors=f32(np.clip(snapshot.colors, 0, 1)), opacity_logits=f32(np.log(op / (1 - op))),
        object_ids=torch.as_tensor(np.asarray(snapshot.object_ids), dtype=torch.int64),
        keyframe_ids=torch.zeros(n, dtype=torch.int64))


def export_file(out_dir: str | Path, what: str, *, snapshot=None, run_finished: bool = False) -> Path:
    """Write ``OUT/export/<file>`` for ``what`` in :data:`WHAT`; returns its path. Raises
    ExportError when there is nothing to export yet."""
    out_dir = Path(out_dir)
    dest_dir = out_dir / EXPORT_DIR
    if what not in WHAT:
        raise ValueError(f"export: unknown item {what!r}; one of {WHAT}")
    if what == "mesh":
        return export_mesh(out_dir, snapshot=snapshot, run_finished=run_finished)[0]
    name = {"map": MAP_FILE, "trajectory": TRAJECTORY_FILE, "decisions": DECISIONS_FILE}[what]
    src = out_dir / name
    dest = dest_dir / name
    dest_dir.mkdir(parents=True, exist_ok=True)
    if what == "map":
        if run_finished and src.is_file():
            shutil.copyfile(src, dest)
        elif snapshot is not None:
            from gassidy_core.ply import save_ply

            save_ply(snapshot_to_map(snapshot), dest)
        else:
            raise ExportError("no map yet: the first map snapshot arrives after the first keyframe")
        return dest
    if not src.is_file():
        raise ExportError(f"{src} does not exist yet: no frame has been processed")
    shutil.copyfile(src, dest)
    return dest


def export_mesh(out_dir: str | Path, *, snapshot=None, run_finished: bool = False):
    """(path of ``OUT/export/background.glb``, the background ``trimesh.Trimesh``): the
    mesh and trajectory export of the run in ``out_dir``. Raises ExportError when there is
    no map or no keyframe yet, or the folder cannot be exported (the message says why)."""
    from gassidy_core.errors import GassidyError
    from gassidy_core.run_export import BACKGROUND_GLB, export_run

    out_dir = Path(out_dir)
    gaussians = None
    if not (run_finished and (out_dir / MAP_FILE).is_file()):
        if snapshot is None:
            raise ExportError("no map yet: the first map snapshot arrives after the first keyframe")
        gaussians = snapshot_to_map(snapshot)
    try:
        _, mesh, _ = export_run(out_dir, out_dir / EXPORT_DIR, gaussians=gaussians)
    except GassidyError as exc:
        raise ExportError(str(exc)) from None
    return out_dir / EXPORT_DIR / BACKGROUND_GLB, mesh
