"""Single-env gymnasium view of StalkAlignEnv (numpy in and out), registered as beacon/StalkAlign-v0.

The observation is a Dict of the policy-visible keys (gripper, contact, contacts, prior); the
hidden state and the metrics go into `info`.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from tensordict import TensorDictBase

from beacon_rl.envs.gym_adapter import TorchRLGymAdapter
from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv

GYM_ID = "beacon/StalkAlign-v0"


class StalkAlignGymEnv(TorchRLGymAdapter):
    """gymnasium.Env over a batch-1 StalkAlignEnv; obs = gripper, contact, contacts, prior."""

    action_names = "(dx_local, dy_local, dtheta, e)"

    def __init__(self, config: StalkAlignConfig | None = None, render_mode: str | None = None):
        super().__init__(StalkAlignEnv(config), render_mode)
        c = self.env.config
        f32 = lambda n: spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        self.observation_space = spaces.Dict(
            {
                "gripper": f32(4),
                "contact": spaces.Box(-1, 2, (1,), np.int64),
                "contacts": spaces.Box(0, c.max_steps, (1,), np.int64),
                "prior": spaces.Dict({"estimate": f32(6), "std": f32(5), "k": spaces.Box(0.0, 1.0, (1,), np.float32)}),
            }
        )

    def convert(self, td: TensorDictBase) -> tuple[dict, dict]:
        obs = {
            "gripper": td["gripper"].numpy(),
            "contact": td["contact"].numpy(),
            "contacts": td["contacts"].numpy(),
            "prior": {key: td["prior", key].numpy() for key in ("estimate", "std", "k")},
        }
        info = {"truth_state": td["truth", "state"].numpy(), "metrics": {k: v.item() for k, v in td["metrics"].items()}}
        return obs, info
