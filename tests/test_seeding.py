"""Per-env seeds and counter-based draws: splitmix64 by hand, uniform and normal statistics, keys independent of the layout."""

import ast
import math
from pathlib import Path

import pytest
import torch

import beacon_rl
from beacon_rl import seeding
from beacon_rl.seeding import counter_normal, counter_uniform, derive_seed, env_keys, env_seeds, mix64

MASK = (1 << 64) - 1


def _splitmix_finalizer(x: int) -> int:
    x &= MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & MASK
    return x ^ (x >> 31)


def _signed(x: int) -> int:
    return x - (1 << 64) if x >= 1 << 63 else x


def test_mix64_is_splitmix64_with_wrapping_int64():
    values = [0, 1, 12345, -1, (1 << 63) - 1, -(1 << 63), 0x9E3779B97F4A7C15 - (1 << 64)]
    got = mix64(torch.tensor(values, dtype=torch.int64)).tolist()
    assert got == [_signed(_splitmix_finalizer(v)) for v in values]
    assert _splitmix_finalizer(1) == 0x5692161D100B05E5  # splitmix64's finalizer of 1, by hand


def test_uniform_and_normal_statistics():
    keys = env_keys(7, 64)
    u = counter_uniform(keys, 0, 1000)
    assert u.shape == (64, 1000) and 0 < u.min() and u.max() < 1
    assert abs(u.mean().item() - 0.5) < 0.005 and abs(u.var().item() - 1 / 12) < 0.002
    z = counter_normal(keys, 3, 1001)
    assert z.shape == (64, 1001)
    assert abs(z.mean().item()) < 0.02 and abs(z.std().item() - 1) < 0.02
    assert abs((z.abs() < 1).float().mean().item() - math.erf(1 / math.sqrt(2))) < 0.01
    corr = torch.corrcoef(torch.stack((z[:, :-1].reshape(-1), z[:, 1:].reshape(-1))))[0, 1]
    assert abs(corr) < 0.01  # neighbouring draws look independent


def test_an_envs_draws_depend_on_its_key_and_counter_only():
    keys = env_keys(7, 8)
    whole = counter_uniform(keys, torch.tensor(5), 10)
    halves = torch.cat((counter_uniform(keys[:3], 5, 10), counter_uniform(keys[3:], 5, 10)))
    assert torch.equal(whole, halves)  # any split of the batch gives the same numbers per env
    assert torch.equal(counter_uniform(keys, torch.full((8,), 5), 10), whole)  # per-env counters
    assert not torch.equal(counter_uniform(keys, 6, 10), whole)  # the next position differs
    assert len(set(counter_uniform(keys, 5, 1)[:, 0].tolist())) == 8  # envs differ
    assert torch.equal(env_keys(7, 3), keys[:3])  # an env's key does not depend on the batch size
    assert not torch.equal(env_keys(8, 8), keys)  # seeds differ


def test_env_seeds_of_an_int_do_not_depend_on_the_batch_size():
    assert env_seeds(5, 4)[:2] == env_seeds(5, 2) == [derive_seed(5, 0, 0), derive_seed(5, 1, 0)]
    assert env_seeds([3, 9], 2) == [3, 9]
    torch.manual_seed(1)
    drawn = env_seeds(None, 3)
    torch.manual_seed(1)
    assert env_seeds(None, 3) == drawn  # None: from torch's global RNG
    with pytest.raises(ValueError, match="one seed per env"):
        env_seeds([1, 2, 3], 2)


def test_every_stream_is_allocated_once_in_the_table():
    streams = {name: value for name, value in vars(seeding).items() if name.endswith("_STREAM")}
    assert len(streams) >= 9 and len(set(streams.values())) == len(streams)


def test_derive_seed_is_defined_once_and_every_call_names_its_stream():
    defined, bare = [], []
    for path in sorted(Path(beacon_rl.__file__).parent.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef) and node.name == "derive_seed":
                defined.append(path.name)
            called = isinstance(node, ast.Call) and getattr(node.func, "id", None) == "derive_seed"
            if called and len(node.args) == 3 and isinstance(node.args[2], ast.Constant):
                bare.append(f"{path.name}:{node.lineno}")
    assert defined == ["seeding.py"] and bare == []
