"""Gymnasium view of one latched door (`beacon/LatchedDoor-v0`): numpy in, numpy out.

A thin adapter over `LatchedDoorEnv` with B = 1 rather than TorchRL's `register_gym`,
whose wrapper returns reward and done flags as [1]-arrays that gymnasium's checker
rejects. Observation: a Dict with the env's observation keys (proprio, grasp, attempt_H,
o_H, attempt_D, o_D, latch_angle, handle_angle); the hidden thresholds and the episode
metrics go to `info` ("thresholds", "metrics"), never into the observation.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv

GYM_ID = "beacon/LatchedDoor-v0"
_FLAGS = ("attempt_H", "o_H", "attempt_D", "o_D")


class LatchedDoorGymEnv(gymnasium.Env):
    """Single latched door with gymnasium's API; keyword arguments go to `LatchedDoorConfig`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **config_kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.door = LatchedDoorEnv(1, LatchedDoorConfig(**config_kwargs))
        spec = self.door.action_spec.space
        self.action_space = spaces.Box(spec.low[0].numpy(), spec.high[0].numpy(), dtype=np.float32)
        c = self.door.config
        w, limit = c.workspace, c.part_limit
        angle = spaces.Box(-limit, limit, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "proprio": spaces.Box(
                    np.array([-w, -w, -limit, 0.0], np.float32), np.array([w, w, limit, 1.0], np.float32)
                ),
                "grasp": spaces.Discrete(3),
                **{k: spaces.MultiBinary(1) for k in _FLAGS},
                "latch_angle": angle,
                "handle_angle": angle,
            }
        )
        self._td: TensorDict | None = None

    def _convert(self, td: TensorDict) -> tuple[dict, dict]:
        obs = {
            "proprio": td["proprio"][0].numpy().astype(np.float32),
            "grasp": int(td["grasp"][0, 0]),
            **{k: td[k][0].numpy().astype(np.int8) for k in _FLAGS},
            "latch_angle": td["latch_angle"][0].numpy().astype(np.float32),
            "handle_angle": td["handle_angle"][0].numpy().astype(np.float32),
        }
        info = {
            "thresholds": td["truth", "thresholds"][0].numpy(),
            "metrics": {k: v[0].item() for k, v in td["metrics"].items()},
        }
        return obs, info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.door.set_seed(seed)
        self._td = self.door.reset()
        return self._convert(self._td)

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        action = torch.as_tensor(np.asarray(action, dtype=np.float32))
        if action.shape != (5,):
            raise ValueError(f"action must have shape (5,) = (dx, dy, dpsi, grip, pull), got {tuple(action.shape)}")
        self._td.set("action", action[None])
        out = self.door.step(self._td)
        nxt = out["next"]
        obs, info = self._convert(nxt)
        reward = float(nxt["reward"][0, 0])
        terminated, truncated = bool(nxt["terminated"][0, 0]), bool(nxt["truncated"][0, 0])
        self._td = step_mdp(out)
        return obs, reward, terminated, truncated, info

    def render(self):
        return self.door.render(0) if self.render_mode == "rgb_array" else None


if GYM_ID not in gymnasium.registry:
    gymnasium.register(id=GYM_ID, entry_point=f"{__name__}:LatchedDoorGymEnv")
