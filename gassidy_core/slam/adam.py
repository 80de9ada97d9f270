"""Adam, twice: on the tracker's pose vector (numpy) and on the mapper's tensors (torch).

Both are torch.optim.Adam's update (betas 0.9 / 0.999, eps 1e-8, no weight decay,
tested against it). Neither is torch.optim itself:

- :class:`Adam`: the tracker steps an 8-vector tens of times per frame, where torch's
  per-call cost was most of the step.
- :class:`TensorAdam`: ``torch.optim.Adam``'s constructor imports ``torch._dynamo`` on
  first use, 2.1 s on the 2-core machine, paid by the first frame's mapping of every run
  (the viewer's first frame included). This is its CPU (single-tensor) update op for op,
  so a fit gives the same tensors bit for bit.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

BETA1, BETA2, EPS = 0.9, 0.999, 1e-8


class Adam:
    """Adam on one float64 vector with a learning rate per entry, in numpy."""

    def __init__(self, lr: np.ndarray):
        self.lr = np.array(lr, dtype=np.float64)  # [n] the rate of each entry; 0 freezes it
        self.m = np.zeros_like(self.lr)
        self.v = np.zeros_like(self.lr)
        self.t = 0

    def continued(self, lr: np.ndarray) -> "Adam":
        """A copy that goes on from these moment estimates with other learning rates."""
        new = Adam(lr)
        new.m, new.v, new.t = self.m.copy(), self.v.copy(), self.t
        return new

    def step(self, x: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """x after one step along ``grad`` (both [n])."""
        self.t += 1
        self.m = BETA1 * self.m + (1.0 - BETA1) * grad
        self.v = BETA2 * self.v + (1.0 - BETA2) * grad * grad
        bias1 = 1.0 - BETA1 ** self.t
        bias2 = 1.0 - BETA2 ** self.t
        denom = np.sqrt(self.v) / np.sqrt(bias2) + EPS
        return x - (self.lr / bias1) * self.m / denom


class TensorAdam:
    """Adam on tensors with one learning rate per group, as
    ``torch.optim.Adam([{"params": [t], "lr": lr}, ...])`` with its other defaults.

    groups: [(tensor, lr), ...]; a tensor whose ``.grad`` is None at a step is left
    alone and its step count does not advance (as torch's)."""

    def __init__(self, groups: list[tuple[Tensor, float]]):
        self.groups = [(p, float(lr)) for p, lr in groups]
        self._moments: dict[int, tuple[Tensor, Tensor]] = {}   # group -> (exp_avg, exp_avg_sq)
        self._steps = [0] * len(self.groups)                    # each group's steps taken

    def zero_grad(self) -> None:
        for p, _ in self.groups:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for k, (p, lr) in enumerate(self.groups):
            if p.grad is None:
                continue
            if k not in self._moments:
                self._moments[k] = (torch.zeros_like(p, memory_format=torch.preserve_format),
                                    torch.zeros_like(p, memory_format=torch.preserve_format))
            exp_avg, exp_avg_sq = self._moments[k]
            self._steps[k] += 1
            t = self._steps[k]
            grad = p.grad
            exp_avg.lerp_(grad, 1 - BETA1)
            exp_avg_sq.mul_(BETA2).addcmul_(grad, grad, value=1 - BETA2)
            step_size = lr / (1 - BETA1 ** t)
            denom = (exp_avg_sq.sqrt() / (1 - BETA2 ** t) ** 0.5).add_(EPS)
            p.addcdiv_(exp_avg, denom, value=-step_size)
