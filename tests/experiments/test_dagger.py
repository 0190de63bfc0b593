"""`beacon dagger` on a tiny door run: rounds at the beta schedule, honest per-step provenance, training on the
labels, fine-tunes from the previous round, resumption at the last finished round, and its errors."""

import dataclasses

import pytest
import torch

from beacon_rl import cli
from beacon_rl.data.dataset_store import DEMONSTRATION, RELABELLED, load_dataset
from beacon_rl.data.row_dataset import load_row_dataset
from beacon_rl.experiments import dagger
from beacon_rl.experiments.collect import collect
from beacon_rl.experiments.dagger import DaggerConfig, run_dagger
from beacon_rl.experiments.training import train_row
from beacon_rl.files import UserError
from beacon_rl.tasks import get_row
from beacon_rl.trainers.checkpoint import read_checkpoint

TINY = {"steps": 2, "batch_size": 8, "down_dims": (8, 16), "sampler": "ddim", "num_inference_steps": 2}
CONFIG = DaggerConfig(rounds=2, episodes_per_round=2, envs=2, steps_per_round=2, max_steps=30)
ROW = get_row("PTHB")


@pytest.fixture(scope="module")
def dagger_run(door_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("dagger") / "run"
    return out, run_dagger(ROW, door_dataset[0], out, CONFIG, training=TINY, progress=False)


def test_the_beta_schedule_halves_from_one_half():
    assert [DaggerConfig().beta_at(r) for r in (1, 2, 3)] == [0.5, 0.25, 0.125]
    with pytest.raises(UserError, match=r"--beta-decay must be in \[0, 1\], got 2"):
        DaggerConfig(beta_decay=2)


def test_each_round_is_recorded_per_step_and_in_the_manifest(dagger_run):
    out, log = dagger_run
    assert [(r["round"], r["beta"], r["episodes"]) for r in log["rounds"]] == [(1, 0.5, 2), (2, 0.25, 2)]
    steps, manifest = load_dataset(out / "data")
    assert [c["round"] for c in manifest["rounds"]] == [0, 1, 2]
    assert manifest["rounds"][0]["relabelled_steps"] == 0 and manifest["rounds"][0]["episodes"] == 6
    assert [r["beta"] for r in manifest["dagger"]["rounds"]] == [0.5, 0.25]
    for entry in log["rounds"]:
        mine = steps["round"] == entry["round"]
        assert int((mine & (steps["source"] == RELABELLED)).sum()) == entry["labels"] > 0
        assert int((mine & (steps["source"] == DEMONSTRATION)).sum()) == entry["demonstrated_steps"]
    # the label and the executed action: one and the same where the demonstrator acted in a round, not where
    # the learner did (round 0 keeps the demonstrations' DART noise beside their labels)
    acted = (steps["round"] > 0) & (steps["source"] == DEMONSTRATION)
    learner = steps["source"] == RELABELLED
    assert torch.equal(steps["action"][acted], steps["executed_action"][acted])
    assert (steps["action"][learner] != steps["executed_action"][learner]).any()


def test_training_reads_the_labels(dagger_run):
    out, _ = dagger_run
    steps, _ = load_dataset(out / "data")
    dataset = load_row_dataset(out / "data", ROW)
    index = torch.nonzero(steps["source"] == RELABELLED).squeeze(-1)
    assert torch.equal(dataset[index]["action"][:, 0], steps["action"][index])  # the chunk starts at the label


def test_each_round_fine_tunes_the_previous_rounds_policy(dagger_run):
    out, log = dagger_run
    assert read_checkpoint(out / "round_1" / "latest.pt")["warm_start"] == str(out / "round_0" / "latest.pt")
    assert read_checkpoint(out / "round_2" / "latest.pt")["warm_start"] == str(out / "round_1" / "latest.pt")
    assert log["final"] == str(out / "round_2" / "latest.pt")
    assert [r["policy"] for r in read_checkpoint(out / "round_2" / "latest.pt")["manifest"]["dagger"]["rounds"]] == [
        str(out / "round_0" / "latest.pt"),
        str(out / "round_1" / "latest.pt"),
    ]


def test_export_says_a_dagger_checkpoint_is_the_last_round_of_its_run(dagger_run, tmp_path):
    out, log = dagger_run
    assert cli.main(["export", log["final"], "--name", "dagger", "--dir", str(tmp_path)]) == 0
    rule = read_checkpoint(tmp_path / "dagger.pt")["provenance"]["selection"]
    labels = sum(r["labels"] for r in log["rounds"])
    assert rule == (
        f"the last of 2 DAgger rounds (2 episodes and 2 fine-tune steps each, {labels} labels) from: "
        "the last step trained of a 2-step run"
    )
    with pytest.raises(UserError, match="is not the last round"):
        dagger.selection_rule(out / "round_1" / "latest.pt", {})


@pytest.mark.slow
def test_a_resumed_run_continues_at_its_last_finished_round_bit_for_bit(dagger_run, door_dataset, tmp_path):
    out = tmp_path / "run"
    run_dagger(ROW, door_dataset[0], out, dataclasses.replace(CONFIG, rounds=1), training=TINY, progress=False)
    log = run_dagger(ROW, door_dataset[0], out, CONFIG, training=TINY, progress=False)
    assert [r["round"] for r in log["rounds"]] == [1, 2]
    assert load_dataset(out / "data")[1]["checksum"] == load_dataset(dagger_run[0] / "data")[1]["checksum"]
    resumed = read_checkpoint(out / "round_2" / "latest.pt")["ema"]["model"]
    straight = read_checkpoint(dagger_run[0] / "round_2" / "latest.pt")["ema"]["model"]
    assert all(torch.equal(resumed[k], straight[k]) for k in straight)
    with pytest.raises(UserError, match=r"other settings \(beta: 0.5 -> 0.9\)"):
        run_dagger(ROW, door_dataset[0], out, dataclasses.replace(CONFIG, beta=0.9), training=TINY)


class StopRollouts(Exception):
    pass


def test_the_rollouts_run_the_filter_the_demonstrations_were_recorded_with(tmp_path, monkeypatch):
    """The task's recording settings as the manifest records them (the stalk's paper filter, N = 16) reach the
    labelled rollouts' eval stack, not the task's defaults."""
    data = tmp_path / "paper"
    collect("stalk", "privileged", 2, 0, data, k="0:1", envs=2, particles=16, belief_filter="paper", progress=False)
    seen = {}

    def factory(row, policy, config, **settings):
        seen.update(settings)
        raise StopRollouts  # before any episode runs

    monkeypatch.setattr(dagger, "eval_env_factory", factory)
    with pytest.raises(StopRollouts):
        run_dagger(get_row("beacon_paper_likelihood"), data, tmp_path / "run", CONFIG, training=TINY, progress=False)
    assert seen == {"particles": 16, "belief_filter": "paper"}


def test_command_errors_are_one_line(dagger_run, door_dataset, stalk_dataset, tmp_path, capsys):
    out, _ = dagger_run
    base = ["dagger", "--data", str(door_dataset[0])]
    assert cli.main([*base, "--out", str(out), "--row", "PTHB"]) == 2
    assert "dagger.json exists: pass --resume" in capsys.readouterr().err
    assert cli.main([*base, "--out", str(tmp_path / "new"), "--resume"]) == 2
    assert "no DAgger run in" in capsys.readouterr().err
    assert cli.main([*base, "--out", str(tmp_path / "new")]) == 2
    assert "name the --row to train" in capsys.readouterr().err
    bc = str(out / "round_0" / "latest.pt")
    assert cli.main([*base, "--out", str(tmp_path / "new"), "--checkpoint", bc, "--down-dims", "4", "8"]) == 2
    assert "--down-dims sets round 0's training: the --checkpoint is round 0" in capsys.readouterr().err
    other = train_row(get_row("PTHB"), door_dataset[0], tmp_path / "other", {**TINY, "seed": 1}, progress=False)
    stalk = ["dagger", "--data", str(stalk_dataset[0]), "--out", str(tmp_path / "new"), "--checkpoint", str(other)]
    assert cli.main(stalk) == 2
    assert "row 'PTHB' belongs to the door domain" in capsys.readouterr().err
    belief = collect(
        "stalk", "belief", 1, 0, tmp_path / "belief", envs=1, particles=16, keep_failed=True, progress=False
    )
    short = ["dagger", "--data", str(tmp_path / "belief"), "--row", "beacon", "--out", str(tmp_path / "new")]
    assert belief["demonstrator"] == "belief" and cli.main([*short, "--max-steps", "100"]) == 2
    assert "demonstrator 'belief' cannot label these episodes: BeliefStalkExpert commit_after=300" in (
        capsys.readouterr().err
    )
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("x")
    assert cli.main([*base, "--out", str(tmp_path / "mine"), "--row", "PTHB"]) == 2
    assert "not a beacon_rl DAgger run" in capsys.readouterr().err


def test_max_labels_per_episode_keeps_each_episodes_first_steps(dagger_run, door_dataset, tmp_path):
    """M = 5 on round 1's 2 episodes of the uncapped run (the same round 0, seeds and rollouts): 2 x 5 steps stored,
    each episode's first 5, the rest counted as dropped; dagger.json and the manifest record M, and a resume with
    another M is refused."""
    capped = dataclasses.replace(CONFIG, rounds=1, max_labels_per_episode=5)
    log = run_dagger(ROW, door_dataset[0], tmp_path / "run", capped, training=TINY, progress=False)
    steps, manifest = load_dataset(tmp_path / "run" / "data")
    full = load_dataset(dagger_run[0] / "data")[0]
    mine, theirs = steps["round"] == 1, full["round"] == 1
    first = theirs & (full["step"] < 5)
    assert (
        int(mine.sum()) == 10 == int(first.sum()) == log["rounds"][0]["labels"] + log["rounds"][0]["demonstrated_steps"]
    )
    for key in ("action", "executed_action", "source"):
        assert torch.equal(steps[key][mine], full[key][first])
    entry = manifest["dagger"]["rounds"][0]
    assert entry["max_labels_per_episode"] == 5 == log["max_labels_per_episode"]
    assert entry["dropped_steps"] == int(theirs.sum()) - 10 > 0
    with pytest.raises(UserError, match=r"other settings \(max_labels_per_episode: 5 -> 6\)"):
        run_dagger(
            ROW, door_dataset[0], tmp_path / "run", dataclasses.replace(capped, max_labels_per_episode=6), training=TINY
        )
    with pytest.raises(UserError, match="--max-labels-per-episode must be >= 1, got 0"):
        DaggerConfig(max_labels_per_episode=0)
