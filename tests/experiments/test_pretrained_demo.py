"""`beacon demo` evaluates the shipped BEACON checkpoints; export_policy keeps what evaluation needs."""

import argparse
import json
import re

import pytest
import torch

from beacon_rl.experiments.showcase import pretrained_checkpoint
from beacon_rl.tasks import get_task
from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint


@pytest.mark.parametrize("domain", ["stalk", "door"])
def test_shipped_checkpoints_load_as_the_beacon_rows(domain):
    path = pretrained_checkpoint(domain)
    assert path.stat().st_size < 20 * 2**20
    state = read_checkpoint(path)
    assert state["row"] == get_task(domain).showcase_row and "optimizer" not in state
    policy = load_policy(path, row=get_task(domain).showcase_row)
    assert policy.action_normalizer.fitted


@pytest.mark.slow
def test_demo_runs_the_pretrained_door_policy(tmp_path, capsys):
    from beacon_rl.cli import demo

    (tmp_path / "PTHB_episode3.gif").write_bytes(b"GIF89a")  # left by an earlier run with --videos 4
    args = argparse.Namespace(
        domain="door", envs=4, seed=0, out=str(tmp_path), videos=1, probe=False, train=False, device="cpu"
    )
    assert demo.run(args) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["episodes"] == 4
    assert sorted(p.name for p in tmp_path.glob("*.gif")) == ["PTHB_episode0.gif"]  # the stale one is gone
    out, err = capsys.readouterr()
    assert "PTHB" in out
    # the rate and its interval in one unit; progress while the showcase episodes run and the GIFs are drawn
    assert re.search(r"SR +\d+\.\d% \[\d+\.\d%, \d+\.\d%\]", out), out
    assert "videos PTHB" in err and "GIFs" in err


def test_export_keeps_the_actions(tmp_path):
    from beacon_rl.trainers.checkpoint import export_policy

    src = pretrained_checkpoint("door")
    dst = export_policy(src, tmp_path / "again.pt")
    a, b = load_policy(src), load_policy(dst)
    td = {"observation": torch.zeros(3, a.config.obs_horizon, a.config.obs_dim)}
    from tensordict import TensorDict

    td = TensorDict(td, [3])
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(a.sample_chunk(td, generator=g1), b.sample_chunk(td, generator=g2))


def test_missing_checkpoint_is_a_clear_error(monkeypatch, tmp_path):
    from beacon_rl.experiments import showcase

    monkeypatch.setattr(showcase, "PRETRAINED", tmp_path)
    with pytest.raises(FileNotFoundError, match="beacon demo --train"):
        showcase.pretrained_checkpoint("stalk")


@pytest.mark.parametrize("domain", ["stalk", "door"])
def test_fast_path_gives_the_reference_actions_of_the_shipped_checkpoints(domain):
    from tensordict import TensorDict

    policy = load_policy(pretrained_checkpoint(domain))
    obs = torch.randn(8, policy.config.obs_horizon, policy.config.obs_dim, generator=torch.Generator().manual_seed(0))
    actions = {}
    for fast in (False, True):
        policy.fast = fast
        td = TensorDict(observation=obs, batch_size=[8])
        actions[fast] = policy.sample_chunk(td, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(actions[True], actions[False], atol=1e-5, rtol=0)
