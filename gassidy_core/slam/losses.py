"""The rendering losses of tracking and mapping (docs/design.md §4, §5; paper §III-C).

On a pixel set P::

    L(P) = lambda * L_pho(P) + (1 - lambda) * L_geo(P)
    L_pho(P) = mean over P and the 3 channels of |rendered_rgb - rgb|
    L_geo(P) = mean over the pixels of P with valid observed depth of |rendered_depth - depth|

Observed depth is valid where it is finite and > 0 (the loaders write 0 for a hole; NaN
and negative values are treated the same). Validity is judged on the *observed* depth
only, as in MonoGS: where the map renders nothing its depth is 0, and that error is
exactly the signal that the map is missing there.

Conventions shared by every function here:

- a set with no valid depth pixel falls back to the photometric term (its lambda is 1),
  so a frame without depth is still tracked (docs/design.md §9);
- everything is computed with segment sums (``index_add_`` or one matrix product) in a
  single pass over the pixels: these run every tracking iteration. On the CPU, an id
  image's sums (the tracker's case) go through one compiled pass forward and one backward
  (``render/cpu/segment_losses.cpp``) instead of ~15 PyTorch ops and their autograd
  nodes; the PyTorch path is the reference the tests hold it to.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "BACKGROUND_ID",
    "valid_depth",
    "adaptive_lambda",
    "PixelSets",
    "pixel_sets",
    "component_losses",
    "combine_set_sums",
    "combine_set_sums_and_gradient",
    "masked_loss",
    "isotropic_scale_regulariser",
    "apply_exposure",
]

#: The id of the background in an id image (the same as ``GaussianMap``'s background).
BACKGROUND_ID = 0
#: Id images whose ids all lie in [0, this) use a lookup table instead of a sort.
_DENSE_ID_LIMIT = 1 << 20


def valid_depth(depth_m: Tensor) -> Tensor:
    """Where observed depth can be used: finite and > 0.

    depth_m: Tensor  # [H, W] metres
    returns: Tensor  # [H, W] bool
    """
    return torch.isfinite(depth_m) & (depth_m > 0)


def adaptive_lambda(depth_m: np.ndarray | Tensor, lo: float, up: float) -> float:
    """The adaptive photometric weight ``lambda_a = lo + (up - lo) * r`` (docs/design.md §4).

    depth_m: np.ndarray | Tensor  # [H, W] metres; 0, NaN (and <= 0, inf) are invalid
    r is the fraction of invalid depth pixels, so a frame with holes leans on colour.
    """
    if not (0.0 <= lo <= 1.0 and 0.0 <= up <= 1.0) or lo > up:
        raise ValueError(f"adaptive_lambda: need 0 <= lo <= up <= 1, got lo={lo!r}, up={up!r}")
    d = torch.as_tensor(depth_m)
    if d.ndim != 2 or d.numel() == 0:
        raise ValueError(f"adaptive_lambda: depth must be a non-empty [H, W] image, got shape {tuple(d.shape)}")
    r = 1.0 - float(valid_depth(d).float().mean())
    return float(lo + (up - lo) * r)


# ----------------------------------------------------------------------------- checks


def _check_images(rendered_rgb: Tensor, rendered_depth: Tensor, rgb: Tensor, depth: Tensor) -> tuple[int, int]:
    if rendered_rgb.ndim != 3 or rendered_rgb.shape[-1] != 3:
        raise ValueError(f"losses: rendered_rgb must be [H, W, 3], got {tuple(rendered_rgb.shape)}")
    h, w = rendered_rgb.shape[:2]
    for name, t, shape in (
        ("rgb", rgb, (h, w, 3)),
        ("rendered_depth", rendered_depth, (h, w)),
        ("depth", depth, (h, w)),
    ):
        if tuple(t.shape) != shape:
            raise ValueError(f"losses: {name} has shape {tuple(t.shape)}, expected {shape} (from rendered_rgb)")
    return h, w


def _check_lambda(lam: float) -> float:
    lam = float(lam)
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"losses: lambda must be in [0, 1], got {lam!r}")
    return lam


def _pixel_terms(rendered_rgb: Tensor, rendered_depth: Tensor, rgb: Tensor, depth: Tensor) -> Tensor:
    """Per-pixel summands of the segment sums: (colour error, depth error, valid, 1).

    returns: Tensor  # [H*W, 4]
    """
    valid = valid_depth(depth)
    # Replace invalid observations before subtracting: |x - NaN| would put NaN into the
    # gradient even where the term is masked out afterwards.
    depth_clean = torch.where(valid, depth, torch.zeros_like(depth)).to(rendered_depth.dtype)
    validf = valid.to(rendered_depth.dtype)
    pho = (rendered_rgb - rgb.to(rendered_rgb.dtype)).abs().mean(dim=-1)
    geo = (rendered_depth - depth_clean).abs() * validf
    ones = torch.ones_like(validf)
    return torch.stack([pho.to(geo.dtype), geo, validf, ones], dim=-1).reshape(-1, 4)


def combine_set_sums(sums: Tensor, lam: float) -> Tensor:
    """L per set from its segment sums.

    sums: Tensor  # [K, 4] (sum colour error, sum depth error, n valid, n pixels)
    returns: Tensor  # [K]; NaN where the set is empty
    """
    s_pho, s_geo, n_valid, n_pix = sums.unbind(-1)
    # Divide by clamped counts and put the NaN in afterwards with `where`: a plain 0 / 0
    # would send NaN back through the shared matrix product into every pixel's gradient.
    l_pho = s_pho / n_pix.clamp(min=1)
    l_geo = s_geo / n_valid.clamp(min=1)
    lam_set = torch.where(n_valid > 0, torch.full_like(l_pho, lam), torch.ones_like(l_pho))
    loss = lam_set * l_pho + (1 - lam_set) * l_geo
    return torch.where(n_pix > 0, loss, torch.full_like(loss, float("nan")))


def combine_set_sums_and_gradient(sums: np.ndarray, lam: float, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`combine_set_sums` in numpy, with the gradient of ``sum_k weights[k] * L_k``
    (NaN losses counted as 0) with respect to the sums: the tracker's hot loop, where
    torch's per-op cost on a [K, 4] array is most of the time (tested against autograd).

    sums: np.ndarray     # [K, 4] float64 (sum colour error, sum depth error, n valid, n pixels)
    weights: np.ndarray  # [K]
    returns: (losses [K] with NaN where a set is empty, d/d sums [K, 4])
    """
    s_pho, s_geo, n_valid, n_pix = sums.T
    lam_set = np.where(n_valid > 0, lam, 1.0)
    inv_pix, inv_valid = 1.0 / np.maximum(n_pix, 1.0), 1.0 / np.maximum(n_valid, 1.0)
    losses = np.where(n_pix > 0, lam_set * s_pho * inv_pix + (1.0 - lam_set) * s_geo * inv_valid, np.nan)
    grad = np.zeros_like(sums)
    w = np.where(n_pix > 0, weights, 0.0)
    grad[:, 0] = w * lam_set * inv_pix
    grad[:, 1] = w * (1.0 - lam_set) * inv_valid
    return losses, grad


