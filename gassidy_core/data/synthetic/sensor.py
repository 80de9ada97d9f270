"""A Kinect-like RGB-D sensor model applied to noiseless renderings.

Depth: axial noise with std 0.0012 + 0.0019 (z - 0.4)^2 m (Nguyen et al. 2012, the
model usually quoted for the Kinect v1 of TUM RGB-D), disparity quantisation (1/8
pixel sub-pixel steps of a 7.5 cm baseline stereo pair, so steps grow as z^2), then the
16-bit PNG quantisation at scale 5000. Holes: outside the 0.4-4.5 m range, at grazing
angles, at depth discontinuities (plus a projector-shadow band on one side), and small
random dropout blobs. Colour: mild Gaussian noise on 8 bits.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DEPTH_SCALE = 5000.0  # TUM: 16-bit PNG value = depth [m] * 5000


@dataclass(frozen=True)
class KinectModel:
    """Parameters of the sensor model (defaults: a Kinect v1 at 640x480)."""

    min_depth_m: float = 0.4
    max_depth_m: float = 4.5
    noise_a: float = 0.0012          # std = a + b (z - z0)^2
    noise_b: float = 0.0019
    noise_z0: float = 0.4
    disparity_focal_baseline: float = 580.0 * 0.075  # f [px] * baseline [m] at 640 px width
    disparity_subpixel: float = 8.0  # disparity is measured in 1/8 pixel steps
    grazing_cos: float = 0.12        # |cos(incidence)| below this: no return (~83 deg)
    edge_jump_m: float = 0.06        # depth jump (plus 2 % of z) that makes an edge hole
    shadow_px: int = 3               # projector-shadow band width at 640 px
    dropout_rate: float = 0.0005     # seeds of random dropout blobs per pixel
    dropout_far_rate: float = 0.01   # extra single-pixel dropouts per pixel at max range
    rgb_noise_std: float = 1.8       # 8-bit levels


def depth_noise_std(z: np.ndarray, model: KinectModel = KinectModel()) -> np.ndarray:
    """Axial noise std [m] at depth z [m] (same shape)."""
    return model.noise_a + model.noise_b * (z - model.noise_z0) ** 2


def apply_depth_model(depth_true: np.ndarray, cos_incidence: np.ndarray, width_ref: int,
                      rng: np.random.Generator, model: KinectModel = KinectModel()) -> np.ndarray:
    """Sensor depth float32 [H, W] (0 = invalid) from true z-depth [H, W] (inf = no hit)
    and |cos| of the incidence angle [H, W]. ``width_ref``: image width, to scale pixel
    sizes (shadow band, disparity focal length) from the 640-pixel Kinect."""
    H, W = depth_true.shape
    z = np.where(np.isfinite(depth_true), depth_true, 0.0).astype(np.float32)
    scale = width_ref / 640.0
    valid = (z >= model.min_depth_m) & (z <= model.max_depth_m)
    valid &= cos_incidence >= model.grazing_cos

    # depth discontinuities: the 3x3 range of depth is large relative to depth
    kernel = np.ones((3, 3), np.uint8)
    zmax = cv2.dilate(z, kernel)
    zmin = cv2.erode(z, kernel)
    edge = (zmax - zmin) > (model.edge_jump_m + 0.02 * zmax)
    # the IR projector sits beside the camera: background just to one side of a
    # foreground edge is not lit, so the hole is a band on the far side of the edge
    band = max(1, int(round(model.shadow_px * scale)))
    far_side = edge & (z > zmin + 0.5 * (zmax - zmin))
    shadow = cv2.dilate(far_side.astype(np.uint8), np.ones((1, band + 1), np.uint8),
                        anchor=(0, 0)).astype(bool)
    valid &= ~(edge | shadow)

    # small dropout blobs (speckle of the IR pattern) and more single-pixel losses far away
    seeds = rng.random((H, W)) < model.dropout_rate
    blobs = cv2.dilate(seeds.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))).astype(bool)
    far = rng.random((H, W)) < model.dropout_far_rate * (z / model.max_depth_m) ** 2
    valid &= ~(blobs | far)

    noisy = z + rng.standard_normal((H, W), dtype=np.float32) * depth_noise_std(z, model).astype(np.float32)
    # disparity quantisation: d = fb / z in 1/8 px steps, at this image's focal length
    fb = model.disparity_focal_baseline * scale * model.disparity_subpixel
    with np.errstate(divide="ignore"):
        disp = np.round(fb / np.maximum(noisy, 1e-3))
        noisy = fb / np.maximum(disp, 1.0)
    out = np.round(noisy * DEPTH_SCALE) / DEPTH_SCALE  # what the 16-bit PNG stores
    out = np.where(valid & (out <= model.max_depth_m) & (out > 0), out, 0.0)
    return out.astype(np.float32)


def apply_rgb_model(rgb: np.ndarray, rng: np.random.Generator, model: KinectModel = KinectModel()) -> np.ndarray:
    """uint8 [H, W, 3] from a float [H, W, 3] image in [0, 1], with Gaussian noise."""
    noisy = rgb * 255.0 + rng.standard_normal(rgb.shape, dtype=np.float32) * model.rgb_noise_std
    return np.clip(np.round(noisy), 0, 255).astype(np.uint8)
