"""Both envs take the same constructor arguments, and seed=None means the same thing in both."""

import inspect

import pytest
import torch

from beacon_rl.envs.latched_door import LatchedDoorEnv
from beacon_rl.envs.stalk_align import StalkAlignEnv

HIDDEN = {StalkAlignEnv: ("truth", "state"), LatchedDoorEnv: ("truth", "thresholds")}


def test_same_constructor_arguments():
    stalk, door = (inspect.signature(cls.__init__).parameters for cls in (StalkAlignEnv, LatchedDoorEnv))
    assert [(p.name, p.kind, p.default) for p in stalk.values()][2:] == [
        (p.name, p.kind, p.default) for p in door.values()
    ][2:]
    assert list(stalk) == ["self", "config", "num_envs", "seed", "device"] == list(door)


@pytest.mark.parametrize("cls", [StalkAlignEnv, LatchedDoorEnv])
def test_seed_none_draws_from_the_global_rng_and_an_int_leaves_it_alone(cls):
    def hidden(global_seed, seed=None):
        torch.manual_seed(global_seed)
        return cls(num_envs=4, seed=seed).reset()[HIDDEN[cls]]

    assert torch.equal(hidden(3), hidden(3))  # torch.manual_seed reproduces an unseeded env
    assert not torch.equal(hidden(3), hidden(4))
    assert torch.equal(hidden(3, seed=11), hidden(4, seed=11))  # an int seed alone decides
    torch.manual_seed(0)
    expected = torch.rand(())
    torch.manual_seed(0)
    cls(num_envs=2, seed=5).reset()
    assert torch.equal(torch.rand(()), expected)  # and the global stream is untouched
