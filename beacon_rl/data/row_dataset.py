"""The training view of a demonstration dataset: (observation window, action chunk) per step.

Every step t of every episode is one sample: the observations o_{t-T_o+1..t} (the first
observation repeated before the episode start) and the actions a_{t..t+T_p-1} (the last
action repeated after the episode end), as diffusion_policy pads them. Windows never cross
an episode boundary. Samples are gathered by index from the memory-mapped steps, so the
particle clouds of the encoder row are not copied T_o times.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from beacon_rl.data.dataset_store import DatasetError, episode_bounds, load_dataset
from beacon_rl.files import UserError


def flat_features(steps: TensorDictBase, keys: Sequence) -> torch.Tensor:
    """Concatenate the given per-step keys into one float [S, D] tensor (ints cast to float)."""
    return torch.cat([steps.get(k).reshape(steps.shape[0], -1).to(torch.float32) for k in keys], dim=-1)


class RowDataset:
    """Samples of one table row: "observation" [b, T_o, D], "action" [b, T_p, A], extra window keys."""

    def __init__(
        self,
        steps: TensorDictBase,
        manifest: dict,
        row: str,
        observation_keys: Sequence,
        window_keys: Sequence = (),
        obs_horizon: int = 2,
        pred_horizon: int = 4,
    ):
        missing = [k for k in [*observation_keys, *window_keys, "action"] if k not in steps.keys(True)]
        if missing:
            raise DatasetError(f"dataset has no key(s) {missing} needed by row {row!r}")
        self.row, self.manifest = row, manifest
        self.observation_keys, self.window_keys = tuple(observation_keys), tuple(window_keys)
        self.obs_horizon, self.pred_horizon = obs_horizon, pred_horizon
        self._windows = {key: steps.get(key) for key in window_keys}
        self._observation = flat_features(steps, observation_keys)
        self._action = steps.get("action").to(torch.float32)
        for name, values in (("observation", self._observation), ("action", self._action)):
            if not bool(torch.isfinite(values).all()):  # one NaN makes every loss and normalizer NaN
                raise DatasetError(f"the dataset's {name} keys of row {row!r} hold NaN or infinite values")
        self.episode_index = steps.get("episode").clone()
        first, last = episode_bounds(self.episode_index)
        longest = int((last - first).max()) + 1
        for name, value in (("obs_horizon", obs_horizon), ("pred_horizon", pred_horizon)):
            if not 1 <= value <= longest:  # a longer window only repeats the episode's first or last step
                raise UserError(f"{name} must be in [1, {longest}] (the longest episode of the dataset), got {value}")
        t = torch.arange(steps.shape[0])
        self._obs_idx = torch.maximum(t[:, None] - torch.arange(obs_horizon - 1, -1, -1), first[:, None])
        self._act_idx = torch.minimum(t[:, None] + torch.arange(pred_horizon), last[:, None])

    def to(self, device) -> RowDataset:
        """Moves the samples' tensors (the window keys' steps included) to `device`, where batches are then
        gathered; the episode index (the train/validation split's) stays on the CPU."""
        self._observation, self._action = self._observation.to(device), self._action.to(device)
        self._obs_idx, self._act_idx = self._obs_idx.to(device), self._act_idx.to(device)
        self._windows = {key: value.to(device) for key, value in self._windows.items()}
        return self

    @property
    def observation_dim(self) -> int:
        return self._observation.shape[-1]

    @property
    def action_dim(self) -> int:
        return self._action.shape[-1]

    def __len__(self) -> int:
        return self._observation.shape[0]

    def __getitem__(self, idx: torch.Tensor) -> TensorDict:
        idx = torch.as_tensor(idx, dtype=torch.long, device=self._obs_idx.device).reshape(-1)
        obs_idx, act_idx = self._obs_idx[idx], self._act_idx[idx]
        out = TensorDict(
            {"observation": self._observation[obs_idx], "action": self._action[act_idx]},
            batch_size=[idx.shape[0]],
            device=obs_idx.device,
        )
        for key, value in self._windows.items():
            out.set(key, value[obs_idx.reshape(-1)].reshape(*obs_idx.shape, *value.shape[1:]).to(torch.float32))
        return out


def load_row_dataset(data_dir, row, obs_horizon: int = 2, pred_horizon: int = 4) -> RowDataset:
    """The samples of a table row (a tasks.RowSpec: its name, domain, train and window keys) from a
    dataset folder written by `beacon collect`."""
    steps, manifest = load_dataset(data_dir)
    if manifest.get("domain") != row.domain:
        raise DatasetError(
            f"row {row.name!r} belongs to the {row.domain} domain, {data_dir} holds {manifest.get('domain')}"
        )
    return RowDataset(steps, manifest, row.name, row.train_keys, row.window_keys, obs_horizon, pred_horizon)
