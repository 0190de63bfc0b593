"""Shared fixtures: small recorded datasets of each domain, made once per test session."""

import pytest

import beacon_rl.tasks.eval_stack as eval_stack
from beacon_rl.cli import train as train_cli
from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.experiments import training
from beacon_rl.experiments.collect import collect
from beacon_rl.tasks import RowSpec

PARTICLES = 16  # the stalk filter's N in test datasets: enough for the stacks, cheap to record


@pytest.fixture(scope="session")
def door_dataset(tmp_path_factory):
    """(folder, manifest) of 6 door demonstrations (belief demonstrator, seed 0, 3 envs)."""
    path = tmp_path_factory.mktemp("door") / "demos"
    return path, collect("door", "belief", 6, 0, path, envs=3, progress=False)


@pytest.fixture(scope="session")
def stalk_dataset(tmp_path_factory):
    """(folder, manifest) of 4 stalk demonstrations (privileged demonstrator, k in [0, 1], seed 0)."""
    path = tmp_path_factory.mktemp("stalk") / "demos"
    return path, collect("stalk", "privileged", 4, 0, path, k="0:1", envs=2, particles=PARTICLES, progress=False)


@pytest.fixture
def synthetic_row(monkeypatch):
    """`beacon train --row synthetic` trains on a small synthetic dataset (4 episodes x 8 steps), whatever --data."""
    ds = synthetic_row_dataset(episodes=4, steps_per_episode=8)
    monkeypatch.setattr(training, "load_row_dataset", lambda data_dir, row, **horizons: ds)
    synthetic = RowSpec("synthetic", "stalk", ("observation",), "none", "a synthetic row")
    monkeypatch.setattr(train_cli, "get_row", lambda name: synthetic)
    return ds


@pytest.fixture
def seeds_used(monkeypatch):
    """Every eval stack's env and filter seeds (one per env each), as one tuple per stack built."""
    used = []
    build = eval_stack.make_recording_env

    def spy(domain, num_envs, config, seed, filter_seed=0, *args):
        used.append(tuple(v for seeds in (seed, filter_seed) for v in ([seeds] if isinstance(seeds, int) else seeds)))
        return build(domain, num_envs, config, seed, filter_seed, *args)

    monkeypatch.setattr(eval_stack, "make_recording_env", spy)
    return used
