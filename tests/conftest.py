"""Shared fixtures: small recorded datasets of each domain, made once per test session."""

import pytest

from beacon_rl.experiments.collect import collect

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
