"""An in-memory dataset that follows the row-dataset contract, with synthetic demonstrations.

For tests and benchmarks of the policy and trainer without collected demonstrations. The contract
(as `RowDataset`): `len(ds)`, `ds.episode_index` [M], `ds[idx]` -> TensorDict [b] with
"observation" [b, T_o, obs_dim] and "action" [b, T_p, act_dim], `ds.manifest`, `ds.row`, `ds.to(device)`
(the samples gathered there from then on).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict


class TensorRowDataset:
    """Samples held as tensors: observation [M, T_o, D], action [M, T_p, A], episode_index [M]."""

    def __init__(
        self, observation: torch.Tensor, action: torch.Tensor, episode_index: torch.Tensor, manifest: dict, row: str
    ):
        if not observation.shape[0] == action.shape[0] == episode_index.shape[0]:
            raise ValueError("observation, action and episode_index must have the same number of samples")
        self.observation, self.action = observation, action
        self.episode_index = episode_index.long()
        self.manifest, self.row = manifest, row

    def to(self, device) -> TensorRowDataset:
        self.observation, self.action = self.observation.to(device), self.action.to(device)
        return self

    def __len__(self) -> int:
        return self.observation.shape[0]

    def __getitem__(self, idx: torch.Tensor) -> TensorDict:
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.observation.device).reshape(-1)
        return TensorDict(
            observation=self.observation[idx], action=self.action[idx], batch_size=[idx.shape[0]], device=idx.device
        )


def synthetic_row_dataset(
    episodes: int = 8,
    steps_per_episode: int = 32,
    obs_dim: int = 6,
    action_dim: int = 3,
    obs_horizon: int = 2,
    pred_horizon: int = 4,
    bimodal: bool = False,
    seed: int = 0,
    row: str = "synthetic",
) -> TensorRowDataset:
    """Demonstrations whose action chunk is a smooth function of the observation window.

    With `bimodal`, every observation is the same and each chunk is constant at +0.8 or -0.8
    (a fair coin per sample) in every action dimension: a two-mode target that a unimodal
    regressor would average to 0.
    """
    g = torch.Generator().manual_seed(seed)
    m = episodes * steps_per_episode
    episode_index = torch.arange(episodes).repeat_interleave(steps_per_episode)
    if bimodal:
        observation = torch.zeros(m, obs_horizon, obs_dim)
        sign = torch.randint(0, 2, (m, 1, 1), generator=g).float() * 2 - 1
        action = (0.8 * sign).expand(m, pred_horizon, action_dim).clone()
    else:
        observation = torch.rand(m, obs_horizon, obs_dim, generator=g) * 4 - 2
        mix = torch.randn(obs_horizon * obs_dim, action_dim, generator=g) / (obs_horizon * obs_dim) ** 0.5
        base = torch.tanh(observation.flatten(1) @ mix)  # [m, A]
        ramp = torch.linspace(0, 1, pred_horizon)[None, :, None]
        action = base[:, None, :] * (1 - 0.5 * ramp)
    manifest = {"synthetic": True, "episodes": episodes, "steps": m, "bimodal": bimodal, "seed": seed}
    return TensorRowDataset(observation, action, episode_index, manifest, row)
