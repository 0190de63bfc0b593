"""Demonstrators asked where another policy acts (DAgger): each label is what the demonstrator gives from the
recorded observations and its own state; with its own actions executed, the labels are its demonstration's
actions bit for bit; the stalk slide counts the move that ran, not the one it asked for."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from beacon_rl.experiments.rollouts import first_episodes
from beacon_rl.experts.action_noise import EXPERT_ACTION
from beacon_rl.experts.billiard import BilliardSearch
from beacon_rl.experts.labelling import DEMONSTRATED, DemonstratorLabels
from beacon_rl.experts.stalk_belief import ADVANCE, SLIDE, BeliefStalkExpert
from beacon_rl.tasks import env_config, get_task, make_recording_env
from beacon_rl.transforms.noise_keys import NOISE_KEY, NOISE_STEP_KEY, NoiseKeys

STALK = dataclasses.replace(env_config("stalk", 1.0), max_steps=60)
DOOR = dataclasses.replace(env_config("door"), max_steps=80)


class Wander(TensorDictModuleBase):
    """A stand-in learner for the door: a fixed function of the gripper's pose, gripping on the right half."""

    in_keys, out_keys = ["proprio"], ["action"]

    def forward(self, td):
        x, y = td["proprio"][:, 0], td["proprio"][:, 1]
        grip = torch.where(x > 0, 1.0, -1.0)
        td["action"] = torch.stack((torch.cos(y), torch.sin(x), 7.5 * torch.sin(x + y), grip, 0.5 + 0 * x), -1)
        return td


def keyed_env(domain, num_envs, seed):
    """The recording stack with the evaluation's per-episode noise keys (the eval stack's, which DAgger runs)."""
    config = STALK if domain == "stalk" else DOOR
    env = make_recording_env(domain, num_envs, config, seed, filter_seed=seed, particles=16)
    return env.append_transform(NoiseKeys(seed))


def labeller(domain):
    if domain == "stalk":  # commit_after below the shortened episodes
        return BeliefStalkExpert(STALK, seed=3, commit_after=40)
    return get_task("door").make_demonstrator("belief", DOOR, seed=3)


def learner(domain):
    return BilliardSearch(seed=4) if domain == "stalk" else Wander()


def test_beta_must_be_a_probability():
    with pytest.raises(ValueError, match=r"beta .* must be in \[0, 1\], got 1.5"):
        DemonstratorLabels(Wander(), labeller("door"), 1.5)


@pytest.mark.parametrize("domain", ["door", "stalk"])
def test_with_its_own_actions_executed_the_labels_are_its_demonstration_bit_for_bit(domain):
    with torch.no_grad():
        demo = first_episodes(keyed_env(domain, 2, seed=7), labeller(domain))
        mixed = first_episodes(keyed_env(domain, 2, seed=7), DemonstratorLabels(learner(domain), labeller(domain), 1.0))
    for plain, asked in zip(demo, mixed):
        assert bool(asked[DEMONSTRATED].all())
        assert torch.equal(asked["action"], plain["action"]) and torch.equal(asked[EXPERT_ACTION], plain["action"])
        for key in labeller(domain).state_keys:  # the demonstrator's state too
            assert torch.equal(asked[key], plain[key])


@pytest.mark.parametrize("domain", ["door", "stalk"])
def test_labels_on_a_learner_episode_are_the_demonstrators_answers_from_the_recorded_states(domain):
    """beta 0: another policy drives; replaying the demonstrator on each recorded step (all steps as one batch:
    its inputs and its state at t) gives the label and the state recorded at t + 1 (to float rounding: the
    belief's sums over particles round by batch size; the integer state exactly)."""
    with torch.no_grad():
        run = first_episodes(keyed_env(domain, 2, seed=11), DemonstratorLabels(learner(domain), labeller(domain), 0.0))
        alone = first_episodes(keyed_env(domain, 2, seed=11), learner(domain))
    expert = labeller(domain)
    for episode, driven in zip(run, alone):
        assert not bool(episode[DEMONSTRATED].any())
        assert torch.equal(episode["action"], driven["action"])  # the learner's actions ran, the same episode
        assert (episode[EXPERT_ACTION] - episode["action"]).abs().max() > 0.1  # and the labels are other actions
        replay = expert(episode.select(*expert.in_keys, NOISE_KEY, NOISE_STEP_KEY, strict=False).clone())
        follow = getattr(expert, "follow_executed", None)
        if follow is not None:
            follow(replay, replay["action"], episode["action"])
        torch.testing.assert_close(replay["action"], episode[EXPERT_ACTION], rtol=0, atol=1e-5)
        for key in expert.state_keys:
            torch.testing.assert_close(replay["next", *key][:-1], episode[key][1:], rtol=0, atol=1e-5)


def _slide_state(phase, direction, travel):
    state = {"phase": torch.tensor(phase), "dir": torch.tensor(direction), "travel": torch.tensor(travel)}
    return TensorDict({("next", "expert", k): v for k, v in state.items()}, batch_size=[len(phase)])


def test_a_slide_leg_counts_the_executed_move_along_its_direction():
    expert = labeller("stalk")
    # forward wrote 3 cm: 2 before the step + its own 1 cm slide
    td = _slide_state([SLIDE, SLIDE, SLIDE, ADVANCE], [1.0, -1.0, 1.0, 1.0], [3.0, 3.0, 3.0, 3.0])
    own = torch.tensor([[0.0, 1.0, 0, 0], [0.0, -1.0, 0, 0], [0.0, 1.0, 0, 0], [1.0, 0.0, 0, 0]])
    executed = torch.tensor([[0.3, 0.25, 0, 0], [0.0, -0.5, 0, 0], [0.0, 1.0, 0, 0], [0.0, 0.7, 0, 0]])
    expert.follow_executed(td, own, executed)
    # 2 + 0.25 executed (not 2 + 1); 2 + 0.5 along the leg's -y; its own move ran: as forward wrote it; not sliding
    assert td["next", "expert", "travel"].tolist() == [2.25, 2.5, 3.0, 3.0]
