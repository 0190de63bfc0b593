"""Model selection by closed-loop success on validation episodes that are never the test episodes."""

import dataclasses
import json

import pytest

from beacon_rl.experiments.collect import collect
from beacon_rl.experiments.evaluate import ENV_STREAM, FILTER_STREAM, evaluate_policy
from beacon_rl.experiments.training import RolloutSelection, train_row, validation_seed
from beacon_rl.seeding import derive_seed
from beacon_rl.tasks import ROWS, env_config
from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint

TINY = {"steps": 4, "batch_size": 8, "down_dims": (8, 16), "sampler": "ddim", "num_inference_steps": 2}
TEST_SEED = 0


def test_selection_evaluates_candidates_on_validation_seeds_only(tmp_path, seeds_used):
    collect("door", "belief", 2, 0, tmp_path / "demos", envs=2, keep_failed=True, progress=False)
    config = dataclasses.replace(env_config("door"), max_steps=10)
    selection = RolloutSelection(episodes=3, seed=TEST_SEED, candidates=2, config=config, num_envs=2)
    chosen = train_row(ROWS["PTHB"], tmp_path / "demos", tmp_path / "train", TINY, progress=False, selection=selection)
    log = json.loads((tmp_path / "train" / "selection.json").read_text())
    assert [c["step"] for c in log["candidates"]] == [2, 4] and all(c["episodes"] == 3 for c in log["candidates"])
    best = max(c["success_rate"] for c in log["candidates"])
    assert log["selected_step"] == max(c["step"] for c in log["candidates"] if c["success_rate"] == best)
    assert read_checkpoint(chosen)["step"] == log["selected_step"]
    test_seeds = {derive_seed(TEST_SEED, i, s) for i in range(1000) for s in (ENV_STREAM, FILTER_STREAM)}
    assert len(seeds_used) == 2 * 2  # 2 candidates x 2 batches of validation episodes
    assert not test_seeds & {seed for pair in seeds_used for seed in pair}
    assert validation_seed(TEST_SEED) != TEST_SEED
    # the spy sees the test seeds when the test episodes run: the check above can fail
    evaluate_policy(ROWS["PTHB"], load_policy(chosen), 1, TEST_SEED, config, num_envs=1, progress=False)
    assert set(seeds_used[-1]) <= test_seeds


def test_without_selection_the_last_checkpoint_is_evaluated(tmp_path):
    collect("door", "belief", 2, 0, tmp_path / "demos", envs=2, keep_failed=True, progress=False)
    chosen = train_row(ROWS["P"], tmp_path / "demos", tmp_path / "train", TINY, progress=False)
    assert chosen.name == "latest.pt" and read_checkpoint(chosen)["step"] == TINY["steps"]
    with pytest.raises(ValueError, match="selection episodes"):
        RolloutSelection(episodes=0, seed=0)