@dataclass(frozen=True)
class PixelSets:
    """The pixel sets of one frame, prepared once and reused every iteration.

    Exactly one of ``member`` / ``slots`` is set: a bool stack (masks may overlap) becomes
    a membership matrix for one matrix product; an id image becomes one slot per pixel for
    ``index_add_`` (slot M + 1 collects pixels of unlisted ids and is dropped).
    """

    shape: tuple[int, int]            # (H, W)
    object_ids: tuple[int, ...] | None  # the M object ids in order; None for a bool stack
    n_objects: int                    # M
    member: Tensor | None = None      # [1 + M, H*W] float: background row, then objects
    slots: Tensor | None = None       # [H*W] int64 in 0..M+1

    def pixel_counts(self) -> np.ndarray:
        """Pixels in each set [1 + M] (float64): the background, then the objects in order."""
        if self.member is not None:
            return self.member.sum(dim=1).to(torch.float64).numpy()
        return torch.bincount(self.slots, minlength=self.n_objects + 2)[: self.n_objects + 1].to(torch.float64).numpy()


def _slots_from_id_image(ids: Tensor, object_ids: Sequence[int] | None) -> tuple[Tensor, list[int]]:
    """The slot of every pixel: 0 background, 1..M the listed objects, M+1 anything else.

    ids: Tensor  # [H, W] integer
    returns: (Tensor [H*W] int64, the M object ids in slot order)
    """
    flat = ids.reshape(-1).to(torch.int64)
    lo, hi = (int(v) for v in torch.aminmax(flat)) if flat.numel() else (0, 0)
    # Instance ids are small non-negative integers: a lookup table indexed by id is one
    # O(H*W) gather, where torch.unique would sort every pixel (~10x slower on CPU).
    dense = lo >= 0 and hi < _DENSE_ID_LIMIT
    if dense:
        present = torch.nonzero(torch.bincount(flat, minlength=1)).reshape(-1).tolist()
    else:
        uniq, inverse = torch.unique(flat, return_inverse=True)
        present = [int(u) for u in uniq.tolist()]
    if object_ids is None:
        objects = [u for u in present if u != BACKGROUND_ID]
    else:
        objects = [int(o) for o in object_ids]
        if BACKGROUND_ID in objects:
            raise ValueError(f"losses: object_ids must not contain the background id {BACKGROUND_ID}")
        if len(set(objects)) != len(objects):
            raise ValueError(f"losses: object_ids has duplicates: {objects}")
    slot_of = {o: k + 1 for k, o in enumerate(objects)}
    slot_of[BACKGROUND_ID] = 0
    other = len(objects) + 1
    if dense:
        lut = torch.full((hi + 1,), other, dtype=torch.int64, device=ids.device)
        for o, k in slot_of.items():
            if 0 <= o <= hi:
                lut[o] = k
        return lut[flat], objects
    # The loop runs over the distinct ids in the image (a handful), not over pixels.
    lut = torch.tensor([slot_of.get(u, other) for u in present], dtype=torch.int64, device=ids.device)
    return lut[inverse], objects


