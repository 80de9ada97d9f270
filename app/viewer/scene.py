"""The 3D view: the Gaussian map (splats, or points for very large maps), the estimated
and ground-truth trajectories, the current camera with its image, the keyframes.

World frame: the estimate's, i.e. the first camera's (OpenCV axes: x right, y down,
z forward), so the scene's up direction is -y. Few scene nodes (viser's performance
advice): all keyframe frustums are one line-segment node, each trajectory one node.
The pure-numpy helpers (:func:`map_display_arrays`, :func:`frustum_segments`,
:class:`Throttle`) are tested without a browser.
"""
from __future__ import annotations

import math
import time
from typing import Literal

import numpy as np

__all__ = ["SceneView", "Throttle", "map_display_arrays", "frustum_segments", "polyline_segments",
           "EXCLUDED_MODES", "SPLAT_LIMIT", "HIGHLIGHT_RGB"]

#: How the Gaussians of objects the lifecycle currently excludes are drawn.
EXCLUDED_MODES = ("hide", "highlight", "show")
#: Above this many Gaussians the map is drawn as a point cloud (splat sorting in the
#: browser gets slow, and each splat costs 32 bytes per upload against ~9 for a point).
SPLAT_LIMIT = 300_000
HIGHLIGHT_RGB = np.array([1.0, 0.1, 0.45], np.float32)  # magenta: unlike any synthetic texture

EST_RGB = (230, 90, 30)     # estimated trajectory, current frustum
GT_RGB = (40, 120, 230)     # ground truth
KEYFRAME_RGB = (120, 120, 140)


class Throttle:
    """At most one action per ``interval_s`` (the map upload): ``due()`` says whether
    enough time passed since the last ``done()``."""

    def __init__(self, interval_s: float, clock=time.monotonic) -> None:
        self.interval_s = float(interval_s)
        self._clock = clock
        self._last: float | None = None

    def due(self) -> bool:
        return self._last is None or self._clock() - self._last >= self.interval_s

    def done(self) -> None:
        self._last = self._clock()

    def reset(self) -> None:
        self._last = None


