"""The facade (beacon_rl.load_pretrained / make_env / rollout): the module's example runs as written, and
its rollouts are the evaluator's episodes, metrics included."""

import contextlib
import dataclasses
import io
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import beacon_rl
from beacon_rl.experiments.evaluate import evaluate_policy
from beacon_rl.files import UserError
from beacon_rl.tasks import env_config


def example() -> str:
    """The indented block after "::" in beacon_rl's docstring (the README shows the same lines)."""
    block = beacon_rl.__doc__.split("::\n\n", 1)[1]
    return textwrap.dedent(block)


def test_the_readme_shows_the_example_that_runs():
    readme = (Path(beacon_rl.__file__).resolve().parents[1] / "README.md").read_text()
    assert example().strip() in readme


@pytest.mark.slow
def test_the_docstring_example_runs_as_written():
    out, scope = io.StringIO(), {}
    with contextlib.redirect_stdout(out):
        exec(example(), scope)
    result = scope["result"]
    assert result.metrics["episodes"] == 4 and all(bool(ep["next", "done"][-1]) for ep in result.episodes)
    assert out.getvalue().splitlines() == [
        f"success {result.metrics['success_rate']:.0%} over 4 episodes",
        f"torch.Size([{result.episodes[0].shape[0]}, 24])",
    ]


@pytest.mark.parametrize("name", ["beacon_stalk", "PTHB_door"])
def test_a_rollout_is_the_evaluators_episodes(name):
    policy = beacon_rl.load_pretrained(name)
    ours = beacon_rl.rollout(policy, beacon_rl.make_env(policy, num_envs=3, seed=5, max_steps=24))
    config = dataclasses.replace(env_config(policy.row.domain), max_steps=24)
    theirs = evaluate_policy(policy.row, policy.policy, 3, 5, config, num_envs=3, **policy.stalk_filter)
    assert ours.metrics == theirs.metrics
    assert all(torch.equal(a["action"], b["action"]) for a, b in zip(ours.episodes, theirs.episodes, strict=True))


def test_a_row_env_meets_the_policys_episodes():
    policy = beacon_rl.load_pretrained("beacon_stalk")
    row_env = beacon_rl.make_env("beacon", num_envs=2, seed=3, **policy.stalk_filter)
    policy_env = beacon_rl.make_env(policy, num_envs=2, seed=3)
    assert torch.equal(row_env.reset()["observation"], policy_env.reset()["observation"][..., -1, :])
    assert policy.config.obs_dim == row_env.observation_spec["observation"].shape[-1] == 32


def test_unknown_names_and_settings_are_one_line_errors():
    with pytest.raises(UserError, match=r"no checkpoint 'no_such'.*PTHB_door, beacon_stalk"):
        beacon_rl.load_pretrained("no_such")
    with pytest.raises(UserError, match="the door takes none"):
        beacon_rl.make_env("PTHB", k=0.5)


def test_import_beacon_rl_stays_cheap():
    code = "import sys, beacon_rl; print(sorted({'torch', 'torchrl'} & set(sys.modules)))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "[]\n"
