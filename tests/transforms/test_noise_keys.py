"""NoiseKeys: a key per env and episode, a step count per episode, both carried in the TensorDict."""

import torch
from torchrl.envs import TransformedEnv

from beacon_rl.envs.latched_door import LatchedDoorEnv
from beacon_rl.seeding import env_keys, fold_in
from beacon_rl.transforms.noise_keys import NOISE_KEY, NOISE_STEP_KEY, NoiseKeys


def test_keys_follow_each_envs_episodes_and_steps():
    env = TransformedEnv(LatchedDoorEnv(num_envs=3, seed=0), NoiseKeys([7, 8, 9]))
    td = env.reset()
    keys = env_keys([7, 8, 9], 3)
    assert torch.equal(td[NOISE_KEY][:, 0], fold_in(keys, 0)) and td[NOISE_STEP_KEY].eq(0).all()
    for _ in range(2):
        td = env.step(td.set("action", env.action_spec.zero()))["next"]
    assert td[NOISE_STEP_KEY][:, 0].tolist() == [2, 2, 2]
    td = env.reset(td.set("_reset", torch.tensor([[False], [True], [False]])))
    assert td[NOISE_STEP_KEY][:, 0].tolist() == [2, 0, 2]
    assert torch.equal(
        td[NOISE_KEY][:, 0], torch.stack((fold_in(keys, 0)[0], fold_in(keys, 1)[1], fold_in(keys, 0)[2]))
    )
    assert env.observation_spec[NOISE_KEY].dtype == torch.int64
    assert torch.equal(
        TransformedEnv(LatchedDoorEnv(num_envs=1, seed=0), NoiseKeys([8])).reset()[NOISE_KEY][0, 0], fold_in(keys, 0)[1]
    )  # env 1's key, alone
