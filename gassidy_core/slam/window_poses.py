"""The window keyframes' poses and exposures as parameters of a mapping fit
(``mapping.optimise_poses``; MonoGS's back end optimises them with the map).

Each keyframe but the window's oldest (fixed: it holds the gauge, or the map and every pose
could drift together) gets a left update of its world-to-camera pose,
``exp((rho, phi)) @ T_w2c`` (float64, :func:`~gassidy_core.geometry.se3_exp`), and an additive
update of its exposure ``(a, b)``, each a tensor of its own in the mapper's Adam, so that a
keyframe not rendered in an iteration has no gradient and no step. The render's gradient on
its view matrix reaches the update through autograd. After the fit :meth:`WindowPoses.write_back`
puts the refined poses and exposures on the keyframes.
"""
from __future__ import annotations

import torch
from torch import Tensor

from gassidy_core.geometry import nearest_rigid, se3_exp

#: Adam rate of a keyframe's exposure update in mapping (the tracker's, EXPOSURE_LR).
EXPOSURE_LR = 0.01


class WindowPoses:
    """Pose and exposure updates of ``keyframes[1:]`` (``keyframes[0]`` is the gauge)."""

    def __init__(self, keyframes: list, lr_translation: float, lr_rotation: float):
        self.gauge = keyframes[0]
        self.free = {kf.index: kf for kf in keyframes[1:]}
        self.rho = {i: torch.zeros(3, dtype=torch.float64, requires_grad=True) for i in self.free}
        self.phi = {i: torch.zeros(3, dtype=torch.float64, requires_grad=True) for i in self.free}
        self.expo = {i: torch.zeros(2, dtype=torch.float32, requires_grad=True) for i in self.free}
        self.rates = (lr_translation, lr_rotation)

    def groups(self) -> list[tuple[Tensor, float]]:
        """(tensor, learning rate) of every update, for the mapper's Adam."""
        lr_t, lr_r = self.rates
        return [g for i in self.free for g in ((self.rho[i], lr_t), (self.phi[i], lr_r), (self.expo[i], EXPOSURE_LR))]

    def pose(self, kf) -> Tensor:
        """[4, 4] float32 world-to-camera pose to render ``kf`` from (differentiable)."""
        if kf.index not in self.free:
            return kf.T_w2c
        xi = torch.cat([self.rho[kf.index], self.phi[kf.index]])
        return (se3_exp(xi) @ kf.T_w2c.to(torch.float64)).to(torch.float32)

    def exposure(self, kf) -> tuple:
        """(log gain, bias) to render ``kf`` with (tensors for a free keyframe)."""
        if kf.index not in self.free:
            return kf.exposure
        d = self.expo[kf.index]
        return kf.exposure[0] + d[0], kf.exposure[1] + d[1]

    def write_back(self) -> dict[int, Tensor]:
        """Put the refined poses and exposures on the keyframes; returns
        ``{frame index: new world-to-camera pose [4, 4] float64}`` of those that moved."""
        moved: dict[int, Tensor] = {}
        with torch.no_grad():
            for i, kf in self.free.items():
                xi = torch.cat([self.rho[i], self.phi[i]])
                if not bool(torch.isfinite(xi).all()) or not bool(xi.any()):
                    continue   # never rendered (or broken): the tracked pose stands
                T = nearest_rigid(se3_exp(xi) @ kf.T_w2c.to(torch.float64))
                kf.T_w2c = T.to(torch.float32)
                d = self.expo[i]
                if bool(torch.isfinite(d).all()):
                    kf.exposure = (float(kf.exposure[0] + d[0]), float(kf.exposure[1] + d[1]))
                moved[kf.frame] = T
        return moved
