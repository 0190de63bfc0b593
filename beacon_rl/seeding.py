"""Seeds of independent random streams, per-env seeds, and counter-based random numbers keyed per env.

`derive_seed` gives one 32-bit seed per (user seed, index, stream); every stream is allocated in the
`*_STREAM` table below, so no two uses share one by accident. An env, filter or policy of a batch
gets one seed per env (`env_seeds`), so what happens in env b depends on its own seed only,
never on which batch or process it runs in, nor on how many envs run beside it. The counter-based
draws (`counter_uniform`, `counter_normal`) give each env such a stream without a Python loop over
envs: the numbers are a hash (splitmix64) of (key, counter, index), so they can be drawn for any
subset of envs, in any order, at any position of their streams.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

# splitmix64 constants as signed int64 (torch has no uint64 arithmetic); products wrap modulo 2**64
_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15
_MIX1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_MIX2 = -7723592293110705685  # 0x94D049BB133111EB

Seeds = int | Sequence[int] | None

# The derive_seed streams: derive_seed(seed, index, stream), each stream's index named beside it.
ENV_SEED_STREAM = 0  # an env's seed: a collect batch's (index: batch), env b's of env_seeds (index: b)
DEMO_FILTER_STREAM = 1  # the particle filter of a collect batch
DEMONSTRATOR_STREAM = 2  # the demonstrator of a collect batch
ENV_STREAM = 3  # the env of evaluation episode i
FILTER_STREAM = 4  # the particle filter of evaluation episode i
POLICY_STREAM = 5  # a policy's own generator, per evaluation batch
SHOWCASE_STREAM = 6  # the seed of an evaluation's showcase episodes (index 0)
NOISE_STREAM = 7  # action noise: of a collect batch (DART), of evaluation episode i (the policy's sampling)
VALIDATION_STREAM = 8  # the evaluation seed of training's validation episodes (index 0)
TRAINING_ROLLOUT_STREAM = 9  # the evaluation seed of the rollouts `beacon train --eval-every` logs (index 0)
DAGGER_STREAM = 10  # the evaluation seed of the labelled rollouts of DAgger round r (index: r)


def derive_seed(seed: int, batch: int, stream: int) -> int:
    """Independent 32-bit seed for one stream (the `*_STREAM` table above) of one index."""
    return int(np.random.SeedSequence([seed, batch, stream]).generate_state(1)[0])


def env_seeds(seed: Seeds, num_envs: int) -> list[int]:
    """One seed per env: a sequence is taken as is (its length must be num_envs); an int s gives env b
    the seed derive_seed(s, b, ENV_SEED_STREAM); None draws s from torch's global RNG, so
    `torch.manual_seed` before construction reproduces the episodes."""
    if seed is None:
        seed = int(torch.randint(0, 2**62, ()))
    if isinstance(seed, int | np.integer):
        return [derive_seed(int(seed), b, ENV_SEED_STREAM) for b in range(num_envs)]
    seeds = [int(s) for s in seed]
    if len(seeds) != num_envs:
        raise ValueError(f"need one seed per env ({num_envs}), got {len(seeds)}")
    return seeds


def env_generators(seed: Seeds, num_envs: int, device=None) -> list[torch.Generator]:
    """One torch.Generator per env, seeded with env_seeds(seed, num_envs)."""
    return [torch.Generator(device=device).manual_seed(s) for s in env_seeds(seed, num_envs)]


def _shr(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Logical right shift of int64 (torch's >> is arithmetic)."""
    return (x >> bits) & ((1 << (64 - bits)) - 1)


def mix64(x: torch.Tensor) -> torch.Tensor:
    """splitmix64's finalizer on int64 tensors: a bijection whose outputs look independent."""
    x = (x ^ _shr(x, 30)) * _MIX1
    x = (x ^ _shr(x, 27)) * _MIX2
    return x ^ _shr(x, 31)


def env_keys(seed: Seeds, num_envs: int, device=None) -> torch.Tensor:
    """int64 keys [num_envs] of the counter-based streams of env_seeds(seed, num_envs)."""
    return mix64(torch.tensor(env_seeds(seed, num_envs), dtype=torch.int64, device=device))


def fold_in(key: torch.Tensor, counter) -> torch.Tensor:
    """The key [*key.shape] of sub-stream `counter` (an int or a tensor broadcasting with key) of `key`."""
    return mix64(key.to(torch.int64) ^ mix64(torch.as_tensor(counter, dtype=torch.int64, device=key.device)))


def _bits(key: torch.Tensor, counter, n: int) -> torch.Tensor:
    """n hashed int64 words per key: [*key.shape, n]."""
    state = fold_in(key, counter)
    index = torch.arange(1, n + 1, dtype=torch.int64, device=key.device)
    return mix64(state[..., None] + index * _GOLDEN)


def counter_uniform(key: torch.Tensor, counter, n: int, dtype=torch.float32) -> torch.Tensor:
    """Uniform draws in (0, 1), [*key.shape, n]: draw n of stream `key` at position `counter` (24 bits,
    a float32's resolution)."""
    return ((_shr(_bits(key, counter, n), 40).to(torch.float64) + 0.5) / 2.0**24).to(dtype)


def counter_normal(key: torch.Tensor, counter, n: int, dtype=torch.float32) -> torch.Tensor:
    """Standard normal draws [*key.shape, n] (Box-Muller on two counter_uniform halves)."""
    half = (n + 1) // 2
    u = counter_uniform(key, counter, 2 * half, torch.float64)
    radius = torch.sqrt(-2.0 * torch.log(u[..., :half]))
    angle = 2.0 * torch.pi * u[..., half:]
    return torch.cat((radius * torch.cos(angle), radius * torch.sin(angle)), -1)[..., :n].to(dtype)


def drawn_for(like: torch.Tensor, generator: torch.Generator | None, draw, *args, **kwargs) -> torch.Tensor:
    """draw(*args, generator=, device=, **kwargs) (torch.randn, torch.randint, ...) made on the generator's device
    (like's without one) and moved to like's: a CPU generator gives a GPU run the numbers it gives the CPU run."""
    device = like.device if generator is None else generator.device
    return draw(*args, generator=generator, device=device, **kwargs).to(like.device)
