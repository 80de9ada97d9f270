"""Free-space evidence of motion: is an object now where an earlier frame saw through?

Each pixel of an object, back-projected with the current pose and projected into an earlier
frame (its pose and observed depth), lands where that frame measured a surface. A static
object lands on itself (or behind something that hid it then). An object that moved now
stands where the earlier frame saw *through*, to a surface further away: free space then,
occupied now. Where the earlier frame saw the same object (its id image says so), a static
object lands on its own surface, so landing behind it means the object moved away. The
share of an object's pixels that land more than ``margin_m`` in front of what the earlier
frame measured, or that far behind where it measured the same object, is its free-space
conflict.

Landing behind a surface of something else is what occlusion does to a static object, so
it counts for nothing (as the map's test, :func:`gassidy_core.slam.dynamics.depth_conflicts`).
Unlike the map's, the test does not depend on what the map has made of the object: an
object in use is seeded into the map at every keyframe, and if it moves slowly mapping
follows it, so the map agrees with it; the earlier frame's raw depth does not.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

from gassidy_core.camera import Intrinsics

__all__ = ["free_space_conflicts"]


def free_space_conflicts(depth_now: np.ndarray, ids_now: np.ndarray, T_now_w2c: np.ndarray,
                         depth_ref: np.ndarray, T_ref_w2c: np.ndarray, intrinsics: Intrinsics,
                         object_ids: Iterable[int], margin_m: float, min_pixels: int = 20,
                         ids_ref: np.ndarray | None = None, tolerance_px: int = 0) -> dict[int, float]:
    """Per id in ``object_ids``: the share of its pixels with valid depth that, seen from the
    reference frame, lie more than ``margin_m`` in front of the depth it measured there,
    among those that land inside the reference image on a valid depth. NaN when fewer than
    ``min_pixels`` land so (the reference frame did not see there: no evidence).

    ``depth_now`` / ``ids_now`` [H, W] (metres, 0 = invalid; ids), ``depth_ref`` [H, W] at
    the same ``intrinsics``; poses world-to-camera [4, 4]. ``ids_ref`` [H, W]: the reference
    frame's ids; with it, a pixel that lands more than ``margin_m`` behind a reference pixel
    of its own id counts too (the object moved away). Id 0 (the background) may be
    asked for too: its share is the frame's noise level (pose error, depth edges).

    ``tolerance_px``: how far (pixels, a disc) the landing point may be off, for the pose
    error: a pixel is in free space only if the reference frame saw beyond it everywhere
    within that distance (the nearest valid depth there), and behind its own object only if
    it lies beyond the farthest depth there. Near a depth edge a pose a pixel off lands an
    object's edge on the surface behind it; with the tolerance it does not count."""
    d = np.asarray(depth_now, dtype=np.float64)
    ids = np.asarray(ids_now)
    ref = np.asarray(depth_ref, dtype=np.float64)
    wanted = [int(i) for i in object_ids]
    out = {oid: float("nan") for oid in wanted}
    sel = (d > 0) & np.isin(ids, wanted)
    if not sel.any():
        return out
    v, u = np.nonzero(sel)
    z = d[v, u]
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    rel = np.asarray(T_ref_w2c, np.float64) @ np.linalg.inv(np.asarray(T_now_w2c, np.float64))
    p = np.stack([x, y, z], axis=1) @ rel[:3, :3].T + rel[:3, 3]
    zr = p[:, 2]
    front = zr > 1e-3
    ur = np.round(intrinsics.fx * p[:, 0] / np.where(front, zr, 1.0) + intrinsics.cx).astype(np.int64)
    vr = np.round(intrinsics.fy * p[:, 1] / np.where(front, zr, 1.0) + intrinsics.cy).astype(np.int64)
    h, w = ref.shape
    inside = front & (ur >= 0) & (ur < w) & (vr >= 0) & (vr < h)
    measured = np.zeros_like(zr)
    measured[inside] = ref[vr[inside], ur[inside]]
    usable = inside & (measured > 0)
    at, z_at = (vr[usable], ur[usable]), zr[usable]
    pix_ids = ids[v, u]
    conflict = z_at < _extreme_within(ref, tolerance_px, nearest=True)[at] - margin_m
    if ids_ref is not None:
        same = np.asarray(ids_ref)[at] == pix_ids[usable]
        conflict |= same & (z_at > _extreme_within(ref, tolerance_px, nearest=False)[at] + margin_m)
    violated = np.zeros_like(usable)
    violated[usable] = conflict
    for oid in wanted:
        mine = pix_ids == oid
        n = int(np.count_nonzero(usable & mine))
        if n >= min_pixels:
            out[oid] = float(np.count_nonzero(violated & mine)) / n
    return out


def _extreme_within(depth: np.ndarray, radius: int, nearest: bool) -> np.ndarray:
    """The nearest (or the farthest) valid depth (> 0) within ``radius`` pixels (a disc) of
    each pixel; the depth itself at radius 0. Where no valid depth is in reach: +inf for
    the nearest, 0 for the farthest, so that neither test fires."""
    if radius <= 0:
        return depth
    import cv2

    offsets = np.arange(-radius, radius + 1)
    disk = (offsets[:, None] ** 2 + offsets[None, :] ** 2 <= radius ** 2).astype(np.uint8)
    filled = np.where(depth > 0, depth, np.inf if nearest else 0.0).astype(np.float32)
    extreme = (cv2.erode if nearest else cv2.dilate)(filled, disk, borderType=cv2.BORDER_REPLICATE)
    return extreme.astype(np.float64)
