"""A gymnasium.Env over a batch-1 TorchRL env: numpy in, numpy out, for users outside TorchRL.

TorchRL's `register_gym` keeps the [1] batch dim on rewards and done flags and maps int64 specs
to float32 boxes, so its envs fail gymnasium's checker. Subclasses build the TorchRL env, declare
the observation space and convert one TensorDict row into (observation, info): the hidden state
and the episode metrics go into `info`, never into the observation.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp


class TorchRLGymAdapter(gymnasium.Env):
    """Base of the beacon/* gymnasium ids; subclasses set `observation_space` and implement `convert`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    action_names = ""  # e.g. "(dx, dy, dpsi, grip, pull)", for the shape error

    def __init__(self, env: EnvBase, render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"{type(self).__name__}: render_mode must be None or 'rgb_array', got {render_mode!r}")
        if tuple(env.batch_size) != (1,):
            raise ValueError(f"{type(self).__name__} wraps an env of batch size [1], got {list(env.batch_size)}")
        self.env, self.render_mode = env, render_mode
        space = env.action_spec.space
        self.action_space = spaces.Box(space.low[0].numpy(), space.high[0].numpy(), dtype=np.float32)
        self._td: TensorDictBase | None = None

    def convert(self, td: TensorDictBase) -> tuple[dict, dict]:
        """(observation, info) of one env row."""
        raise NotImplementedError

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        self._td = self.env.reset()
        return self.convert(self._td[0])

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        action = torch.as_tensor(np.asarray(action, dtype=np.float32))
        if tuple(action.shape) != self.action_space.shape:
            raise ValueError(
                f"{type(self).__name__} action must have shape {self.action_space.shape} {self.action_names}, "
                f"got {tuple(action.shape)}"
            )
        self._td.set("action", action[None])
        out = self.env.step(self._td)
        nxt = out["next"][0]
        obs, info = self.convert(nxt)
        self._td = step_mdp(out)
        return obs, float(nxt["reward"].item()), bool(nxt["terminated"].item()), bool(nxt["truncated"].item()), info

    def render(self):
        return self.env.render(0) if self.render_mode == "rgb_array" else None
