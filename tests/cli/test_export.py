"""`beacon export`: a shipped checkpoint from a run's, the same actions, its provenance, the same bytes twice."""

import json

import pytest
import torch

import beacon_rl
from beacon_rl import cli
from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.trainers.checkpoint import export_policy, load_policy, read_checkpoint
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 4-step run folder of row PTHB (synthetic data): latest.pt, best.pt."""
    out = tmp_path_factory.mktemp("run")
    ds = synthetic_row_dataset(episodes=4, steps_per_episode=8, row="PTHB")
    pcfg = DiffusionPolicyConfig(obs_dim=6, action_dim=3, down_dims=(8, 16), sampler="ddim", num_inference_steps=2)
    DiffusionTrainer(ds, pcfg, TrainerConfig(steps=4, batch_size=8, warmup_steps=1, val_every=2), out).fit(
        progress=False
    )
    return out


def test_export_round_trips_the_actions_and_records_where_it_came_from(run, tmp_path, capsys):
    assert cli.main(["export", str(run / "latest.pt"), "--name", "mine", "--dir", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    shipped = read_checkpoint(tmp_path / "mine.pt")
    assert "optimizer" not in shipped and "rng" not in shipped
    provenance = shipped["provenance"]
    assert provenance["source"] == str(run / "latest.pt") and provenance["step"] == 4
    assert provenance["selection"] == "the last step trained of a 4-step run" and len(provenance["source_sha256"]) == 64
    assert provenance["commit"] is None or len(provenance["commit"]) == 40
    policy, source = beacon_rl.load_pretrained(tmp_path / "mine.pt").policy, load_policy(run / "latest.pt")
    obs = synthetic_row_dataset(episodes=4, steps_per_episode=8)[torch.arange(3)].select("observation")
    assert torch.equal(policy.set_seed(3)(obs.clone())["action_chunk"], source.set_seed(3)(obs.clone())["action_chunk"])
    first = (tmp_path / "mine.pt").read_bytes()
    assert cli.main(["export", str(run / "latest.pt"), "--name", "mine", "--dir", str(tmp_path)]) == 0
    assert (tmp_path / "mine.pt").read_bytes() == first  # deterministic: the same input gives the same file


def test_export_names_the_selection_rule(run, tmp_path):
    assert cli.main(["export", str(run / "best.pt"), "--name", "best", "--dir", str(tmp_path)]) == 0
    assert read_checkpoint(tmp_path / "best.pt")["provenance"]["selection"].startswith("lowest validation diffusion")
    log = {
        "candidates": [
            {"step": 2, "success_rate": 0.25, "episodes": 4},
            {"step": 4, "success_rate": 0.5, "episodes": 4},
        ]
    }
    (run / "selection.json").write_text(json.dumps({**log, "selected_step": 4}))
    export_policy(run / "latest.pt", run / "selected.pt")
    assert cli.main(["export", str(run / "selected.pt"), "--name", "chosen", "--dir", str(tmp_path)]) == 0
    selection = read_checkpoint(tmp_path / "chosen.pt")["provenance"]["selection"]
    assert selection == "highest success on 4 validation episodes of a 4-step run (25% at step 2, 50% at step 4)"


@pytest.mark.parametrize(
    "make, cause",
    [
        (lambda run, tmp: tmp / "missing.pt", "no checkpoint at"),
        (lambda run, tmp: (tmp / "junk.pt").write_bytes(b"not a checkpoint") and tmp / "junk.pt", "not a readable checkpoint"),
        (lambda run, tmp: (tmp / "copy.pt").write_bytes((run / "latest.pt").read_bytes()) and tmp / "copy.pt",
         "cannot tell how it was chosen"),
    ],
)  # fmt: skip
def test_export_refuses_what_is_not_a_run_checkpoint_in_one_line(make, cause, run, tmp_path, capsys):
    source = make(run, tmp_path)
    assert cli.main(["export", str(source), "--name", "x", "--dir", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("beacon export: error: ") and cause in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_export_refuses_a_name_that_is_not_a_file_stem(run, capsys):
    with pytest.raises(SystemExit):
        cli.main(["export", str(run / "latest.pt"), "--name", "../x"])
    assert "--name: a name is letters, digits" in capsys.readouterr().err