def map_display_arrays(means: np.ndarray, covariances: np.ndarray, colors: np.ndarray, opacities: np.ndarray,
                       object_ids: np.ndarray, excluded_ids, mode: Literal["hide", "highlight", "show"]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arrays to draw: (means [M, 3], covariances [M, 3, 3], rgb [M, 3] in 0..1,
    opacities [M, 1]) with the excluded objects' Gaussians removed ("hide"), recoloured
    (:data:`HIGHLIGHT_RGB`, fully opaque, "highlight") or left as they are ("show")."""
    if mode not in EXCLUDED_MODES:
        raise ValueError(f"excluded-object mode must be one of {EXCLUDED_MODES}, got {mode!r}")
    excl = np.isin(np.asarray(object_ids), np.asarray(sorted(excluded_ids), dtype=np.int64)) \
        if len(excluded_ids) else np.zeros(len(means), bool)
    rgb = np.clip(np.asarray(colors, np.float32), 0, 1)
    opa = np.asarray(opacities, np.float32).reshape(-1, 1)
    if mode == "hide":
        keep = ~excl
        return means[keep], covariances[keep], rgb[keep], opa[keep]
    if mode == "highlight" and excl.any():
        rgb = rgb.copy()
        opa = opa.copy()
        rgb[excl] = HIGHLIGHT_RGB
        opa[excl] = np.maximum(opa[excl], 0.8)
    return means, covariances, rgb, opa


def frustum_segments(poses_c2w: np.ndarray, intrinsics: dict[str, float], depth_m: float) -> np.ndarray:
    """Wireframe camera frusta as line segments [8 K, 2, 3]: apex to the four image
    corners back-projected at ``depth_m``, and the four edges of that rectangle."""
    poses = np.asarray(poses_c2w, np.float64).reshape(-1, 4, 4)
    if len(poses) == 0:
        return np.zeros((0, 2, 3), np.float32)
    fx, fy, cx, cy = (float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy"))
    w, h = float(intrinsics["width"]), float(intrinsics["height"])
    # Pixel centres at integer coordinates: the image spans -0.5 .. w-0.5.
    us, vs = np.array([-0.5, w - 0.5, w - 0.5, -0.5]), np.array([-0.5, -0.5, h - 0.5, h - 0.5])
    corners = np.stack([(us - cx) / fx * depth_m, (vs - cy) / fy * depth_m, np.full(4, depth_m)], 1)  # [4, 3]
    pts = np.concatenate([np.zeros((1, 3)), corners])                                             # [5, 3]
    world = pts[None] @ poses[:, :3, :3].transpose(0, 2, 1) + poses[:, None, :3, 3]               # [K, 5, 3]
    pairs = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]])
    return world[:, pairs].reshape(-1, 2, 3).astype(np.float32)


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """[n, 3] points -> [n-1, 2, 3] segments joining consecutive points."""
    p = np.asarray(points, np.float32).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros((0, 2, 3), np.float32)
    return np.stack([p[:-1], p[1:]], 1)


def _wxyz(pose_c2w: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(np.asarray(pose_c2w, np.float64)[:3, :3]).wxyz


class SceneView:
    """Owns the scene nodes of one viser server; called from the update thread only."""

    def __init__(self, server, *, splat_limit: int = SPLAT_LIMIT, frustum_scale: float = 0.12) -> None:
        self.server = server
        self.splat_limit = int(splat_limit)
        self.frustum_scale = float(frustum_scale)
        self.excluded_mode: str = "hide"
        self.show_gt = True
        self._map_node = None
        self._map_kind: str | None = None
        self.n_drawn = 0
        self._gt_node = None
        self.mesh_faces = 0                 # faces of the exported mesh shown, 0 = none
        server.scene.set_up_direction("-y")
        server.scene.add_grid("/grid", width=6.0, height=6.0, plane="xz", position=(0.0, 1.2, 2.0),
                              cell_size=0.25, section_size=1.0)

    def clear(self) -> None:
        """A new run: drop everything drawn for the previous one."""
        for name in ("/map", "/trajectory/estimate", "/trajectory/ground_truth", "/camera", "/keyframes",
                     "/export/mesh"):
            try:
                self.server.scene.remove_by_name(name)
            except Exception:  # noqa: BLE001 - a node that was never drawn
                pass
        self._map_node, self._map_kind, self.n_drawn, self._gt_node = None, None, 0, None
        self.mesh_faces = 0

    def draw_mesh(self, mesh) -> None:
        """The exported background mesh (a ``trimesh.Trimesh`` in the run's world frame,
        vertex-coloured), replacing the one shown before."""
        self.server.scene.add_mesh_trimesh("/export/mesh", mesh)
        self.mesh_faces = int(len(mesh.faces))

    def draw_map(self, snapshot, excluded_ids=None) -> None:
        """Upload the map (callers throttle this: it is the heaviest message).
        ``excluded_ids``: the objects excluded now (default: those of the snapshot's frame);
        snapshots come only with keyframes, and an object excluded since must not stand
        in the shown map until the next one."""
        excluded = snapshot.excluded_ids if excluded_ids is None else excluded_ids
        means, cov, rgb, opa = map_display_arrays(snapshot.means, snapshot.covariances, snapshot.colors,
                                                  snapshot.opacities, snapshot.object_ids,
                                                  excluded, self.excluded_mode)
        kind = "points" if len(means) > self.splat_limit else "splats"
        if self._map_node is not None and kind != self._map_kind:
            self._map_node.remove()
        if len(means) == 0:
            if self._map_node is not None:
                self._map_node.remove()
            self._map_node, self._map_kind, self.n_drawn = None, None, 0
            return
        if kind == "splats":
            self._map_node = self.server.scene.add_gaussian_splats(
                "/map", centers=means.astype(np.float32), covariances=cov.astype(np.float32),
                rgbs=rgb.astype(np.float32), opacities=opa.astype(np.float32))
        else:
            self._map_node = self.server.scene.add_point_cloud(
                "/map", points=means.astype(np.float32), colors=(rgb * 255).astype(np.uint8), point_size=0.01,
                point_shape="circle")
        self._map_kind, self.n_drawn = kind, len(means)

    def draw_trajectories(self, est_positions: np.ndarray, gt_positions: np.ndarray) -> None:
        seg = polyline_segments(est_positions)
        if len(seg):
            self.server.scene.add_line_segments("/trajectory/estimate", seg, EST_RGB, thickness=3.0,
                                                thickness_units="screen")
        gseg = polyline_segments(gt_positions)
        if len(gseg):
            self._gt_node = self.server.scene.add_line_segments(
                "/trajectory/ground_truth", gseg, GT_RGB, thickness=3.0, thickness_units="screen",
                visible=self.show_gt)

    def set_gt_visible(self, visible: bool) -> None:
        self.show_gt = bool(visible)
        if self._gt_node is not None:
            self._gt_node.visible = self.show_gt

    def draw_camera(self, pose_c2w: np.ndarray, intrinsics: dict[str, float], image: np.ndarray | None) -> None:
        """The current camera: a frustum at the estimated pose showing ``image``."""
        fy, w, h = float(intrinsics["fy"]), float(intrinsics["width"]), float(intrinsics["height"])
        self.server.scene.add_camera_frustum(
            "/camera", fov=2.0 * math.atan(h / (2.0 * fy)), aspect=w / h, scale=self.frustum_scale,
            color=EST_RGB, image=image, format="jpeg", jpeg_quality=80, thickness=2.0, thickness_units="screen",
            wxyz=_wxyz(pose_c2w), position=np.asarray(pose_c2w, np.float64)[:3, 3])

    def draw_keyframes(self, poses_c2w: list[np.ndarray], intrinsics: dict[str, float]) -> None:
        if not poses_c2w:
            return
        depth = self.frustum_scale * 0.6
        seg = frustum_segments(np.stack(poses_c2w), intrinsics, depth)
        self.server.scene.add_line_segments("/keyframes", seg, KEYFRAME_RGB, thickness=1.5,
                                            thickness_units="screen")
