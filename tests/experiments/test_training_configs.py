"""One config path: `beacon train` and `beacon reproduce` build a row's configs the same way."""

import pytest

from beacon_rl.cli import build_parser
from beacon_rl.cli.config_args import overrides
from beacon_rl.cli.train import POLICY_FLAGS, TRAINER_FLAGS
from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.experiments.reproduce import PRESETS
from beacon_rl.experiments.training import build_configs
from beacon_rl.tasks import ROWS
from beacon_rl.trainers.diffusion_trainer import TrainerConfig


def _train_args(*flags):
    return build_parser().parse_args(["train", "--data", "d", "--row", "belief_transformer", "--out", "o", *flags])


def test_train_flags_and_the_full_preset_give_the_same_configs():
    ds = synthetic_row_dataset(episodes=3, steps_per_episode=4)
    row = ROWS["belief_transformer"]
    given = overrides(_train_args("--steps", "3000", "--sampler", "ddim"), TRAINER_FLAGS + POLICY_FLAGS)
    from_cli = build_configs(row, ds, given)
    from_preset = build_configs(row, ds, PRESETS["full"].training_overrides(row, seed=0))
    assert from_cli == from_preset
    assert from_cli[0].condition == "particle_set"
    assert from_cli[0].condition_kwargs == {"num_particles": 64, "gripper_frame": True}


def test_flags_default_to_the_dataclasses():
    args = _train_args()
    assert overrides(args, TRAINER_FLAGS + POLICY_FLAGS) == {}
    _, trainer = build_configs(ROWS["beacon"], synthetic_row_dataset(episodes=3, steps_per_episode=4), {})
    assert trainer == TrainerConfig()  # default steps: the default periods
    assert overrides(_train_args("--down-dims", "8", "16"), POLICY_FLAGS) == {"down_dims": (8, 16)}


def test_short_runs_scale_their_periods_and_unknown_settings_fail():
    ds = synthetic_row_dataset(episodes=3, steps_per_episode=4)
    _, short = build_configs(ROWS["beacon"], ds, {"steps": 100})
    assert (short.warmup_steps, short.val_every, short.checkpoint_every) == (10, 100, 100)
    _, pinned = build_configs(ROWS["beacon"], ds, {"steps": 100, "warmup_steps": 50})
    assert pinned.warmup_steps == 50
    with pytest.raises(ValueError, match="unknown training setting.*'stpes'"):
        build_configs(ROWS["beacon"], ds, {"stpes": 1})


def test_door_rows_replan_on_events_and_stalk_rows_do_not():
    ds = synthetic_row_dataset(episodes=3, steps_per_episode=4)
    assert build_configs(ROWS["PTHB"], ds, {})[0].replan_on_events
    assert not build_configs(ROWS["PTHB"], ds, {"replan_on_events": False})[0].replan_on_events
    assert not build_configs(ROWS["beacon"], ds, {})[0].replan_on_events
