"""Rollouts during training (`beacon train --eval-every`): logged at their steps, on episodes of their own
stream, and invisible to the training itself (the same weights, resumed or not)."""

import dataclasses
import functools
import json

import pytest
import torch

from beacon_rl import cli
from beacon_rl.cli import train as train_cli
from beacon_rl.experiments.evaluate import ENV_STREAM, FILTER_STREAM
from beacon_rl.experiments.training import TrainingRollouts, train_row, validation_seed
from beacon_rl.seeding import derive_seed
from beacon_rl.tasks import ROWS, env_config
from beacon_rl.trainers.checkpoint import read_checkpoint
from beacon_rl.trainers.loggers import make_logger

TINY = {"steps": 4, "batch_size": 8, "down_dims": (8, 16), "sampler": "ddim", "num_inference_steps": 2}
SHORT_DOOR = dataclasses.replace(env_config("door"), max_steps=6)
ROLLOUTS = TrainingRollouts(every=2, episodes=2, config=SHORT_DOOR, num_envs=2)


def test_rollouts_log_at_their_steps_and_leave_training_bit_exact(tmp_path, door_dataset, seeds_used):
    data = door_dataset[0]
    train_row(ROWS["PTHB"], data, tmp_path / "plain", TINY, progress=False)
    assert seeds_used == []
    logger = make_logger("csv", tmp_path / "logged", "run")
    train_row(ROWS["PTHB"], data, tmp_path / "logged", TINY, logger=logger, progress=False, rollouts=ROLLOUTS)
    train_row(ROWS["PTHB"], data, tmp_path / "cut", TINY, progress=False, rollouts=ROLLOUTS, stop_at=3)
    train_row(ROWS["PTHB"], data, tmp_path / "cut", TINY, progress=False, rollouts=ROLLOUTS)  # resumed at 3
    plain = read_checkpoint(tmp_path / "plain" / "latest.pt")
    for run in ("logged", "cut"):
        state = read_checkpoint(tmp_path / run / "latest.pt")
        for name, value in state["ema"]["model"].items():
            assert torch.equal(value, plain["ema"]["model"][name]), (run, name)
        # building the evaluated policy draws from torch's global RNG: forked, so the resumable state is the same
        assert torch.equal(state["rng"]["torch"], plain["rng"]["torch"]) and torch.equal(
            state["rng"]["train"], plain["rng"]["train"]
        )
    scalars = tmp_path / "logged" / "run" / "scalars" / "rollout"
    assert [line.split(",")[0] for line in (scalars / "success_rate.csv").read_text().splitlines()] == ["2", "4"]
    assert (scalars / "n_grasp_mean.csv").exists()  # the task's metrics beside the success rate
    gif = tmp_path / "logged" / "videos" / "step4" / "PTHB_episode0.gif"
    assert gif.exists() and (tmp_path / "logged" / "run" / "texts" / "rollout_video04.txt").read_text() == str(gif)
    assert sorted(p.parent.name for p in (tmp_path / "cut" / "videos").rglob("*.gif")) == ["step2", "step4"]
    # 4 evaluations (2 logged, 1 before the cut, 1 after it: none twice), each a stack of 2 episodes and one of
    # its GIF episode, on seeds that are never those of a test or validation episode
    assert len(seeds_used) == 4 * 2
    other = {derive_seed(s, i, stream) for s in (0, validation_seed(0)) for i in range(1000)
             for stream in (ENV_STREAM, FILTER_STREAM)}  # fmt: skip
    assert not other & {seed for used in seeds_used for seed in used}


def test_rollouts_need_a_period_and_episodes():
    with pytest.raises(ValueError, match="every and episodes >= 1"):
        TrainingRollouts(every=0, episodes=1)
    assert TrainingRollouts(every=3, episodes=1).steps(after=3, end=10) == [6, 9]


def test_beacon_train_logs_config_rollouts_and_finishes(tmp_path, door_dataset, monkeypatch):
    finished = []
    monkeypatch.setattr(train_cli, "finish", finished.append)
    monkeypatch.setattr(train_cli, "TrainingRollouts", functools.partial(TrainingRollouts, config=SHORT_DOOR))
    out = tmp_path / "run"
    argv = ["train", "--data", str(door_dataset[0]), "--row", "PTHB", "--out", str(out), "--steps", "2"]
    argv += ["--batch-size", "8", "--down-dims", "8", "16", "--no-progress"]
    argv += ["--eval-every", "2", "--eval-episodes", "1"]
    assert cli.main(argv) == 0
    assert json.loads((out / "train_summary.json").read_text())["loss"] is not None  # its last step was logged
    hparams = (out / "PTHB_seed0" / "texts" / "hparams0.txt").read_text().splitlines()
    assert {"row: PTHB", "trainer.steps: 2", "policy.down_dims: [8, 16]", "eval_every: 2"} <= set(hparams)
    assert (out / "PTHB_seed0" / "scalars" / "rollout" / "success_rate.csv").read_text().startswith("2,")
    assert len(finished) == 1 and finished[0].experiment.log_dir == str(out / "PTHB_seed0")


def test_an_interrupted_beacon_train_still_finishes_its_logger(tmp_path, synthetic_row, monkeypatch):
    finished = []
    monkeypatch.setattr(train_cli, "finish", finished.append)

    def interrupted(*args, on_start, **kwargs):
        def start_then_stop(trainer):
            on_start(trainer)
            raise KeyboardInterrupt

        return train_row(*args, on_start=start_then_stop, **kwargs)

    monkeypatch.setattr(train_cli, "train_row", interrupted)
    argv = ["train", "--data", str(tmp_path), "--row", "synthetic", "--out", str(tmp_path / "run"), "--steps", "2"]
    assert cli.main(argv + ["--batch-size", "8", "--down-dims", "16", "32", "--no-progress"]) == cli.INTERRUPTED
    assert len(finished) == 1
