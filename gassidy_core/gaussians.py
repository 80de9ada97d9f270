"""The Gaussian map: per-Gaussian tensors plus the object and keyframe each belongs to.

Parameters are stored in the unconstrained space the optimiser works in (log-scales,
opacity logits; quaternions are unit on creation and the renderer normalises them again
after optimiser steps), as in 3DGS; the constrained values are
the properties :attr:`GaussianMap.scales` and :attr:`GaussianMap.opacities`. Colours are
plain linear RGB (no spherical harmonics): SLAM maps are seen from nearby viewpoints,
and the PLY writer converts to the SH degree-0 coefficients other viewers expect.

Structural edits (:meth:`add`, :meth:`prune`) replace the tensors with new leaf tensors
that keep each field's ``requires_grad`` flag; an optimiser built over the old tensors
must be rebuilt (or its state pruned the same way) afterwards.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable

import torch
from torch import Tensor

__all__ = ["GaussianMap"]

#: Fields optimised by the mapper, in a fixed order.
FLOAT_FIELDS = ("means", "log_scales", "quats", "colors", "opacity_logits")
#: Bookkeeping fields, int64, never optimised.
ID_FIELDS = ("object_ids", "keyframe_ids", "uids")
#: Trailing shape of every field.
FIELD_SHAPES: dict[str, tuple[int, ...]] = {
    "means": (3,),
    "log_scales": (3,),
    "quats": (4,),
    "colors": (3,),
    "opacity_logits": (),
    "object_ids": (),
    "keyframe_ids": (),
    "uids": (),
}

BACKGROUND_ID = 0


@dataclass(eq=False)
class GaussianMap:
    """N anisotropic Gaussians. All tensors share one device; float fields share one dtype.

    ``object_ids``: the persistent instance id of the object a Gaussian was created on
    (``BACKGROUND_ID`` = 0 for the static background), used to prune an object's
    Gaussians when it is judged dynamic. ``keyframe_ids``: index of the keyframe that
    created the Gaussian (mapping windows and debugging). ``uids``: a unique id per
    Gaussian, assigned by the map (fresh ids for every :meth:`add`, never reused after
    :meth:`prune`), so sets of Gaussians seen from different frames (keyframe
    co-visibility) can be compared while the map grows and shrinks. Not stored in PLY.
    """

    means: Tensor           # [N, 3] world coordinates, metres
    log_scales: Tensor      # [N, 3] log of the per-axis standard deviation, log-metres
    quats: Tensor           # [N, 4] (w, x, y, z), unit length
    colors: Tensor          # [N, 3] linear RGB in [0, 1]
    opacity_logits: Tensor  # [N]    logit of the opacity
    object_ids: Tensor      # [N]    int64, 0 = background
    keyframe_ids: Tensor    # [N]    int64
    uids: Tensor | None = None  # [N] int64; None = assign 0..N-1

    def __post_init__(self) -> None:
        if self.uids is None:
            self.uids = torch.arange(self.means.shape[0], dtype=torch.int64, device=self.means.device)
        self._next_uid = int(self.uids.max()) + 1 if self.uids.numel() else 0

    # ------------------------------------------------------------------ construction

    @classmethod
    def empty(cls, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> "GaussianMap":
        """A map with no Gaussians (N = 0)."""
        kw = {"device": device, "dtype": dtype}
        ids = {"device": device, "dtype": torch.int64}
        return cls(
            means=torch.zeros(0, 3, **kw),
            log_scales=torch.zeros(0, 3, **kw),
            quats=torch.zeros(0, 4, **kw),
            colors=torch.zeros(0, 3, **kw),
            opacity_logits=torch.zeros(0, **kw),
            object_ids=torch.zeros(0, **ids),
            keyframe_ids=torch.zeros(0, **ids),
        )

    @classmethod
    def from_points(
        cls,
        points: Tensor,
        colors: Tensor,
        scales: Tensor,
        object_ids: Tensor | int,
        keyframe_id: int,
        opacity: float = 0.5,
    ) -> "GaussianMap":
        """Gaussians initialised at points (identity rotation, uniform opacity).

        points: Tensor  # [N, 3] world coordinates, metres; sets device and dtype
        colors: Tensor  # [N, 3] linear RGB in [0, 1]
        scales: Tensor  # [N] isotropic or [N, 3] per-axis standard deviations, metres (> 0)
        object_ids: Tensor | int  # [N] int, or one id for all points
        keyframe_id: int  # the keyframe creating these Gaussians
        opacity: float  # initial opacity in (0, 1)
        """
        if points.ndim != 2 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape [N, 3], got {tuple(points.shape)}")
        if not 0.0 < opacity < 1.0:
            raise ValueError(f"opacity must be in (0, 1), got {opacity}")
        n, dtype, device = points.shape[0], points.dtype, points.device
        scales = torch.as_tensor(scales, dtype=dtype, device=device)
        if scales.shape == (n,):
            scales = scales[:, None].expand(n, 3)
        if scales.shape != (n, 3):
            raise ValueError(f"scales must have shape [N] or [N, 3] with N = {n}, got {tuple(scales.shape)}")
        if n and not bool((scales > 0).all()):
            raise ValueError("scales must be positive (they are stored as logarithms)")
        if isinstance(object_ids, int):
            obj = torch.full((n,), object_ids, dtype=torch.int64, device=device)
        else:
            obj = torch.as_tensor(object_ids, device=device).to(torch.int64)
        quats = torch.zeros(n, 4, dtype=dtype, device=device)
        quats[:, 0] = 1.0
        logit = torch.logit(torch.tensor(opacity, dtype=torch.float64)).item()
        gmap = cls(
            means=points.detach().clone(),
            log_scales=torch.log(scales).contiguous(),
            quats=quats,
            colors=torch.as_tensor(colors, dtype=dtype, device=device).detach().clone(),
            opacity_logits=torch.full((n,), logit, dtype=dtype, device=device),
            object_ids=obj.clone(),
            keyframe_ids=torch.full((n,), int(keyframe_id), dtype=torch.int64, device=device),
        )
        gmap.validate()
        return gmap

    # ------------------------------------------------------------------ basic properties

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def opacities(self) -> Tensor:
        """[N] opacity in (0, 1)."""
        return torch.sigmoid(self.opacity_logits)

    @property
    def scales(self) -> Tensor:
        """[N, 3] per-axis standard deviation, metres."""
        return torch.exp(self.log_scales)

    def parameters(self) -> dict[str, Tensor]:
        """The optimisable float tensors by name (build optimiser param groups from these)."""
        return {name: getattr(self, name) for name in FLOAT_FIELDS}

    def _tensors(self) -> dict[str, Tensor]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    # ------------------------------------------------------------------ checks

    def validate(self) -> None:
        """Raise ValueError naming the first field with a bad shape, dtype or device."""
        n = len(self)
        for name, t in self._tensors().items():
            if not isinstance(t, Tensor):
                raise ValueError(f"GaussianMap.{name} must be a tensor, got {type(t).__name__}")
            expected = (n, *FIELD_SHAPES[name])
            if tuple(t.shape) != expected:
                raise ValueError(f"GaussianMap.{name} has shape {tuple(t.shape)}, expected {expected} (N = {n})")
            if t.device != self.device:
                raise ValueError(f"GaussianMap.{name} is on {t.device}, the map is on {self.device}")
            if name in ID_FIELDS:
                if t.dtype != torch.int64:
                    raise ValueError(f"GaussianMap.{name} must be int64, got {t.dtype}")
            elif t.dtype != self.dtype:
                raise ValueError(f"GaussianMap.{name} has dtype {t.dtype}, the map's float dtype is {self.dtype}")
        if not self.dtype.is_floating_point:
            raise ValueError(f"GaussianMap.means must be floating point, got {self.dtype}")

    def _check_mask(self, mask: Tensor) -> Tensor:
        if not isinstance(mask, Tensor) or mask.dtype != torch.bool or mask.shape != (len(self),):
            got = f"{mask.dtype} {tuple(mask.shape)}" if isinstance(mask, Tensor) else type(mask).__name__
            raise ValueError(f"mask must be a bool tensor of shape ({len(self)},), got {got}")
        return mask.to(self.device)

    # ------------------------------------------------------------------ copies and edits

    def _map(self, fn) -> "GaussianMap":  # noqa: ANN001 - Tensor -> Tensor
        copy = GaussianMap(**{name: fn(t) for name, t in self._tensors().items()})
        copy._next_uid = self._next_uid  # a copy must not hand out uids this map already used
        return copy

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "GaussianMap":
        """A map on ``device`` (and float fields cast to ``dtype``); ids stay int64."""
        def move(t: Tensor) -> Tensor:
            target = dtype if dtype is not None and t.is_floating_point() else t.dtype
            return t.to(device=device if device is not None else t.device, dtype=target)

        return self._map(move)

    def clone(self) -> "GaussianMap":
        """A deep copy, detached from any autograd graph."""
        return self._map(lambda t: t.detach().clone())

    def select(self, mask: Tensor) -> "GaussianMap":
        """A copy of the Gaussians where ``mask`` [N] bool is True."""
        mask = self._check_mask(mask)
        return self._map(lambda t: t.detach()[mask].clone())

    def select_objects(self, ids: Iterable[int] | Tensor) -> Tensor:
        """[N] bool: True for Gaussians whose object id is in ``ids``."""
        ids_t = torch.as_tensor(list(ids) if not isinstance(ids, Tensor) else ids, dtype=torch.int64, device=self.device)
        return torch.isin(self.object_ids, ids_t.reshape(-1))

    def _replace_tensors(self, new: dict[str, Tensor]) -> None:
        for name, t in new.items():
            old = getattr(self, name)
            setattr(self, name, t.detach().requires_grad_(old.requires_grad) if t.is_floating_point() else t)

    def add(self, other: "GaussianMap") -> None:
        """Append ``other``'s Gaussians in place (same device and float dtype required)."""
        if other.device != self.device:
            raise ValueError(f"cannot add a map on {other.device} to a map on {self.device}")
        if other.dtype != self.dtype:
            raise ValueError(f"cannot add a {other.dtype} map to a {self.dtype} map")
        other.validate()
        fresh = torch.arange(self._next_uid, self._next_uid + len(other), dtype=torch.int64, device=self.device)
        self._next_uid += len(other)
        with torch.no_grad():
            self._replace_tensors({
                name: torch.cat([t, fresh if name == "uids" else getattr(other, name)], 0)
                for name, t in self._tensors().items()
            })

    def prune(self, mask: Tensor) -> int:
        """Remove the Gaussians where ``mask`` [N] bool is True, in place; returns how many."""
        mask = self._check_mask(mask)
        removed = int(mask.sum())
        if removed:
            keep = ~mask
            with torch.no_grad():
                self._replace_tensors({name: t[keep] for name, t in self._tensors().items()})
        return removed

    def __repr__(self) -> str:
        n_obj = int(torch.unique(self.object_ids).numel()) if len(self) else 0
        return f"GaussianMap(N={len(self)}, objects={n_obj}, device={self.device}, dtype={self.dtype})"
