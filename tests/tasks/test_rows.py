"""The row registry: every row of the paper's tables by name, with clear errors for unknown ones."""

import dataclasses

import pytest

from beacon_rl.files import UserError
from beacon_rl.tasks import DEMO_SETS, DOOR_ROWS, ROWS, STALK_ROWS, DemoSet, get_row, register_task, stalk, task_names


def test_rows_match_the_design_names():
    assert STALK_ROWS == (
        "init_estimate",
        "belief_k1",
        "beacon",
        "beacon_world",
        "belief_transformer",
        "privileged",
        "privileged_on_init_estimate",
        "beacon_paper_likelihood",
    )
    assert DOOR_ROWS == ("P", "PTH", "PTHB", "PTHBO", "PTHO")
    for row in ROWS.values():
        assert DEMO_SETS[row.demos].domain == row.domain


def test_privileged_on_init_estimate_swaps_only_the_belief_at_eval():
    row = get_row("privileged_on_init_estimate")
    assert row.train_keys == get_row("privileged").train_keys
    assert row.observation_keys_at_eval == get_row("init_estimate").train_keys


def test_unknown_row_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown row 'bacon'.*beacon"):
        get_row("bacon")


@pytest.mark.parametrize(
    "settings, error, match",
    [
        ({"sigma_c": 0.1}, ValueError, "takes no recording settings \\['sigma_c'\\]"),
        ({"belief_filter": "exact"}, UserError, "exact"),
    ],
)
def test_a_demonstration_set_names_only_settings_its_task_takes(settings, error, match):
    demo_sets = {"other_demos": DemoSet("other", "belief", "1.0", settings)}
    task = dataclasses.replace(stalk.TASK, name="other", own_rows=(), demo_sets=demo_sets)
    with pytest.raises(error, match=match):
        register_task(task)
    assert "other" not in task_names() and "other_demos" not in DEMO_SETS
