"""A finished run as files other programs open: a triangle mesh of the static map and the
camera trajectory (``gassidy export``; the viewer's "export mesh" button).

Written into the export folder:

- ``background.glb`` / ``background.ply``: the static map as a triangle mesh with vertex
  colours, without the objects the run excluded;
- ``trajectory.glb``: one camera frustum per keyframe (node ``keyframe_<frame>``) and the
  whole estimated path as a thin tube (node ``path``);
- ``scene.glb``: both in one file;
- ``export.json``: what was done (keyframes used, objects dropped, faces, intrinsics' source).

All of them are in the run's world frame, the one of trajectory.txt and map.ply (the first
camera's: x right, y down, z forward), unless ``y_up`` turns both by 180 degrees about x
(y up, as glTF viewers expect).

**Which objects are dropped.** Every object id that decisions.jsonl marks ``excluded`` in
*any* frame: all Gaussians carrying that id leave the map before anything is rendered.
"Excluded at the end" would keep a person who stood still for the last frames although
they walked through the room before, and the mesh would then show them where they stood;
dropping every id that was ever excluded errs the other way (an object wrongly excluded
once, e.g. furniture in the first frames, is missing from the mesh as well), which is the
safe side for a map meant to be "the room without the people". Pixels of a dropped object
are holes in the mesh unless another keyframe saw the background behind it.

**How the mesh is made (a depth-map mesh per keyframe).** The filtered map is rendered with
the project's renderer at every keyframe pose (trajectory.txt) with the run's processing
intrinsics (camera.json; older runs: the dataset re-opened from config.yaml and
metrics.json's sequence name, or given by hand). In each render, neighbouring pixels are
connected into two triangles per 2x2 block when all three corners are covered (rendered
alpha >= ``min_alpha``: where the map is thin or absent the expected depth is a blend with
nothing, so low-alpha pixels are holes, not geometry) and the depth step between them is
small relative to the depth (``max_step`` per pixel: a step larger than that is an
occlusion edge, and bridging it would stretch a skin between foreground and background).
The corners are back-projected and moved into the world by the keyframe's pose; vertex
colours are the render's. The keyframes' meshes are concatenated, duplicate vertices merged,
degenerate faces removed and small connected pieces (< ``min_component_faces`` faces,
floaters from stray Gaussians) dropped.

Why not a TSDF volume + marching cubes: it would give one surface where keyframes overlap,
but needs scikit-image (not a dependency) and a voxel size to choose per scene; the
depth-map mesh needs nothing beyond trimesh, keeps the render's resolution, and where views
overlap it gives coincident layers, which viewers draw without harm. Its cost is a file
that grows with the keyframes (``every`` and ``pixel_step`` thin it).
"""
from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.errors import RunFolderError
from gassidy_core.slam.outputs import (
    CAMERA_FILE, CONFIG_FILE, DECISIONS_FILE, MAP_FILE, METRICS_FILE, TRAJECTORY_FILE, read_camera, read_decisions,
    read_trajectory_lines)

__all__ = ["BACKGROUND_GLB", "BACKGROUND_PLY", "TRAJECTORY_GLB", "SCENE_GLB", "EXPORT_INFO", "RunForExport",
           "ExportResult", "load_run", "excluded_ids", "depth_map_mesh", "background_mesh", "trajectory_scene",
           "export_run", "parse_intrinsics"]

log = logging.getLogger("gassidy.export")

BACKGROUND_GLB = "background.glb"
BACKGROUND_PLY = "background.ply"
TRAJECTORY_GLB = "trajectory.glb"
SCENE_GLB = "scene.glb"
EXPORT_INFO = "export.json"

#: 180 degrees about x: the run's y-down camera world to a y-up one.
_Y_UP = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class RunForExport:
    """What the export needs from a run folder. ``keyframes``: (frame index, camera-to-world
    [4, 4]) of every keyframe with a pose; ``poses_c2w``: every pose of trajectory.txt."""

    run_dir: Path
    gaussians: object                     # gassidy_core.gaussians.GaussianMap (the whole map)
    intrinsics: Intrinsics
    intrinsics_from: str
    keyframes: list[tuple[int, np.ndarray]]
    poses_c2w: np.ndarray                 # [N, 4, 4]
    excluded: list[int]
    render_settings: object               # gassidy_core.render.RenderSettings


@dataclass
class ExportResult:
    files: dict[str, str]
    faces: int
    vertices: int
    keyframes_used: int
    keyframes_in_run: int
    excluded_ids: list[int]
    gaussians_dropped: int
    gaussians_kept: int
    intrinsics: dict[str, float]
    intrinsics_from: str
    settings: dict[str, float | int | bool] = field(default_factory=dict)


