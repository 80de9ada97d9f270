"""Rendered-image quality: PSNR, SSIM (optionally on a pixel mask) and LPIPS when available.

Images are RGB [H, W, 3] (or grey [H, W]), numpy or torch. uint8 is read as value / 255;
floats are clipped to [0, 1] first, as 3DGS evaluation clamps its renders. SSIM is the
Wang et al. (2004) index: 11x11 Gaussian window, sigma 1.5, K1 = 0.01, K2 = 0.03, data
range 1, population (co)variances, per channel, computed only where the whole window lies
inside the image (scikit-image's ``structural_similarity(gaussian_weights=True,
use_sample_covariance=False)`` crops the same 5-pixel border).

A masked metric scores only the pixels where the mask is True (e.g. the static pixels); an
empty mask gives None: there is nothing to score.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.ndimage import correlate1d

log = logging.getLogger("gassidy.eval")

SSIM_SIGMA = 1.5
SSIM_RADIUS = 5          # 11x11 window: int(3.5 * sigma + 0.5), scikit-image's truncation
SSIM_K1, SSIM_K2 = 0.01, 0.03
DATA_RANGE = 1.0


def _as_float_image(img, name: str) -> np.ndarray:
    """float64 [H, W, C] in [0, 1] from numpy / torch, uint8 or float, [H, W] or [H, W, C]."""
    if hasattr(img, "detach"):  # torch tensor, without importing torch here
        img = img.detach().cpu().numpy()
    arr = np.asarray(img)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3):
        raise ValueError(f"{name} must be an image [H, W, 3] or [H, W], got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float64) / 255.0
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name} must be uint8 or float in [0, 1], got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite pixel values")
    return np.clip(arr, 0.0, 1.0)


def _pair(img_a, img_b) -> tuple[np.ndarray, np.ndarray]:
    a, b = _as_float_image(img_a, "img_a"), _as_float_image(img_b, "img_b")
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: img_a {a.shape}, img_b {b.shape}")
    return a, b


def _as_mask(mask, shape_hw: tuple[int, int]) -> np.ndarray:
    if hasattr(mask, "detach"):
        mask = mask.detach().cpu().numpy()
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise ValueError(f"mask must be boolean [H, W], got dtype {m.dtype}")
    if m.shape != shape_hw:
        raise ValueError(f"mask shape {m.shape} does not match the images' {shape_hw}")
    return m


def psnr(img_a, img_b, mask=None) -> float | None:
    """PSNR in dB (data range 1): 10 log10(1 / MSE), the MSE over every channel of the
    masked pixels (mask: bool [H, W], None = all). inf for identical images, None for an
    empty mask."""
    a, b = _pair(img_a, img_b)
    sq = (a - b) ** 2  # [H, W, C]
    if mask is not None:
        m = _as_mask(mask, a.shape[:2])
        if not m.any():
            return None
        sq = sq[m]
    mse = float(np.mean(sq))
    if mse == 0.0:
        return float("inf")
    return float(10.0 * np.log10(DATA_RANGE ** 2 / mse))


def _gaussian_window_1d() -> np.ndarray:  # [11], sums to 1
    x = np.arange(-SSIM_RADIUS, SSIM_RADIUS + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / SSIM_SIGMA) ** 2)
    return w / w.sum()


def _filter_valid(x: np.ndarray) -> np.ndarray:
    """Separable Gaussian filter of [H, W, C], kept where the window fits: [H-10, W-10, C]."""
    w = _gaussian_window_1d()
    # the border the mode fills is cropped below, so the mode does not matter
    y = correlate1d(correlate1d(x, w, axis=0, mode="nearest"), w, axis=1, mode="nearest")
    r = SSIM_RADIUS
    return y[r:-r, r:-r]


def ssim_map(img_a, img_b) -> np.ndarray:
    """Per-pixel SSIM averaged over channels, [H-10, W-10]; pixel (i, j) of the map is
    centred on image pixel (i+5, j+5)."""
    a, b = _pair(img_a, img_b)
    if min(a.shape[:2]) <= 2 * SSIM_RADIUS:
        raise ValueError(f"SSIM needs images larger than {2 * SSIM_RADIUS + 1} pixels per side, got {a.shape[:2]}")
    c1, c2 = (SSIM_K1 * DATA_RANGE) ** 2, (SSIM_K2 * DATA_RANGE) ** 2
    mu_a, mu_b = _filter_valid(a), _filter_valid(b)
    var_a = _filter_valid(a * a) - mu_a ** 2
    var_b = _filter_valid(b * b) - mu_b ** 2
    cov = _filter_valid(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    return s.mean(axis=2)


def ssim(img_a, img_b, mask=None) -> float | None:
    """Mean SSIM; with a mask (bool [H, W]) the SSIM map is averaged over the masked pixels
    at least 5 pixels from the border (where the map is defined). None when none is left."""
    s = ssim_map(img_a, img_b)
    if mask is None:
        return float(s.mean())
    r = SSIM_RADIUS
    m = _as_mask(mask, (s.shape[0] + 2 * r, s.shape[1] + 2 * r))[r:-r, r:-r]
    if not m.any():
        return None
    return float(s[m].mean())


# ----------------------------------------------------------------------------- LPIPS

_lpips_state: dict = {}  # net name -> model, or None once it is known to be unavailable


def _torch_hub_checkpoint(url: str) -> Path:
    import torch

    return Path(torch.hub.get_dir()) / "checkpoints" / Path(url).name


def _load_lpips(net: str):
    """The LPIPS model if the package, its linear-layer weights and the backbone's weights
    are all on disk, else None (logged once). Never downloads."""
    if net in _lpips_state:
        return _lpips_state[net]
    model = None
    try:
        import lpips  # noqa: F401  (optional dependency)
    except ImportError:
        log.info("LPIPS skipped: the 'lpips' package is not installed")
    else:
        linear = Path(lpips.__file__).parent / "weights" / "v0.1" / f"{net}.pth"
        backbone = _backbone_checkpoint(net)
        if not linear.is_file():
            log.info("LPIPS skipped: its weights %s are missing", linear)
        elif backbone is None or not backbone.is_file():
            log.info("LPIPS skipped: the %s backbone weights are not in the torch hub cache (%s); "
                     "they are never downloaded here", net, backbone)
        else:
            model = lpips.LPIPS(net=net, verbose=False).eval()
    _lpips_state[net] = model
    return model


def _backbone_checkpoint(net: str) -> Path | None:
    try:
        from torchvision import models
    except ImportError:
        return None
    weights = {"alex": "AlexNet_Weights", "vgg": "VGG16_Weights", "squeeze": "SqueezeNet1_1_Weights"}.get(net)
    if weights is None:
        return None
    return _torch_hub_checkpoint(getattr(models, weights).IMAGENET1K_V1.url)


def lpips_or_none(img_a, img_b, net: str = "alex") -> float | None:
    """LPIPS distance (lower is more similar), or None (with one logged line per process)
    when the ``lpips`` package or its weights are not present."""
    a, b = _pair(img_a, img_b)
    model = _load_lpips(net)
    if model is None:
        return None
    import torch

    def to_tensor(x: np.ndarray) -> torch.Tensor:  # [1, 3, H, W] in [-1, 1], as LPIPS expects
        if x.shape[2] == 1:
            x = np.repeat(x, 3, axis=2)
        return torch.from_numpy(x).permute(2, 0, 1)[None].float() * 2.0 - 1.0

    with torch.no_grad():
        return float(model(to_tensor(a), to_tensor(b)).item())
