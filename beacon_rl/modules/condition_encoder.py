"""Condition encoders: map a sample TensorDict to the flat vector the U-Net is FiLM-conditioned on.

The policy holds one encoder and never looks at the keys itself, so a new input (a particle-set
encoder reading ("particles", "states")) is a new encoder registered in `CONDITION_ENCODERS`, with no
change to the policy or the trainer. An encoder owns its normalizers (fitted on the training split)
and may own trainable parameters (they are trained end to end with the diffusion loss).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from beacon_rl.modules.normalizer import MinMaxNormalizer


class ConditionEncoder(nn.Module):
    """Interface: `in_keys`, `out_dim`, `fit(train_td)` and `forward(td) -> [b, out_dim]`."""

    in_keys: list[NestedKey]
    out_dim: int

    def fit(self, td: TensorDictBase) -> None:
        raise NotImplementedError(f"{type(self).__name__} must implement fit(train_td)")

    def forward(self, td: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} must implement forward(td)")


class ObservationWindowEncoder(ConditionEncoder):
    """The paper's condition: the T_o observation window [b, T_o, obs_dim], min-max normalized per
    dimension, flattened to [b, T_o * obs_dim]."""

    def __init__(self, obs_dim: int, obs_horizon: int, key: NestedKey = "observation"):
        super().__init__()
        self.key = key
        self.in_keys = [key]
        self.obs_dim = obs_dim
        self.obs_horizon = obs_horizon
        self.out_dim = obs_dim * obs_horizon
        self.normalizer = MinMaxNormalizer(obs_dim)

    def _window(self, td: TensorDictBase) -> torch.Tensor:
        obs = td.get(self.key)
        expected = (self.obs_horizon, self.obs_dim)
        if tuple(obs.shape[-2:]) != expected:
            raise ValueError(
                f"condition key {self.key!r} must be an observation window of shape [b, {expected[0]}, "
                f"{expected[1]}] (T_o, obs_dim), got {tuple(obs.shape)}; append observation_window_transforms() "
                "to the env"
            )
        return obs

    def fit(self, td: TensorDictBase) -> None:
        self.normalizer.fit(self._window(td))

    def forward(self, td: TensorDictBase) -> torch.Tensor:
        return self.normalizer.normalize(self._window(td)).flatten(-2)


CONDITION_ENCODERS: dict[str, type[ConditionEncoder]] = {"observation_window": ObservationWindowEncoder}
