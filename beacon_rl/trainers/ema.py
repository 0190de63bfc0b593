"""Exponential moving average of the policy weights, used for validation, checkpoints' best.pt and evaluation."""

from __future__ import annotations

import copy

import torch
from torch import nn

from beacon_rl.fast.flat_parameters import flat_view, flatten_parameters


class EMA:
    """theta_ema <- d theta_ema + (1 - d) theta with the warm-up decay of diffusion_policy:
    d(step) = clamp(1 - (1 + step / inv_gamma)^-power, 0, max_decay); d(0) = 0 copies the weights.
    Buffers (the fitted normalizers) are copied, not averaged. `flat`: the copy's parameters live in
    one flat buffer (`flatten_parameters`), so that when the model's do too the update is the same
    two ops over all of them at once (bit-identical to the per-parameter loop, one call each)."""

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        max_decay: float = 0.9999,
        flat: bool = False,
    ):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.inv_gamma, self.max_decay = power, inv_gamma, max_decay
        self.values = flatten_parameters(self.model, grads=False)[0] if flat else None
        self._model_values: torch.Tensor | None = None  # flat_view of the model's parameters, found once
        self.updates = 0

    def decay(self, step: int) -> float:
        value = 1 - (1 + step / self.inv_gamma) ** -self.power
        return min(max(value, 0.0), self.max_decay)

    def _pairs(self, model: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(EMA tensor, model tensor) pairs to average: the two flat buffers when both are flat, else per parameter."""
        params = [p.detach() for p in model.parameters()]
        if self.values is not None:
            source = self._model_values
            if source is None or source.data_ptr() != params[0].data_ptr():
                source = self._model_values = flat_view(params)
            if source is not None and source.numel() == self.values.numel():
                return [(self.values, source)]
        return list(zip(self.model.parameters(), params))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay(self.updates)
        for ema_p, p in self._pairs(model):
            ema_p.mul_(d).add_(p, alpha=1 - d)
        for ema_b, b in zip(self.model.buffers(), model.buffers()):
            ema_b.copy_(b)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])
