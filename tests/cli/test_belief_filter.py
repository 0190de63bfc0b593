"""The stalk filter's settings travel with the data: collect records them, train keeps them, eval runs them."""

from pathlib import Path

import pytest

from beacon_rl import cli
from beacon_rl.cli import eval as eval_cli
from beacon_rl.data.dataset_store import read_manifest
from beacon_rl.experiments.evaluate import checkpoint_filter
from beacon_rl.tasks.stalk import BELIEF_FILTERS, belief_transforms
from beacon_rl.trainers.checkpoint import read_checkpoint

PRETRAINED = Path(cli.__file__).resolve().parents[1] / "pretrained"


@pytest.mark.parametrize("belief_filter", ["paper", None])
def test_collect_records_the_filter_it_ran(tmp_path, belief_filter):
    out = tmp_path / "demos"
    args = ["collect", "--domain", "stalk", "--demonstrator", "privileged", "--episodes", "1", "--envs", "1"]
    args += ["--particles", "16", "--no-progress", "--out", str(out)]
    assert cli.main(args + (["--belief-filter", belief_filter] if belief_filter else [])) == 0
    manifest = read_manifest(out)
    assert manifest["belief_filter"] == (belief_filter or "calibrated")
    assert checkpoint_filter({"manifest": manifest}) == {"particles": 16, "belief_filter": manifest["belief_filter"]}


def test_checkpoints_from_before_the_choice_run_the_paper_filter():
    state = read_checkpoint(PRETRAINED / "beacon_world_stalk.pt")
    assert "belief_filter" not in state["manifest"]
    assert checkpoint_filter(state)["belief_filter"] == "paper"
    paper = belief_transforms(16, belief_filter="paper")[0].filter
    assert (paper.likelihood, paper.roughening, paper.repeat_tolerance) == ("paper", 0.1, 0.0)


class _Stop(Exception):
    pass


def test_eval_runs_the_checkpoints_filter_unless_told(tmp_path, monkeypatch):
    seen = []

    def evaluate_policy(*args, **kwargs):
        seen.append(kwargs)
        raise _Stop

    monkeypatch.setattr(eval_cli, "evaluate_policy", evaluate_policy)
    base = ["eval", "--checkpoint", str(PRETRAINED / "beacon_world_stalk.pt"), "--episodes", "1", "--envs", "1"]
    for extra, expected in (([], "paper"), (["--belief-filter", "calibrated"], "calibrated")):
        with pytest.raises(_Stop):
            cli.main(base + ["--out", str(tmp_path / expected)] + extra)
        assert seen[-1]["belief_filter"] == expected


def test_an_unknown_or_misplaced_filter_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["collect", "--domain", "stalk", "--demonstrator", "belief", "--episodes", "1", "--out", "x",
                  "--belief-filter", "best"])  # fmt: skip
    assert exit_info.value.code == 2 and "invalid choice" in capsys.readouterr().err
    door = ["collect", "--domain", "door", "--demonstrator", "belief", "--episodes", "1", "--out", "x"]
    assert cli.main(door + ["--belief-filter", "paper"]) == 2
    assert "--belief-filter sets the stalk's particle filter" in capsys.readouterr().err
    assert set(BELIEF_FILTERS) == {"calibrated", "paper"}