def parse_intrinsics(text: str) -> Intrinsics:
    """``fx,fy,cx,cy,width,height`` (the --intrinsics argument)."""
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    if len(parts) != 6:
        raise RunFolderError(f"--intrinsics {text!r}: expected 6 comma-separated numbers fx,fy,cx,cy,width,height")
    try:
        fx, fy, cx, cy = (float(p) for p in parts[:4])
        w, h = (int(p) for p in parts[4:])
        return Intrinsics(fx, fy, cx, cy, w, h)
    except ValueError as exc:
        raise RunFolderError(f"--intrinsics {text!r}: {exc}") from None


# ----------------------------------------------------------------------------- reading a run


def excluded_ids(decisions: list[dict]) -> list[int]:
    """Every object id marked ``excluded`` in any frame of decisions.jsonl, sorted."""
    ids = set()
    for record in decisions:
        for obj in record.get("objects") or []:
            if obj.get("excluded"):
                ids.add(int(obj["id"]))
    return sorted(ids)


def _config(run_dir: Path):
    """The run's config, or None (with a log line) when config.yaml is missing or unusable."""
    from gassidy_core.config import load_config
    from gassidy_core.errors import GassidyError

    path = run_dir / CONFIG_FILE
    if not path.is_file():
        return None
    try:
        return load_config(path)
    except GassidyError as exc:
        log.warning("%s could not be used (%s); rendering with the default settings", path, exc)
        return None


def _intrinsics_from_dataset(run_dir: Path, cfg, data_root) -> Intrinsics:
    """Older run folders have no camera.json: open the run's dataset again (no frame is
    read) with its config.yaml and the sequence name metrics.json records."""
    from gassidy_core.errors import GassidyError
    from gassidy_core.slam.pipeline import dataset_from_config

    camera = run_dir / CAMERA_FILE
    fix = ("give them with --intrinsics fx,fy,cx,cy,width,height (the processing size the run used)")
    metrics_path = run_dir / METRICS_FILE
    try:
        sequence = json.loads(metrics_path.read_text(encoding="utf-8"))["metrics"]["sequence"]
    except (OSError, ValueError, KeyError, TypeError):
        raise RunFolderError(f"{camera} does not exist and {metrics_path} does not name the sequence, so the "
                             f"camera intrinsics are unknown; {fix}") from None
    if cfg is None:
        raise RunFolderError(f"{camera} does not exist and {run_dir / CONFIG_FILE} cannot be read, so the camera "
                             f"intrinsics are unknown; {fix}")
    try:
        return dataset_from_config(sequence, cfg, data_root).intrinsics
    except (GassidyError, OSError, ValueError) as exc:
        raise RunFolderError(f"{camera} does not exist and the run's sequence {sequence!r} could not be opened to "
                             f"find its intrinsics ({exc}); {fix}, or point --data-root at the data") from None


