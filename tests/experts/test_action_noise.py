"""Noise-injected demonstrations (DART): clean labels, seeded executed noise, byte-identical datasets;
and train/eval parity: the eval env rebuilds the recorded training windows element for element."""

import pytest
import torch

from beacon_rl.data.dataset_store import load_dataset
from beacon_rl.data.row_dataset import load_row_dataset
from beacon_rl.experiments.collect import NOISE_STREAM, collect
from beacon_rl.experts.action_noise import EXECUTED_ACTION, MOTION_DIMS
from beacon_rl.seeding import derive_seed
from beacon_rl.tasks import ROWS, env_config, make_demonstrator
from beacon_rl.tasks.eval_stack import make_eval_env

SIGMA, PARTICLES, SEED = 0.3, 16, 5
STALK_BOUND = torch.tensor([1.0, 1.0, 0.1, 1.0])  # max translation, translation, rotation; deploy in [0, 1]


@pytest.fixture(scope="module")
def noisy_stalk(tmp_path_factory):
    """Two privileged stalk episodes, one env per batch (so batch i is episode i), with action noise."""
    path = tmp_path_factory.mktemp("noisy") / "demos"
    manifest = collect(
        "stalk", "privileged", 2, SEED, path, envs=1, particles=PARTICLES, keep_failed=True, progress=False,
        action_noise=SIGMA,
    )  # fmt: skip
    return path, manifest


def test_labels_are_the_clean_expert_actions(noisy_stalk):
    steps, manifest = load_dataset(noisy_stalk[0])
    assert manifest["action_noise"] == SIGMA
    expert = make_demonstrator("stalk", "privileged", env_config("stalk", 1.0))  # stateless: replay it per step
    relabelled = expert(steps.select("gripper", "contact", ("truth", "state")).to_tensordict())["action"]
    assert torch.allclose(steps["action"], relabelled, atol=1e-6)  # batched over all steps, not one env at a time
    assert (steps[EXECUTED_ACTION] - steps["action"]).abs().max() > 0.1


def test_executed_actions_differ_from_the_labels_by_the_seeded_noise(noisy_stalk):
    steps, _ = load_dataset(noisy_stalk[0])
    for episode in range(2):
        mine = steps[steps["episode"] == episode]
        g = torch.Generator().manual_seed(derive_seed(SEED, episode, NOISE_STREAM))
        # one [B = 1, 4] draw per call; the Collector calls the policy once on the reset state before it runs
        noise = torch.cat([torch.randn(1, 4, generator=g) for _ in range(mine.shape[0] + 1)])[1:]
        noise[:, MOTION_DIMS:] = 0
        low = -STALK_BOUND * torch.tensor([1.0, 1.0, 1.0, 0.0])
        expected = (mine["action"] + SIGMA * STALK_BOUND * noise).clamp(low, STALK_BOUND)
        assert torch.allclose(mine[EXECUTED_ACTION], expected, atol=1e-6)
        assert torch.equal(mine[EXECUTED_ACTION][:, 3], mine["action"][:, 3])  # deploy stays the expert's


def test_same_seed_gives_a_byte_identical_noisy_dataset(noisy_stalk, tmp_path):
    kw = dict(envs=1, particles=PARTICLES, keep_failed=True, progress=False, action_noise=SIGMA)
    again = collect("stalk", "privileged", 2, SEED, tmp_path / "again", **kw)
    assert again["checksum"] == noisy_stalk[1]["checksum"]
    other = collect("stalk", "privileged", 2, SEED, tmp_path / "other", **{**kw, "action_noise": 2 * SIGMA})
    assert other["checksum"] != noisy_stalk[1]["checksum"]
    with pytest.raises(ValueError, match="action-noise"):
        collect("stalk", "privileged", 2, SEED, tmp_path / "bad", **{**kw, "action_noise": -1.0})


def test_door_noise_moves_only_the_motion_components(tmp_path):
    collect("door", "belief", 1, 0, tmp_path / "door", envs=1, keep_failed=True, progress=False, action_noise=SIGMA)
    steps, _ = load_dataset(tmp_path / "door")
    diff = steps[EXECUTED_ACTION] - steps["action"]
    assert (diff[:, :MOTION_DIMS].abs() > 0).any() and (diff[:, MOTION_DIMS:] == 0).all()


@pytest.mark.parametrize("row", ["beacon", "beacon_world", "init_estimate", "privileged"])
def test_eval_env_windows_equal_the_recorded_training_windows(noisy_stalk, row):
    """Replaying the executed actions on the eval stack seeded as the recording gives the dataset's windows."""
    dataset = load_row_dataset(noisy_stalk[0], ROWS[row])
    steps, _ = load_dataset(noisy_stalk[0])
    for episode in range(2):
        index = torch.nonzero(steps["episode"] == episode).squeeze(-1)
        env = make_eval_env(
            ROWS[row], 1, env_config("stalk", 1.0), derive_seed(SEED, episode, 0), 2, 4, 4, particles=PARTICLES,
            filter_seed=derive_seed(SEED, episode, 1),
        )  # fmt: skip
        td = env.reset()
        for t, i in enumerate(index):
            assert torch.equal(td["observation"][0], dataset[i]["observation"][0]), (row, episode, t)
            td.set("action", steps[EXECUTED_ACTION][i][None])
            td = env.step(td)["next"]


def test_the_recorded_step_count_is_the_step_within_the_episode(noisy_stalk):
    steps, _ = load_dataset(noisy_stalk[0])
    assert torch.equal(steps["step_count"][:, 0], steps["step"])
