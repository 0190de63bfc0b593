"""Batched TorchRL envs of beacon_rl; importing this registers the gymnasium ids."""

import gymnasium

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.envs.latched_door_gym import GYM_ID as LATCHED_DOOR_GYM_ID  # registers beacon/LatchedDoor-v0
from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv
from beacon_rl.envs.stalk_gym import GYM_ID as STALK_ALIGN_GYM_ID
from beacon_rl.envs.stalk_gym import StalkAlignGymEnv
from beacon_rl.envs.stalk_render import render_stalk

if STALK_ALIGN_GYM_ID not in gymnasium.registry:
    gymnasium.register(STALK_ALIGN_GYM_ID, entry_point=StalkAlignGymEnv)

__all__ = [
    "StalkAlignConfig",
    "StalkAlignEnv",
    "StalkAlignGymEnv",
    "STALK_ALIGN_GYM_ID",
    "render_stalk",
    "LatchedDoorConfig",
    "LatchedDoorEnv",
    "LATCHED_DOOR_GYM_ID",
]
