"""Free-space evidence (gassidy_core/slam/free_space.py) on scenes built by hand: a wall,
and a box in front of it that stays or moves, seen by a camera that moves."""
from __future__ import annotations

import math

import numpy as np

from gassidy_core.camera import Intrinsics
from gassidy_core.slam.free_space import free_space_conflicts

K = Intrinsics(80.0, 80.0, 39.5, 29.5, 80, 60)
WALL_Z = 3.0


def render_depth(T_w2c: np.ndarray, box_x: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth and ids [60, 80] of a wall at world z = 3 and a 0.6 m square box face at
    z = 2 centred at world (box_x, 0), by ray casting (world = camera 0's frame)."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    c2w = np.linalg.inv(T_w2c)
    d_world = rays @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    depth = np.zeros((K.height, K.width))
    ids = np.zeros((K.height, K.width), np.int64)
    for z_plane, oid in ((WALL_Z, 0), (2.0, 7)):
        t = (z_plane - origin[2]) / d_world[..., 2]
        hit = origin + t[..., None] * d_world
        if oid == 7:
            inside = (np.abs(hit[..., 0] - box_x) < 0.3) & (np.abs(hit[..., 1]) < 0.3)
        else:
            inside = np.ones_like(t, bool)
        z_cam = t                     # each ray has unit z in the camera: its camera depth is t
        nearer = inside & (t > 0) & ((depth == 0) | (z_cam < depth))
        depth[nearer], ids[nearer] = z_cam[nearer], oid
    return depth, ids


def pose(tx: float, yaw_deg: float) -> np.ndarray:
    a = math.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    T[0, 3] = tx
    return T


def test_a_box_that_stayed_lands_on_itself_one_that_moved_on_free_space():
    T_ref, T_now = pose(0.0, 0.0), pose(0.08, 2.0)     # the camera moved 8 cm and turned 2 degrees
    ref_depth, _ = render_depth(T_ref, box_x=0.0)
    stayed, ids_stayed = render_depth(T_now, box_x=0.0)
    moved, ids_moved = render_depth(T_now, box_x=0.45)  # walked 45 cm sideways
    s = free_space_conflicts(stayed, ids_stayed, T_now, ref_depth, T_ref, K, [7, 0], margin_m=0.15)
    m = free_space_conflicts(moved, ids_moved, T_now, ref_depth, T_ref, K, [7, 0], margin_m=0.15)
    assert s[7] < 0.02 and s[0] < 0.02          # static: the box and the wall agree with the earlier view
    # Moved by 45 of its 60 cm: about that share of it stands where the earlier frame saw the wall.
    assert 0.6 < m[7] < 0.9, m
    assert m[0] < 0.02


def test_moving_away_counts_only_behind_itself_and_no_view_is_no_evidence():
    """Landing behind what the earlier frame measured is what occlusion does to a static
    object, unless that frame saw the object itself there: then it moved away."""
    T = pose(0.0, 0.0)
    ref_depth, ref_ids = render_depth(T, box_x=0.0)
    depth, ids = render_depth(T, box_x=0.0)
    behind = np.where(ids == 7, depth + 0.5, depth)      # the box stepped back 0.5 m
    # Without the earlier frame's ids it cannot be told from occlusion: not counted.
    assert free_space_conflicts(behind, ids, T, ref_depth, T, K, [7], 0.15)[7] == 0.0
    # The earlier frame saw the box there: every pixel of it is behind itself.
    assert free_space_conflicts(behind, ids, T, ref_depth, T, K, [7], 0.15, ids_ref=ref_ids)[7] == 1.0
    # The box stayed, and the earlier frame saw a passer-by (id 9) 1 m in front of it over its
    # left half: landing behind someone else is occlusion, and the rest lands on itself.
    occluded_depth, occluded_ids = ref_depth.copy(), ref_ids.copy()
    left = (ref_ids == 7) & (np.arange(K.width)[None, :] < K.cx)
    occluded_depth[left] -= 1.0
    occluded_ids[left] = 9
    assert free_space_conflicts(depth, ids, T, occluded_depth, T, K, [7], 0.15, ids_ref=occluded_ids)[7] == 0.0
    far = pose(0.0, 90.0)                               # the earlier frame looked elsewhere
    out = free_space_conflicts(depth, ids, far, ref_depth, T, K, [7, 3], 0.15)
    assert math.isnan(out[7]) and math.isnan(out[3])    # and an id not in the frame: NaN


def test_a_pose_a_pixel_off_puts_a_static_edge_in_free_space_unless_the_landing_may_be_off():
    """With the current pose wrong by about 1.5 px of turn, the static box's edge lands on
    the wall behind it in the earlier view; a tolerance of 2 px (the nearest depth within
    it decides) takes that away and leaves a box that moved 45 cm well above the margin."""
    T_ref, T_now = pose(0.0, 0.0), pose(0.08, 2.0)
    T_believed = pose(0.08, 2.0 + math.degrees(1.5 / K.fx))    # 1.5 px of yaw off
    ref_depth, ref_ids = render_depth(T_ref, box_x=0.0)
    stayed, ids_stayed = render_depth(T_now, box_x=0.0)
    moved, ids_moved = render_depth(T_now, box_x=0.45)
    exact = free_space_conflicts(stayed, ids_stayed, T_believed, ref_depth, T_ref, K, [7], 0.15, ids_ref=ref_ids)
    tolerant = free_space_conflicts(stayed, ids_stayed, T_believed, ref_depth, T_ref, K, [7], 0.15,
                                    ids_ref=ref_ids, tolerance_px=2)
    assert exact[7] > 0.03, exact                  # one edge column or so of the 24-px box
    assert tolerant[7] == 0.0, tolerant
    m = free_space_conflicts(moved, ids_moved, T_believed, ref_depth, T_ref, K, [7], 0.15, ids_ref=ref_ids,
                             tolerance_px=2)
    assert m[7] > 0.5, m
    # The receding test takes the farthest depth within reach: a box that stepped back 0.5 m
    # still counts everywhere but at its rim, where the wall is within reach.
    back = np.where(ids_stayed == 7, stayed + 0.5, stayed)
    r = free_space_conflicts(back, ids_stayed, T_now, ref_depth, T_ref, K, [7], 0.15, ids_ref=ref_ids,
                             tolerance_px=2)
    assert 0.5 < r[7] < 1.0, r
