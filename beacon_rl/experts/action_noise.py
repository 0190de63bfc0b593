"""Demonstrations with recovery (DART, Laskey et al. 2017): execute the expert's action plus seeded noise.

A scripted demonstrator never leaves its own path, so a policy that drifts off it meets states no
demonstration shows. `ActionNoise` wraps a demonstrator: the env executes the noisy action, and the
expert's clean action (what it would do in the state the noise led to) is kept as the label.

Noise goes on the continuous motion components only, the first three of both domains' actions
(stalk: dx_local, dy_local, dtheta; door: dx, dy, dpsi), as N(0, (sigma * bound)^2) with `bound`
the component's upper action bound (max translation / rotation per step), and the result is
clamped to the action bounds. The discrete commands (stalk: deploy; door: grip, pull) stay the
expert's: a noisy deploy would end the episode, a noisy grip would drop the part, neither a state
to recover from.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from beacon_rl.seeding import drawn_for

EXECUTED_ACTION = "executed_action"  # what the env ran, recorded beside the label "action"
EXPERT_ACTION = "expert_action"  # the clean action while collecting, before it becomes the label
MOTION_DIMS = 3


class ActionNoise(TensorDictModuleBase):
    """Runs `expert`, keeps its action under "expert_action" and writes action + noise to "action"."""

    def __init__(self, expert: TensorDictModuleBase, sigma: float, low: torch.Tensor, high: torch.Tensor, seed: int):
        super().__init__()
        if not sigma >= 0:
            raise ValueError(f"action noise sigma must be >= 0, got {sigma!r}")
        self.expert, self.sigma = expert, float(sigma)
        self.in_keys, self.out_keys = list(expert.in_keys), ["action", EXPERT_ACTION]
        self.register_buffer("low", low.reshape(-1, low.shape[-1])[0].clone())
        self.register_buffer("high", high.reshape(-1, high.shape[-1])[0].clone())
        self.generator = torch.Generator().manual_seed(seed)  # on the CPU: the same noise on every device

    def noise(self, shape: torch.Size) -> torch.Tensor:
        """The next draw of noise [*shape], zero outside the motion components."""
        scale = torch.zeros_like(self.high)
        scale[:MOTION_DIMS] = self.sigma * self.high[:MOTION_DIMS]
        draw = drawn_for(self.high, self.generator, torch.randn, shape, dtype=self.high.dtype)
        return draw * scale

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.expert(tensordict)
        clean = tensordict.get("action")
        noisy = (clean + self.noise(clean.shape).to(clean.dtype)).clamp(self.low, self.high)
        tensordict.set(EXPERT_ACTION, clean)
        tensordict.set("action", noisy)
        return tensordict


def as_labelled(episode: TensorDictBase) -> TensorDictBase:
    """A recorded noisy episode with the expert's clean action as "action" and the executed one beside it."""
    episode.rename_key_("action", EXECUTED_ACTION)
    episode.rename_key_(EXPERT_ACTION, "action")
    return episode