def load_run(run_dir: str | os.PathLike, *, intrinsics: Intrinsics | None = None, data_root=None,
             gaussians=None) -> RunForExport:
    """Read what the export needs from ``run_dir`` (a `gassidy run` output folder, or the
    viewer's). ``gaussians``: a map to use instead of map.ply (the viewer's newest snapshot
    while its run goes on). Raises :class:`RunFolderError` naming the file and the problem."""
    import torch

    from gassidy_core.errors import GassidyError
    from gassidy_core.geometry import pose_c2w_from_tum
    from gassidy_core.ply import load_ply
    from gassidy_core.render import RenderSettings

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir} is not a folder; give the --out folder of a finished `gassidy run`")
    map_path = run_dir / MAP_FILE
    if gaussians is None:
        if not map_path.is_file():
            raise RunFolderError(f"{map_path} does not exist: map.ply is written when a run ends, so the run in "
                                 f"{run_dir} has not finished (or this is not a run folder)")
        try:
            gaussians = load_ply(map_path, device="cpu")
        except (ValueError, OSError) as exc:
            text = str(exc)
            raise RunFolderError(text if str(map_path) in text else f"{map_path}: not a readable map ({text})") from None
    if len(gaussians) == 0:
        raise RunFolderError(f"{map_path}: the map holds no Gaussians; there is nothing to mesh")

    for name in (DECISIONS_FILE, TRAJECTORY_FILE):
        if not (run_dir / name).is_file():
            raise RunFolderError(f"{run_dir / name} does not exist; {run_dir} is not a complete run folder")
    try:
        decisions = read_decisions(run_dir / DECISIONS_FILE).records
        rows = read_trajectory_lines(run_dir / TRAJECTORY_FILE).records
    except GassidyError as exc:
        raise RunFolderError(str(exc)) from None
    if not rows:
        raise RunFolderError(f"{run_dir / TRAJECTORY_FILE}: no pose; the run processed no frame")
    poses = {f"{row[0]:.6f}": pose_c2w_from_tum(*row[1:]) for row in rows}
    keyframe_records = [d for d in decisions if d.get("keyframe")]
    if not keyframe_records:
        raise RunFolderError(f"{run_dir / DECISIONS_FILE}: no frame of the run is a keyframe "
                             f"({len(decisions)} frames), so there is no view to build the mesh from")
    keyframes = []
    for d in keyframe_records:
        pose = poses.get(f"{float(d['timestamp']):.6f}")
        if pose is None:
            log.warning("keyframe %s has no pose in %s; skipped", d.get("frame"), TRAJECTORY_FILE)
            continue
        keyframes.append((int(d["frame"]), pose))
    if not keyframes:
        raise RunFolderError(f"{run_dir / TRAJECTORY_FILE}: none of the {len(keyframe_records)} keyframes of "
                             f"{DECISIONS_FILE} has a pose (timestamps do not match)")

    cfg = _config(run_dir)
    if intrinsics is not None:
        source = "given"
    elif (run_dir / CAMERA_FILE).is_file():
        try:
            intrinsics = read_camera(run_dir / CAMERA_FILE)
        except GassidyError as exc:
            raise RunFolderError(str(exc)) from None
        source = CAMERA_FILE
    else:
        intrinsics = _intrinsics_from_dataset(run_dir, cfg, data_root)
        source = "the dataset (config.yaml, metrics.json)"
    settings = RenderSettings.from_config(cfg.render) if cfg is not None else RenderSettings()
    gaussians = gaussians.to("cpu", torch.float32)
    return RunForExport(run_dir, gaussians, intrinsics, source, keyframes,
                        np.stack([poses[k] for k in sorted(poses)]), excluded_ids(decisions), settings)


# ----------------------------------------------------------------------------- the mesh