def pixel_sets(masks: Tensor, object_ids: Sequence[int] | None = None, dtype: torch.dtype = torch.float32) -> PixelSets:
    """Prepare the background + object pixel sets of a frame (see :func:`component_losses`).

    masks: Tensor  # [M, H, W] bool stack, or [H, W] integer id image (0 = background)
    object_ids     # id image only: the objects to report, in order; default the sorted
                   # non-zero ids present
    dtype          # float dtype of the membership matrix (match the rendered images)
    """
    if isinstance(masks, np.ndarray):
        masks = torch.from_numpy(masks)
    if masks.dtype == torch.bool:
        if masks.ndim != 3:
            raise ValueError(f"pixel_sets: a bool mask stack must be [M, H, W], got {tuple(masks.shape)}")
        m, h, w = masks.shape
        flat = masks.reshape(m, h * w)
        background = ~flat.any(dim=0) if m else torch.ones(h * w, dtype=torch.bool, device=flat.device)
        member = torch.cat([background[None], flat], dim=0).to(dtype)
        return PixelSets(shape=(h, w), object_ids=None, n_objects=m, member=member)
    if masks.dtype.is_floating_point or masks.dtype.is_complex or masks.ndim != 2:
        raise ValueError(
            "pixel_sets: masks must be a bool [M, H, W] stack or an integer [H, W] id image, "
            f"got {masks.dtype} {tuple(masks.shape)}"
        )
    slots, objects = _slots_from_id_image(masks, object_ids)
    return PixelSets(shape=tuple(masks.shape), object_ids=tuple(objects), n_objects=len(objects), slots=slots)


