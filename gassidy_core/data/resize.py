"""Downscaling a depth image without moving it against its colour image.

Colour is downscaled by area (``cv2.INTER_AREA``): the new pixel u' is the mean of the
source pixels it covers, centred at source x = (u' + 0.5) * s - 0.5, which is what
:meth:`gassidy_core.camera.Intrinsics.scaled` assumes. ``cv2.INTER_NEAREST`` instead takes
the source pixel at floor(u' * s): half a source pixel up and left of that centre for
s = 2. On a slanted floor or desk that shift is a depth bias of a few millimetres at
320x240 and over a centimetre at 160x120, and a tracker fitting colour and depth at once
is pulled between the two.

:func:`downscale_depth` averages each s x s block instead (the same centre as the colour),
over its valid pixels, and only where they agree: a block that spans a depth edge or is
mostly holes becomes a hole, so foreground and background are never averaged into a
surface that is not there.
"""
from __future__ import annotations

import numpy as np

__all__ = ["downscale_depth", "BLOCK_MAX_SPREAD", "BLOCK_MIN_VALID"]

#: A block whose valid depths spread more than this fraction of their mean is an edge.
BLOCK_MAX_SPREAD = 0.05
#: A block needs at least this share of valid pixels.
BLOCK_MIN_VALID = 0.5


def downscale_depth(depth_m: np.ndarray, width: int, height: int) -> np.ndarray:
    """``depth_m`` [H, W] metres (0 / NaN = hole) at ``width`` x ``height``.

    Integer factors (the same along both axes): the block mean over valid pixels, 0 where
    the block is mostly holes or spans an edge. Other sizes: nearest sampling at the area
    centres (the convention of the colour), so at least no systematic shift is added."""
    import cv2

    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    d[d < 0] = 0.0
    h, w = d.shape
    if (w, h) == (width, height):
        return d
    if w % width == 0 and h % height == 0 and w // width == h // height:
        return _block_depth(d, w // width)
    sx, sy = w / width, h / height
    xs = np.clip(np.round((np.arange(width) + 0.5) * sx - 0.5), 0, w - 1).astype(np.float32)
    ys = np.clip(np.round((np.arange(height) + 0.5) * sy - 0.5), 0, h - 1).astype(np.float32)
    mx, my = np.meshgrid(xs, ys)
    return cv2.remap(d, mx, my, cv2.INTER_NEAREST)


def _block_depth(d: np.ndarray, s: int) -> np.ndarray:
    """The block rule for an integer factor ``s``, over the s * s strided views of ``d``
    (one pass per offset, each the size of the output), not a [h, w, s * s] copy of the
    blocks: 320x240 -> 160x120, on every tracking frame, 5.0 -> 0.9 ms. The sum runs over
    the offsets in row-major block order and the mean divides in float64, so the result
    is the block copy's bit for bit."""
    total = np.zeros((d.shape[0] // s, d.shape[1] // s), np.float32)
    n = np.zeros(total.shape, np.int64)
    hi = np.full(total.shape, -np.inf, np.float32)
    lo = np.full(total.shape, np.inf, np.float32)
    for i in range(s):
        for j in range(s):
            v = d[i::s, j::s]
            valid = v > 0
            total += v            # holes are 0
            n += valid
            np.maximum(hi, np.where(valid, v, -np.inf), out=hi)
            np.minimum(lo, np.where(valid, v, np.inf), out=lo)
    mean = np.where(n > 0, total / np.maximum(n, 1), 0.0)
    ok = (n >= BLOCK_MIN_VALID * s * s) & (hi - lo <= BLOCK_MAX_SPREAD * mean)
    return np.where(ok, mean, 0.0).astype(np.float32)