def depth_map_mesh(depth: np.ndarray, alpha: np.ndarray, color: np.ndarray, intrinsics: Intrinsics,
                   pose_c2w: np.ndarray, *, min_alpha: float = 0.9, max_step: float = 0.05, pixel_step: int = 1):
    """One view's rendered depth [H, W], alpha [H, W] and colour [H, W, 3] (0..1) as a
    ``trimesh.Trimesh`` in the world (see the module docstring); None when no face is left.
    ``max_step``: largest depth difference between neighbouring pixels, as a fraction of
    their depth, per pixel of distance (so with ``pixel_step`` 2 twice that)."""
    import trimesh

    s = max(int(pixel_step), 1)
    z = np.asarray(depth, np.float64)[::s, ::s]
    a = np.asarray(alpha, np.float64)[::s, ::s]
    c = np.asarray(color, np.float64)[::s, ::s]
    h, w = z.shape
    if h < 2 or w < 2:
        return None
    valid = (a >= min_alpha) & np.isfinite(z) & (z > 0)
    idx = np.arange(h * w).reshape(h, w)
    zf, vf = z.reshape(-1), valid.reshape(-1)
    c00, c01, c10, c11 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    # Camera frame: +x along u, +y along v; (00, 10, 01) and (01, 10, 11) face the camera.
    tris = np.concatenate([np.stack([c00, c10, c01], 1), np.stack([c01, c10, c11], 1)])
    zt = zf[tris]
    ok = vf[tris].all(1) & (zt.max(1) - zt.min(1) <= max_step * s * zt.min(1))
    tris = tris[ok]
    if not len(tris):
        return None
    used, faces = np.unique(tris, return_inverse=True)
    faces = faces.reshape(-1, 3)
    vv, uu = np.divmod(used, w)
    u, v, zu = uu * s, vv * s, zf[used]
    K = intrinsics
    cam = np.stack([(u - K.cx) / K.fx * zu, (v - K.cy) / K.fy * zu, zu], 1)
    pose = np.asarray(pose_c2w, np.float64)
    world = cam @ pose[:3, :3].T + pose[:3, 3]
    rgb = np.clip(c.reshape(-1, 3)[used] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
    return trimesh.Trimesh(world, faces, vertex_colors=colors, process=False)


def _drop_small_components(mesh, min_faces: int):
    """``mesh`` without its connected pieces of fewer than ``min_faces`` faces."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(mesh.faces)
    if min_faces <= 1 or n == 0:
        return mesh
    adj = mesh.face_adjacency
    graph = coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    keep = sizes[labels] >= min_faces
    if keep.all():
        return mesh
    mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    return mesh


def background_mesh(run: RunForExport, *, min_alpha: float = 0.9, max_step: float = 0.05,
                    pixel_step: int = 1, every: int = 1, min_component_faces: int = 20,
                    progress: Callable[[int, int], None] | None = None):
    """(mesh, keyframes used, Gaussians dropped): the map without the excluded objects,
    meshed from renders at the keyframes (module docstring). Raises RunFolderError when
    nothing is left to mesh."""
    import torch
    import trimesh

    from gassidy_core.render import render_map

    gmap = run.gaussians
    drop = gmap.select_objects(run.excluded) if run.excluded else torch.zeros(len(gmap), dtype=torch.bool)
    static = gmap.select(~drop)
    n_dropped = int(drop.sum())
    if len(static) == 0:
        raise RunFolderError(f"{run.run_dir / MAP_FILE}: every Gaussian belongs to an excluded object "
                             f"({', '.join(map(str, run.excluded))}); no static map is left to mesh")
    views = run.keyframes[:: max(int(every), 1)]
    pieces = []
    with torch.no_grad():
        for i, (_frame, pose) in enumerate(views):
            w2c = torch.as_tensor(np.linalg.inv(pose), dtype=torch.float32)
            out = render_map(static, w2c, run.intrinsics, run.render_settings)
            piece = depth_map_mesh(out.depth.numpy(), out.alpha.numpy(), out.color.numpy(), run.intrinsics, pose,
                                   min_alpha=min_alpha, max_step=max_step, pixel_step=pixel_step)
            if piece is not None:
                pieces.append(piece)
            if progress is not None:
                progress(i + 1, len(views))
    if not pieces:
        raise RunFolderError(f"{run.run_dir}: no keyframe render covers any pixel with alpha >= {min_alpha}; "
                             "the map is too thin to mesh (try a lower --min-alpha)")
    mesh = trimesh.util.concatenate(pieces)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    mesh = _drop_small_components(mesh, min_component_faces)
    return mesh, len(views), n_dropped


# ----------------------------------------------------------------------------- the trajectory


def _tubes(segments: np.ndarray, radius: float, color) -> object | None:
    """Thin cylinders along ``segments`` [M, 2, 3] as one mesh (zero-length ones skipped)."""
    import trimesh

    parts = []
    for p0, p1 in segments:
        if np.linalg.norm(p1 - p0) < 1e-9:
            continue
        parts.append(trimesh.creation.cylinder(radius=radius, segment=np.stack([p0, p1]), sections=6))
    if not parts:
        return None
    mesh = trimesh.util.concatenate(parts)
    mesh.visual.face_colors = np.tile(np.asarray(color, np.uint8), (len(mesh.faces), 1))
    return mesh


def frustum_edges(pose_c2w: np.ndarray, intrinsics: Intrinsics, depth_m: float) -> np.ndarray:
    """The 8 edges [8, 2, 3] of a camera's frustum drawn to ``depth_m``: 4 from the centre to
    the image corners, 4 around the image."""
    K = intrinsics
    us = np.array([-0.5, K.width - 0.5, K.width - 0.5, -0.5])
    vs = np.array([-0.5, -0.5, K.height - 0.5, K.height - 0.5])
    corners = np.stack([(us - K.cx) / K.fx * depth_m, (vs - K.cy) / K.fy * depth_m, np.full(4, depth_m)], 1)
    pose = np.asarray(pose_c2w, np.float64)
    corners = corners @ pose[:3, :3].T + pose[:3, 3]
    centre = pose[:3, 3]
    edges = [(centre, c) for c in corners] + [(corners[k], corners[(k + 1) % 4]) for k in range(4)]
    return np.array(edges)


def trajectory_scene(run: RunForExport, *, frustum_depth: float | None = None, scale_hint: float | None = None):
    """A ``trimesh.Scene``: a frustum per keyframe (geometry ``keyframe_<frame>``) and the
    path through every pose of trajectory.txt (``path``), all as thin tubes."""
    import trimesh

    centres = run.poses_c2w[:, :3, 3]
    if frustum_depth is None:
        extent = float(np.ptp(centres, axis=0).max()) if len(centres) > 1 else 0.0
        size = max(extent, scale_hint or 0.0)
        frustum_depth = float(np.clip(0.05 * size, 0.05, 0.3))
    radius = frustum_depth * 0.02
    scene = trimesh.Scene()
    for frame, pose in run.keyframes:
        tube = _tubes(frustum_edges(pose, run.intrinsics, frustum_depth), radius, (255, 140, 0, 255))
        scene.add_geometry(tube, geom_name=f"keyframe_{frame:06d}", node_name=f"keyframe_{frame:06d}")
    if len(centres) > 1:
        path = _tubes(np.stack([centres[:-1], centres[1:]], 1), radius * 0.75, (30, 90, 255, 255))
        if path is not None:
            scene.add_geometry(path, geom_name="path", node_name="path")
    return scene


# ----------------------------------------------------------------------------- everything


def export_run(run_dir: str | os.PathLike, out_dir: str | os.PathLike, *, intrinsics: Intrinsics | None = None,
               data_root=None, gaussians=None, drop_ids=None, min_alpha: float = 0.9, max_step: float = 0.05,
               pixel_step: int | None = None, every: int = 1, min_component_faces: int = 20, y_up: bool = False,
               progress: Callable[[int, int], None] | None = None) -> tuple[ExportResult, object, object]:
    """Write the export files of ``run_dir`` into ``out_dir`` (module docstring).
    ``pixel_step`` None: 1 up to 160 pixels wide, then about one vertex per 160th of the
    width. ``drop_ids``: the object ids to leave out instead of those excluded in any frame
    (``[]`` keeps every object). Returns (result, background mesh, trajectory scene), the
    latter two in the files' frame."""
    import trimesh

    if not 0 < min_alpha <= 1:
        raise RunFolderError(f"--min-alpha must be in (0, 1], got {min_alpha}")
    if not max_step > 0:
        raise RunFolderError(f"--max-step must be > 0, got {max_step}")
    if int(every) < 1 or (pixel_step is not None and int(pixel_step) < 1):
        raise RunFolderError("--every and --pixel-step must be integers >= 1")
    run = load_run(run_dir, intrinsics=intrinsics, data_root=data_root, gaussians=gaussians)
    if drop_ids is not None:
        run.excluded = sorted({int(i) for i in drop_ids})
    step = int(pixel_step) if pixel_step is not None else max(1, int(math.floor(run.intrinsics.width / 160)))
    mesh, used, dropped = background_mesh(run, min_alpha=min_alpha, max_step=max_step, pixel_step=step, every=every,
                                          min_component_faces=min_component_faces, progress=progress)
    traj = trajectory_scene(run, scale_hint=float(np.linalg.norm(mesh.extents)) * 0.3)
    if y_up:
        for geom in (mesh, *traj.geometry.values()):
            geom.apply_transform(_Y_UP)
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(f"export folder {out_dir} cannot be created ({exc.strerror or exc})") from None
    files = {"background_glb": out_dir / BACKGROUND_GLB, "background_ply": out_dir / BACKGROUND_PLY,
             "trajectory_glb": out_dir / TRAJECTORY_GLB, "scene_glb": out_dir / SCENE_GLB}
    scene = trimesh.Scene()
    scene.add_geometry(mesh, geom_name="background", node_name="background")
    for name, geom in traj.geometry.items():
        scene.add_geometry(geom, geom_name=name, node_name=name)
    _write(files["background_glb"], lambda: trimesh.Scene({"background": mesh}).export(file_type="glb"))
    _write(files["background_ply"], lambda: mesh.export(file_type="ply"))
    _write(files["trajectory_glb"], lambda: traj.export(file_type="glb"))
    _write(files["scene_glb"], lambda: scene.export(file_type="glb"))
    K = run.intrinsics
    result = ExportResult(
        files={k: str(v) for k, v in files.items()}, faces=int(len(mesh.faces)), vertices=int(len(mesh.vertices)),
        keyframes_used=used, keyframes_in_run=len(run.keyframes), excluded_ids=list(run.excluded),
        gaussians_dropped=dropped, gaussians_kept=len(run.gaussians) - dropped,
        intrinsics={"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy, "width": K.width, "height": K.height},
        intrinsics_from=run.intrinsics_from,
        settings={"min_alpha": min_alpha, "max_step": max_step, "pixel_step": step, "every": int(every),
                  "min_component_faces": int(min_component_faces), "y_up": bool(y_up)})
    info = out_dir / EXPORT_INFO
    _write(info, lambda: (json.dumps(asdict(result), indent=2) + "\n").encode("utf-8"))
    result.files["info"] = str(info)
    return result, mesh, traj


def _write(path: Path, make: Callable[[], bytes | str]) -> None:
    """Write ``make()`` next to ``path`` and rename it into place (never a half file)."""
    data = make()
    if isinstance(data, str):
        data = data.encode("utf-8")
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError as exc:
        raise RunFolderError(f"cannot write {path} ({exc.strerror or exc})") from None