def component_losses(
    rendered_rgb: Tensor,
    rendered_depth: Tensor,
    rgb: Tensor,
    depth: Tensor,
    masks: Tensor | PixelSets,
    lam: float,
    object_ids: Sequence[int] | None = None,
) -> Tensor:
    """The loss of the background and of every object, all at once (docs/design.md §4).

    rendered_rgb: Tensor    # [H, W, 3] in [0, 1], differentiable
    rendered_depth: Tensor  # [H, W] metres, differentiable
    rgb: Tensor             # [H, W, 3] observed colour in [0, 1]
    depth: Tensor           # [H, W] observed depth, metres (0 / NaN = invalid)
    masks                   # [M, H, W] bool, one mask per object (may overlap), or an
                            # [H, W] integer id image (0 = background, j = object j), or a
                            # :class:`PixelSets` from :func:`pixel_sets` (prepare it once per
                            # frame: the tracker calls this every iteration)
    lam: float              # lambda_a in [0, 1]
    object_ids              # id image only: the objects to report, in this order (an id
                            # absent from the image gives NaN); default: the sorted
                            # non-zero ids present
    returns: Tensor         # [1 + M]: index 0 the background (pixels outside every mask),
                            # then one entry per object in mask / ``object_ids`` order

    An empty set (an object absent from the image, a frame fully covered by masks) gives
    NaN: there is no evidence, and NaN cannot be mistaken for a small loss (its gradient
    is 0, so summing only the finite entries is safe). A set with no valid depth pixel
    uses lambda = 1 (photometric only). Pixels of an id image whose id is neither 0 nor
    listed belong to no reported set.
    """
    h, w = _check_images(rendered_rgb, rendered_depth, rgb, depth)
    lam = _check_lambda(lam)
    sets = masks if isinstance(masks, PixelSets) else pixel_sets(masks, object_ids, rendered_depth.dtype)
    if sets.shape != (h, w):
        raise ValueError(f"component_losses: masks are {sets.shape[0]}x{sets.shape[1]}, the images {h}x{w}")
    if sets.slots is not None and _use_compiled(rendered_rgb, rendered_depth, rgb, depth):
        sums = _SegmentSums.apply(rendered_rgb, rendered_depth, rgb, depth, sets.slots, sets.n_objects + 1)
        return combine_set_sums(sums.to(rendered_depth.dtype), lam)
    terms = _pixel_terms(rendered_rgb, rendered_depth, rgb, depth)  # [HW, 4]
    if sets.member is not None:
        # One matrix product gives every set's sums; overlapping masks count in each.
        sums = sets.member.to(device=terms.device, dtype=terms.dtype) @ terms
    else:
        slots = sets.slots.to(terms.device)
        sums = terms.new_zeros(sets.n_objects + 2, 4).index_add_(0, slots, terms)[:-1]  # drop "other"
    return combine_set_sums(sums, lam)


#: Set False to force the PyTorch path (the tests compare the two).
USE_COMPILED_SUMS = True


def _compiled():
    from gassidy_core.render.cpu import load_extension

    try:
        return load_extension()
    except RuntimeError:
        return None


def _use_compiled(*tensors: Tensor) -> bool:
    return (USE_COMPILED_SUMS and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)
            and _compiled() is not None)


class _SegmentSums(torch.autograd.Function):
    """The [n_sets, 4] segment sums of :func:`_pixel_terms` in one compiled pass
    (forward and backward); gradient to the rendered colour and depth only."""

    @staticmethod
    def forward(ctx, rendered_rgb: Tensor, rendered_depth: Tensor, rgb: Tensor, depth: Tensor, slots: Tensor,
                n_sets: int) -> Tensor:
        args = (rendered_rgb.detach().contiguous(), rendered_depth.detach().contiguous(), rgb.contiguous(),
                depth.contiguous(), slots.contiguous())
        ctx.save_for_backward(*args)
        return _compiled().segment_sums_forward(*args, int(n_sets))  # [n_sets, 4] float64

    @staticmethod
    def backward(ctx, grad_sums: Tensor):
        rr, rd, rgb, depth, slots = ctx.saved_tensors
        g_rgb, g_depth = _compiled().segment_sums_backward(grad_sums.contiguous(), rr, rd, rgb, depth, slots)
        return g_rgb.view_as(rr), g_depth.view_as(rd), None, None, None, None


