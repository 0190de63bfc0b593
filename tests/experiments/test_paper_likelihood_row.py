"""The beacon_paper_likelihood row: BEACON recorded, trained and evaluated through the paper's eq. 1 filter.

Its demonstration set names the filter (DemoSet.settings); the recording keeps it in the manifest, the
checkpoint in its copy of the manifest, and the evaluation env is built from the checkpoint's.
"""

import pytest

from beacon_rl.data.dataset_store import read_manifest
from beacon_rl.experiments.evaluate import checkpoint_filter
from beacon_rl.experiments.reproduce import (
    PRESETS,
    RunLoggers,
    _recording_env_factory,
    collect_demo_set,
    reproduction_stages,
    set_settings,
)
from beacon_rl.experiments.training import check_recorded_settings, train_row
from beacon_rl.files import UserError
from beacon_rl.tasks import DEMO_SETS, env_config, get_row, row_settings
from beacon_rl.tasks.eval_stack import make_row_env
from beacon_rl.tasks.stalk import BELIEF_FILTERS
from beacon_rl.trainers.checkpoint import read_checkpoint
from beacon_rl.transforms.particle_belief import ParticleBelief

ROW = "beacon_paper_likelihood"


def filter_of(env):
    (belief,) = [t for t in env.transform if isinstance(t, ParticleBelief)]
    return belief.filter


def test_the_row_is_beacon_on_a_paper_filter_set_of_the_same_scenes():
    row, beacon = get_row(ROW), get_row("beacon")
    assert (row.train_keys, row.condition, row.paper) == (beacon.train_keys, beacon.condition, {})
    paper, mixed = DEMO_SETS[row.demos], DEMO_SETS[beacon.demos]
    assert paper.settings == {"belief_filter": "paper"} and (paper.demonstrator, paper.k) == (
        mixed.demonstrator,
        mixed.k,
    )
    assert row_settings(row)["belief_filter"] == "paper" and row_settings(beacon)["belief_filter"] == "calibrated"


def test_recorded_trained_and_evaluated_with_the_paper_likelihood(tmp_path):
    tiny = PRESETS["tiny"]
    row = get_row(ROW)
    data = collect_demo_set("stalk", tmp_path, tiny, 0, row.demos, progress=False)
    assert read_manifest(data)["belief_filter"] == "paper"
    checkpoint = train_row(row, data, tmp_path / "train", tiny.training_overrides(row, 0), progress=False)
    settings = checkpoint_filter(read_checkpoint(checkpoint))
    assert settings == {"particles": tiny.particles, "belief_filter": "paper"}
    env = make_row_env(row, 2, env_config("stalk"), 0, **settings)
    pf = filter_of(env)
    paper = BELIEF_FILTERS["paper"]
    assert (pf.likelihood, pf.roughening, pf.repeat_tolerance) == (
        paper["likelihood"],
        paper["roughening"],
        paper["repeat_tolerance"],
    )
    assert filter_of(make_row_env(get_row("beacon"), 2, env_config("stalk"), 0)).likelihood == "surface"
    # the row's demonstrator on the test episodes, as it recorded the set (reproduce.demonstrator_success)
    make_env = _recording_env_factory("stalk", env_config("stalk"), **set_settings(row.demos, tiny))
    assert filter_of(make_env([0, 1], [0, 1], [0, 1])).likelihood == "paper"


def test_training_refuses_demonstrations_of_another_filter(tmp_path):
    row = get_row(ROW)
    check_recorded_settings(row, {"belief_filter": "paper"}, tmp_path)
    check_recorded_settings(row, {}, tmp_path)  # recorded before the choice existed: the paper's filter
    with pytest.raises(UserError, match="belief_filter 'paper'.*'calibrated'.*--belief-filter paper"):
        check_recorded_settings(row, {"belief_filter": "calibrated"}, tmp_path)
    check_recorded_settings(get_row("beacon"), {"belief_filter": "calibrated"}, tmp_path)  # no setting of its own


def stage_plan(preset, tmp_path):
    loggers = RunLoggers("csv", tmp_path / "logs", "test")
    return {s.name: s for s in reproduction_stages("stalk", tmp_path, preset, 0, loggers, progress=False)}


def test_only_the_full_reproduction_runs_the_row_with_its_own_demos_and_demonstrator(tmp_path):
    for quick in ("quick", "tiny"):
        assert not [name for name in stage_plan(PRESETS[quick], tmp_path) if "paper" in name]
    stages = stage_plan(PRESETS["full"], tmp_path)
    assert stages["demos_stalk_belief_mixed_paper"].kwargs["name"] == "stalk_belief_mixed_paper"
    assert stages[f"train_{ROW}_seed0"].inputs == {"demos": "demos_stalk_belief_mixed_paper"}
    for tag in ("", "_k1"):  # its demonstrator reads the paper filter's belief, apart from BEACON's
        recorder = PRESETS["full"].stalk_demonstrator  # who records the belief sets
        assert stages[f"row{tag}_{ROW}"].inputs["demonstrator"] == f"demonstrator{tag}_{recorder}_paper"
        assert stages[f"row{tag}_beacon"].inputs["demonstrator"] == f"demonstrator{tag}_{recorder}"
