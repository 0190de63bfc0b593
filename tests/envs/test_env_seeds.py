"""Each env of a batch draws its episodes from its own seed: the same scene and events in any batch."""

import pytest
import torch
from tensordict import TensorDict

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv

SCENE = {"stalk": [("truth", "state"), ("prior", "estimate"), "gripper"], "door": [("truth", "thresholds"), "proprio"]}


def _env(domain, seeds):
    if domain == "stalk":
        return StalkAlignEnv(StalkAlignConfig(k=1.0), num_envs=len(seeds), seed=seeds)
    return LatchedDoorEnv(LatchedDoorConfig(epsilon=0.5), num_envs=len(seeds), seed=seeds)


@pytest.mark.parametrize("domain", ["stalk", "door"])
def test_an_envs_episodes_do_not_depend_on_its_batch(domain):
    seeds = [11, 22, 33, 44]
    batch, alone = _env(domain, seeds), _env(domain, seeds[2:3])
    first, single = batch.reset(), alone.reset()
    for key in SCENE[domain]:
        assert torch.equal(first[key][2:3], single[key])
    assert not torch.equal(first[SCENE[domain][0]][0], first[SCENE[domain][0]][1])  # envs differ
    # rows 0 and 2 start their second episode; row 2's is the one it gets alone
    second = batch.reset(TensorDict({"_reset": torch.tensor([[True], [False], [True], [False]])}, [4]))
    again = alone.reset()
    for key in SCENE[domain]:
        assert torch.equal(second[key][2:3], again[key])
    assert not torch.equal(second[SCENE[domain][0]][2], first[SCENE[domain][0]][2])  # a new episode


def test_door_slips_come_from_the_doors_own_stream():
    # epsilon = 0.5: handle attempts succeed at random; the same door, alone or in a batch, slips at the same steps
    seeds = [5, 6, 7]
    batch, alone = _env("door", seeds), _env("door", seeds[1:2])
    batch.reset(), alone.reset()
    outcomes = []
    for env in (batch, alone):
        c = env.config
        turns = []
        grab = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0]]).expand(*env.batch_size, 5)
        env.ee = env._handle_xy.expand(*env.batch_size, 2).clone()  # at the handle, latch open
        env.thresholds = torch.tensor([[1.0, 80.0]]).expand(*env.batch_size, 2).clone()
        env.latch_angle = torch.full(env.batch_size, 10.0)
        for t in range(12):
            turn = grab.clone()
            turn[:, 2] = c.max_rotation if t else 0.0
            out = env.step(TensorDict({"action": turn}, env.batch_size))["next"]
            turns.append(out["o_H"])
        outcomes.append(torch.cat(turns, -1))
    assert torch.equal(outcomes[0][1], outcomes[1][0])
    assert 0 < int(outcomes[1][0].sum()) < 11  # some attempts slip, some succeed
