"""Gymnasium view of one latched door (`beacon/LatchedDoor-v0`): numpy in, numpy out.

A `TorchRLGymAdapter` over `LatchedDoorEnv` with B = 1. Observation: a Dict with the env's
observation keys (proprio, grasp, attempt_H, o_H, attempt_D, o_D, latch_angle, handle_angle);
the hidden thresholds and the episode metrics go to `info` ("thresholds", "metrics").
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces
from tensordict import TensorDictBase

from beacon_rl.envs.gym_adapter import TorchRLGymAdapter
from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv

GYM_ID = "beacon/LatchedDoor-v0"
_FLAGS = ("attempt_H", "o_H", "attempt_D", "o_D")


class LatchedDoorGymEnv(TorchRLGymAdapter):
    """Single latched door with gymnasium's API; keyword arguments go to `LatchedDoorConfig`."""

    action_names = "(dx, dy, dpsi, grip, pull)"

    def __init__(self, render_mode: str | None = None, **config_kwargs):
        super().__init__(LatchedDoorEnv(LatchedDoorConfig(**config_kwargs)), render_mode)
        c = self.env.config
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

    def convert(self, td: TensorDictBase) -> tuple[dict, dict]:
        obs = {
            "proprio": td["proprio"].numpy().astype(np.float32),
            "grasp": int(td["grasp"][0]),
            **{k: td[k].numpy().astype(np.int8) for k in _FLAGS},
            "latch_angle": td["latch_angle"].numpy().astype(np.float32),
            "handle_angle": td["handle_angle"].numpy().astype(np.float32),
        }
        info = {
            "thresholds": td["truth", "thresholds"].numpy(),
            "metrics": {k: v.item() for k, v in td["metrics"].items()},
        }
        return obs, info


if GYM_ID not in gymnasium.registry:
    gymnasium.register(id=GYM_ID, entry_point=f"{__name__}:LatchedDoorGymEnv")
