"""Procedural surface materials: multi-scale value noise plus stripes / tiles / checks.

A material maps 2-D surface coordinates (s, t) in metres, measured in the surface's own
frame, to an albedo. Because the coordinates come from the surface and not from the
image, the texture is the same from every viewpoint (what photometric tracking needs),
and it moves with its object.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

_TABLE = 256  # side of the periodic random lattice behind the value noise


@dataclass(frozen=True)
class Material:
    """Albedo = lerp(color_a, color_b, fbm noise), then a pattern blended towards color_c.

    ``noise_freq``: lattice cells per metre of the coarsest octave; each further octave
    doubles it (octave weights halve). ``stretch``: (fs, ft) multipliers of the noise
    frequency along s and t (wood grain: one small, one large). ``pattern``: "none",
    "stripes" (along s), "tiles" (grout lines), "checker", "plaid" (crossed stripes) or
    "boards" (seams along t). ``period``: pattern period in metres.
    """

    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    seed: int = 0
    noise_freq: float = 3.0
    octaves: int = 4
    stretch: tuple[float, float] = (1.0, 1.0)
    pattern: str = "none"
    period: float = 0.3
    pattern_strength: float = 0.5
    color_c: tuple[float, float, float] = (0.1, 0.1, 0.1)


@lru_cache(maxsize=256)
def _noise_table(seed: int) -> np.ndarray:
    """float32 [_TABLE + 1, _TABLE + 1] lattice values in [0, 1]; the extra row/column
    repeats the first so that bilinear lookups need no modulo on the +1 corner."""
    table = np.random.default_rng(seed).random((_TABLE, _TABLE), dtype=np.float32)
    return np.pad(table, ((0, 1), (0, 1)), mode="wrap")


def value_noise(table: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1] at lattice coordinates x, y (float32 [N] each)."""
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    xi = xf.astype(np.int64) & (_TABLE - 1)
    yi = yf.astype(np.int64) & (_TABLE - 1)
    # smoothstep fade: C1-continuous, so shading has no lattice creases
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    v00 = table[yi, xi]
    v01 = table[yi, xi + 1]
    v10 = table[yi + 1, xi]
    v11 = table[yi + 1, xi + 1]
    top = v00 + (v01 - v00) * fx
    bottom = v10 + (v11 - v10) * fx
    return top + (bottom - top) * fy


def fbm(material: Material, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Sum of ``material.octaves`` value-noise octaves, normalised to about [0, 1]; [N]."""
    table = _noise_table(material.seed)
    out = np.zeros_like(s)
    total = 0.0
    freq = material.noise_freq
    weight = 1.0
    for octave in range(material.octaves):
        # a per-octave offset decorrelates the octaves (they share one lattice)
        off = 37.1 * (octave + 1)
        out += weight * value_noise(table, s * (freq * material.stretch[0]) + off,
                                    t * (freq * material.stretch[1]) - off)
        total += weight
        freq *= 2.0
        weight *= 0.5
    out /= total
    # fbm concentrates around 0.5; stretch its contrast back towards [0, 1]
    return np.clip((out - 0.5) * 2.2 + 0.5, 0.0, 1.0)


def _soft_square(x: np.ndarray, duty: float = 0.5) -> np.ndarray:
    """Square wave of period 1 with softened edges (limits aliasing), values in [0, 1]."""
    frac = x - np.floor(x)
    edge = 0.04
    rise = np.clip(frac / edge, 0.0, 1.0)
    fall = np.clip((duty - frac) / edge, 0.0, 1.0)
    return np.minimum(rise, fall) if duty < 1 else rise


def pattern_value(material: Material, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The material's geometric pattern in [0, 1] (1 = color_c) at (s, t); [N]."""
    p = material.period
    kind = material.pattern
    if kind == "none":
        return np.zeros_like(s)
    if kind == "stripes":
        return _soft_square(s / p, 0.45)
    if kind == "tiles":
        # grout lines: narrow bands at every period boundary
        gs = 1.0 - _soft_square(s / p + 0.03, 0.94)
        gt = 1.0 - _soft_square(t / p + 0.03, 0.94)
        return np.maximum(gs, gt)
    if kind == "checker":
        a = _soft_square(s / p, 0.5)
        b = _soft_square(t / p, 0.5)
        return a + b - 2.0 * a * b  # xor
    if kind == "plaid":
        return 0.5 * _soft_square(s / p, 0.35) + 0.5 * _soft_square(t / p, 0.35)
    if kind == "boards":
        return 1.0 - _soft_square(t / p + 0.02, 0.96)
    raise ValueError(f"unknown texture pattern {kind!r}")


def albedo(material: Material, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """float32 [N, 3] albedo in [0, 1] of ``material`` at surface coordinates s, t [N]."""
    s = s.astype(np.float32, copy=False)
    t = t.astype(np.float32, copy=False)
    n = fbm(material, s, t)[:, None]
    a = np.asarray(material.color_a, np.float32)
    b = np.asarray(material.color_b, np.float32)
    col = a + (b - a) * n
    if material.pattern != "none":
        w = (material.pattern_strength * pattern_value(material, s, t))[:, None]
        col = col + (np.asarray(material.color_c, np.float32) - col) * w
    return col
