"""The tracking loss at one pose and its gradient on the pose (docs/design.md §4; paper §III-C).

Each tracking iteration evaluates every component's loss ``L_c`` (the background and each
object, :func:`gassidy_core.slam.losses.component_losses`) from a pose ``T`` and an
exposure ``(a, b)``, then the gradient of ``sum_c w_c L_c`` on the left update ``xi`` of the pose
``exp(xi) @ T_start`` and on ``(a, b)``. Two implementations of one contract:

- :class:`FusedPoseLoss` (the compiled CPU kernel): the render, the loss sums and their
  backward run as three compiled calls with no autograd graph between them; the pose,
  the per-set combination of the sums and the SE(3) chain rule are numpy. This is the
  tracker's hot loop, where a PyTorch graph of a few dozen small ops cost a third of each
  iteration.
- :class:`AutogradPoseLoss` (any backend: gsplat, the reference): the same quantities
  through ``render`` and autograd. It is also the oracle the fused one is tested against.

Poses, tangent vectors, losses and gradients cross the contract as numpy float64 arrays.

Pixels the map does not cover (rendered opacity <= ``COVERED_ALPHA``) take no part in the
depth term: their rendered depth is not a measurement of the pose.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from gassidy_core.camera import Intrinsics
from gassidy_core.geometry import se3_exp, se3_exp_np, se3_pose_gradient
from gassidy_core.render import (DEPTH_ALPHA_MIN, RenderOutput, RenderSettings, expected_depth, render,
                                 resolve_backend)
from gassidy_core.render.cpu_backend import PoseOnlyRender, camera_args, world_table
from gassidy_core.slam.losses import PixelSets, apply_exposure, combine_set_sums_and_gradient, component_losses

COVERED_ALPHA = 0.5


class AutogradPoseLoss:
    """The loss and its pose gradient through :func:`render` and autograd (any backend)."""

    def __init__(self, params: tuple[Tensor, ...], rgb: Tensor, depth_m: Tensor, sets: PixelSets, lam: float,
                 intrinsics: Intrinsics, settings: RenderSettings, exposure: bool):
        self.params, self.rgb, self.depth_m, self.sets, self.lam = params, rgb, depth_m, sets, lam
        self.intrinsics, self.settings, self.exposure = intrinsics, settings, exposure
        self._graph = None
        self.output: RenderOutput | None = None

    def evaluate(self, xi: np.ndarray, T_start: np.ndarray, expo: tuple[float, float], counts: bool = True) -> np.ndarray:
        """[1 + M] float64 losses at the world-to-camera pose ``se3_exp(xi) @ T_start``
        (xi [6], T_start [4, 4], float64 arrays) and the exposure ``expo`` (``counts``: as
        :meth:`FusedPoseLoss.evaluate`'s; this render always counts)."""
        xi = torch.tensor(np.asarray(xi, dtype=np.float64), requires_grad=True)
        ab = torch.tensor(expo, dtype=torch.float32, requires_grad=self.exposure)
        T = se3_exp(xi) @ torch.as_tensor(np.asarray(T_start, dtype=np.float64))
        out = render(*self.params, T.to(torch.float32), self.intrinsics, self.settings)
        depth_obs = torch.where(out.alpha.detach() > COVERED_ALPHA, self.depth_m, torch.zeros_like(self.depth_m))
        color = apply_exposure(out.color, ab[0], ab[1]) if self.exposure else out.color
        comp = component_losses(color, out.depth, self.rgb, depth_obs, self.sets, self.lam)
        self._graph = (comp, xi, ab)
        self.output = out
        return comp.detach().to(torch.float64).numpy()

    def gradient(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dL/dxi [6], dL/d(a, b) [2]), float64, of ``sum_c weights[c] * L_c`` at the last evaluation."""
        comp, xi, ab = self._graph
        loss = (torch.nan_to_num(comp, nan=0.0) * torch.as_tensor(np.asarray(weights), dtype=comp.dtype)).sum()
        wrt = [xi, ab] if self.exposure else [xi]
        grads = torch.autograd.grad(loss, wrt, allow_unused=True)
        g_xi = grads[0].numpy() if grads[0] is not None else np.zeros(6)
        g_ab = grads[1].double().numpy() if self.exposure and grads[1] is not None else np.zeros(2)
        return g_xi, g_ab


class FusedPoseLoss:
    """The same contract on the compiled CPU kernel, with no autograd between its calls."""

    def __init__(self, params: tuple[Tensor, ...], rgb: Tensor, depth_m: Tensor, sets: PixelSets, lam: float,
                 intrinsics: Intrinsics, settings: RenderSettings, exposure: bool):
        from gassidy_core.render.cpu import load_extension

        if sets.slots is None:
            raise ValueError("FusedPoseLoss needs the pixel sets of an id image (slots)")
        self.ext = load_extension()
        self.params = tuple(t.detach().float().contiguous() for t in params)
        self.rgb = rgb.float().contiguous()
        self.depth_m = depth_m.float().contiguous()
        self.slots = sets.slots.contiguous()
        self.n_sets = sets.n_objects + 1
        self.lam, self.intrinsics, self.settings, self.exposure = lam, intrinsics, settings, exposure
        self.cam_args = camera_args(intrinsics, settings)
        self.world = world_table(self.params)
        self._no_weights = np.zeros(self.n_sets)
        self._state = None

    def _gain_bias(self, expo: tuple[float, float]) -> tuple[float, float]:
        return (float(np.exp(np.float32(expo[0]))), float(expo[1])) if self.exposure else (1.0, 0.0)

    def evaluate(self, xi: np.ndarray, T_start: np.ndarray, expo: tuple[float, float], counts: bool = True) -> np.ndarray:
        """counts=False skips the per-Gaussian pixel counts (co-visibility), which only the
        render a phase ends on needs; :attr:`output` renders them if the last call skipped them."""
        T = se3_exp_np(xi) @ np.asarray(T_start, dtype=np.float64)
        view = PoseOnlyRender(self.params, torch.from_numpy(T.astype(np.float32)), self.intrinsics, self.settings,
                              self.cam_args, self.world, counts)
        gain, bias = self._gain_bias(expo)
        sums = self.ext.pose_terms_forward(view.color, view.depth_acc, view.alpha, self.rgb, self.depth_m,
                                           self.slots, self.n_sets, gain, bias, DEPTH_ALPHA_MIN, COVERED_ALPHA)
        self._state = (xi, T, view, sums.numpy(), gain, bias)
        return combine_set_sums_and_gradient(self._state[3], self.lam, self._no_weights)[0]

    def gradient(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xi, T, view, sums, gain, bias = self._state
        g_sums = torch.from_numpy(combine_set_sums_and_gradient(sums, self.lam, np.asarray(weights, np.float64))[1])
        g_color, g_depth, g_alpha, g_ab = self.ext.pose_terms_backward(
            g_sums, view.color, view.depth_acc, view.alpha, self.rgb, self.depth_m, self.slots, gain, bias,
            DEPTH_ALPHA_MIN, COVERED_ALPHA)
        g_xi = se3_pose_gradient(view.viewmat_gradient(g_color, g_depth, g_alpha), T, xi)
        return g_xi, (g_ab.numpy() if self.exposure else np.zeros(2))

    @property
    def output(self) -> RenderOutput | None:
        """The last evaluation's render (colour without the exposure, as :func:`render`)."""
        if self._state is None:
            return None
        view = self._state[2]
        if not view.has_counts:   # the same render, now with its counts
            view = PoseOnlyRender(self.params, view.viewmat, self.intrinsics, self.settings, self.cam_args, self.world)
        return RenderOutput(view.color, expected_depth(view.depth_acc, view.alpha), view.alpha, view.counts, "cpu",
                            view.n_rejected)


def pose_loss(params: tuple[Tensor, ...], rgb: Tensor, depth_m: Tensor, sets: PixelSets, lam: float,
              intrinsics: Intrinsics, settings: RenderSettings, exposure: bool):
    """The fused loss where the compiled CPU kernel renders and the sets are an id image's,
    else the autograd one."""
    fused = sets.slots is not None and resolve_backend(settings.backend, params[0].device) == "cpu"
    cls = FusedPoseLoss if fused else AutogradPoseLoss
    return cls(params, rgb, depth_m, sets, lam, intrinsics, settings, exposure)
