"""The row registry: every row of the paper's tables by name, with clear errors for unknown ones."""

import pytest

from beacon_rl.tasks import DEMO_SETS, DOOR_ROWS, ROWS, STALK_ROWS, get_row


def test_rows_match_the_design_names():
    assert STALK_ROWS == (
        "init_estimate",
        "belief_k1",
        "beacon",
        "beacon_world",
        "belief_transformer",
        "privileged",
        "privileged_on_init_estimate",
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