def masked_loss(
    rendered_rgb: Tensor,
    rendered_depth: Tensor,
    rgb: Tensor,
    depth: Tensor,
    lam: float,
    id_image: Tensor | None = None,
    exclude_ids: Iterable[int] = (),
) -> Tensor:
    """The mapping loss L_m: L over every pixel whose id is not in ``exclude_ids`` (docs/design.md §5).

    rendered_rgb, rendered_depth, rgb, depth: as in :func:`component_losses`
    id_image: Tensor | None  # [H, W] integer (0 = background); None = no objects
    exclude_ids               # the ids whose pixels are masked out (the dynamic objects)
    returns: Tensor           # [] scalar

    Unlike :func:`component_losses`, an empty kept set returns 0 (still attached to the
    graph): a keyframe fully covered by dynamic objects adds nothing to the window's sum
    instead of turning it into NaN. No valid depth in the kept set -> lambda = 1.
    """
    h, w = _check_images(rendered_rgb, rendered_depth, rgb, depth)
    lam = _check_lambda(lam)
    excluded = sorted({int(i) for i in exclude_ids})
    keep = None   # [H*W] bool, None = every pixel
    if id_image is not None and excluded:
        if id_image.dtype.is_floating_point or id_image.dtype == torch.bool or tuple(id_image.shape) != (h, w):
            raise ValueError(
                f"masked_loss: id_image must be an integer [{h}, {w}] image, got {id_image.dtype} {tuple(id_image.shape)}"
            )
        bad = torch.as_tensor(excluded, dtype=id_image.dtype, device=id_image.device)
        keep = ~torch.isin(id_image.reshape(-1), bad)
    if _use_compiled(rendered_rgb, rendered_depth, rgb, depth):
        # One compiled pass over the pixels (set 0 = kept, 1 = excluded, dropped): at 640x480
        # the PyTorch terms below and their autograd nodes cost about a third of a mapping
        # iteration.
        slots = torch.zeros(h * w, dtype=torch.int64) if keep is None else (~keep).to(torch.int64)
        sums = _SegmentSums.apply(rendered_rgb, rendered_depth, rgb, depth, slots, 1)[0].to(rendered_depth.dtype)
    else:
        terms = _pixel_terms(rendered_rgb, rendered_depth, rgb, depth)  # [HW, 4]
        sums = terms.sum(dim=0) if keep is None else keep.to(terms.dtype) @ terms
    if float(sums[3].detach()) == 0:
        return sums.sum() * 0.0
    return combine_set_sums(sums[None], lam)[0]


def isotropic_scale_regulariser(log_scales: Tensor, count: int | None = None) -> Tensor:
    """MonoGS's isotropy term: mean over Gaussians and axes of |s - mean(s)|, s = exp(log_scales).

    log_scales: Tensor  # [N, 3] log-metres
    count               # average as over this many Gaussians (default N): a fit on a subset
                        # of a map's rows whose other rows are frozen keeps the whole set's
                        # gradient on its rows
    returns: Tensor     # [] scalar, metres; 0 for an empty map. The caller applies the weight
                        # (MonoGS uses 10). It keeps splats round, which stops needle-like
                        # Gaussians that fit the training views and smear in novel ones.
    """
    if log_scales.ndim != 2 or log_scales.shape[-1] != 3:
        raise ValueError(f"isotropic_scale_regulariser: log_scales must be [N, 3], got {tuple(log_scales.shape)}")
    if log_scales.shape[0] == 0:
        return log_scales.sum() * 0.0
    s = log_scales.exp()
    dev = (s - s.mean(dim=1, keepdim=True)).abs()
    return dev.mean() if count is None else dev.sum() / (3 * int(count))


def apply_exposure(color: Tensor, a: Tensor | float, b: Tensor | float) -> Tensor:
    """The affine brightness model of a camera with auto exposure: ``exp(a) * color + b``
    (MonoGS's per-frame exposure; a = b = 0 is the map's own brightness)."""
    if isinstance(a, float) and a == 0.0 and isinstance(b, float) and b == 0.0:
        return color
    gain = a.exp() if isinstance(a, Tensor) else float(np.exp(a))
    return color * gain + b


def remove_exposure(color: Tensor, a: float, b: float) -> Tensor:
    """The inverse of :func:`apply_exposure`: an image the camera took at exposure (a, b)
    in the map's own brightness, ``(color - b) * exp(-a)``."""
    if a == 0.0 and b == 0.0:
        return color
    return (color - b) * float(np.exp(-a))
