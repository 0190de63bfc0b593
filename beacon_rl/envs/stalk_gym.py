"""Single-env gymnasium view of StalkAlignEnv (numpy in and out), registered as beacon/StalkAlign-v0.

TorchRL's `register_gym` maps int64 specs to float32 boxes and keeps the [1] batch dim, so
its observations fail gymnasium's checker; this adapter exposes the policy-visible keys
as a Dict space and puts the hidden state and the metrics into `info`.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase

from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv

GYM_ID = "beacon/StalkAlign-v0"


class StalkAlignGymEnv(gymnasium.Env):
    """gymnasium.Env over a batch-1 StalkAlignEnv; obs = gripper, contact, contacts, prior."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: StalkAlignConfig | None = None, render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"StalkAlignGymEnv supports render_mode 'rgb_array' or None, got {render_mode!r}")
        self.env = StalkAlignEnv(config=config, batch_size=[1])
        self.render_mode = render_mode
        c = self.env.config
        f32 = lambda n: spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        self.observation_space = spaces.Dict(
            {
                "gripper": f32(4),
                "contact": spaces.Box(-1, 2, (1,), np.int64),
                "contacts": spaces.Box(0, c.max_steps, (1,), np.int64),
                "prior": spaces.Dict(
                    {"estimate": f32(6), "std": f32(5), "k": spaces.Box(0.0, 1.0, (1,), np.float32)}
                ),
            }
        )
        low, high = (b[0].cpu().numpy() for b in (self.env.action_spec.space.low, self.env.action_spec.space.high))
        self.action_space = spaces.Box(low, high, (4,), np.float32)

    def _convert(self, td: TensorDictBase) -> tuple[dict, dict]:
        td = td[0]
        obs = {
            "gripper": td["gripper"].numpy(),
            "contact": td["contact"].numpy(),
            "contacts": td["contacts"].numpy(),
            "prior": {key: td["prior", key].numpy() for key in ("estimate", "std", "k")},
        }
        info = {"truth_state": td["truth", "state"].numpy(), "metrics": {k: v.item() for k, v in td["metrics"].items()}}
        return obs, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        return self._convert(self.env.reset())

    def step(self, action):
        action = torch.as_tensor(np.asarray(action, dtype=np.float32))
        if action.shape != (4,):
            raise ValueError(f"StalkAlignGymEnv action must have shape (4,), got {tuple(action.shape)}")
        td = self.env.step(TensorDict({"action": action[None]}, batch_size=[1]))["next"]
        obs, info = self._convert(td)
        return obs, float(td["reward"].item()), bool(td["terminated"].item()), bool(td["truncated"].item()), info

    def render(self):
        return self.env.render(0) if self.render_mode == "rgb_array" else None
