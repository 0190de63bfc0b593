"""Exponential moving average of the policy weights, used for validation, checkpoints' best.pt and evaluation."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """theta_ema <- d theta_ema + (1 - d) theta with the warm-up decay of diffusion_policy:
    d(step) = clamp(1 - (1 + step / inv_gamma)^-power, 0, max_decay); d(0) = 0 copies the weights.
    Buffers (the fitted normalizers) are copied, not averaged. `foreach`: the same update as
    multi-tensor ops over all parameters (bit-identical, fewer calls)."""

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        max_decay: float = 0.9999,
        foreach: bool = False,
    ):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.inv_gamma, self.max_decay, self.foreach = power, inv_gamma, max_decay, foreach
        self.updates = 0

    def decay(self, step: int) -> float:
        value = 1 - (1 + step / self.inv_gamma) ** -self.power
        return min(max(value, 0.0), self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay(self.updates)
        ema_params, params = list(self.model.parameters()), [p.detach() for p in model.parameters()]
        if self.foreach:
            torch._foreach_mul_(ema_params, d)
            torch._foreach_add_(ema_params, params, alpha=1 - d)
        else:
            for ema_p, p in zip(ema_params, params):
                ema_p.mul_(d).add_(p, alpha=1 - d)
        for ema_b, b in zip(self.model.buffers(), model.buffers()):
            ema_b.copy_(b)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])
