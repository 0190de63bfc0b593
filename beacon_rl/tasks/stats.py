"""Statistics of evaluation episodes: Wilson intervals for rates, means over episodes still running, final steps.

Rates over a few dozen trials are reported with the Wilson score interval, which (unlike the
normal approximation p +- z sqrt(p(1-p)/n)) stays inside [0, 1] and is not degenerate at 0 or
n successes: with p = k/n,
    centre = (p + z^2 / 2n) / (1 + z^2 / n),
    half   = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from beacon_rl.tasks.task import ENTROPY

Z95 = 1.959963984540054  # two-sided 95% standard normal quantile


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """(lo, hi) Wilson score interval of `successes` out of `trials` (default 95%)."""
    if trials < 1:
        raise ValueError(f"a rate needs at least one trial, got trials={trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials={trials}], got {successes}")
    p = successes / trials
    z2n = z * z / trials
    centre = (p + z2n / 2) / (1 + z2n)
    half = z * math.sqrt(p * (1 - p) / trials + z2n / (4 * trials)) / (1 + z2n)
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_value(x: torch.Tensor) -> float:
    """The mean as a Python float, summed in float64 (the tables' figures do not depend on the dtype)."""
    return float(x.double().mean())


def mean_steps(episodes: Sequence[TensorDictBase]) -> float:
    """Mean episode length in env-steps (each episode a TensorDict of its steps)."""
    return mean_value(torch.tensor([ep.shape[0] for ep in episodes]))


def rate_with_interval(flags: torch.Tensor) -> tuple[float, list[float]]:
    """(rate, [lo, hi]) of a boolean tensor of per-episode outcomes, one entry per episode."""
    flags = flags.reshape(-1).bool()
    n, k = flags.numel(), int(flags.sum())
    return k / max(n, 1), list(wilson_interval(k, n))


def running_mean_std(traces: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-step (mean, std, count) [T_max] over the traces [T_i] still running at each step.

    Step t averages the episodes with T_i > t only: an episode that ended contributes nothing
    afterwards (no padding with its last value). The std is the population std (0 for one trace).
    """
    if not traces:
        raise ValueError("running_mean_std needs at least one trace")
    lengths = torch.tensor([t.numel() for t in traces])
    padded = torch.nn.utils.rnn.pad_sequence([t.reshape(-1).double() for t in traces], batch_first=True)
    running = torch.arange(padded.shape[1])[None, :] < lengths[:, None]
    count = running.sum(0)
    mean = (padded * running).sum(0) / count
    var = (((padded - mean) * running) ** 2).sum(0) / count
    return mean, var.sqrt(), count


def episode_outcomes(episodes: Sequence[TensorDictBase]) -> TensorDictBase:
    """The last ("next", ...) entries of each episode (final metrics, done flags, ...), stacked to [E]."""
    return torch.stack([ep.get("next")[-1] for ep in episodes], 0)


def entropy_trace(episode) -> torch.Tensor:
    """The belief entropy [T + 1] of an episode: at reset, then after each of its T steps."""
    return torch.cat((episode.get(ENTROPY)[:1, 0], episode.get(("next", *ENTROPY))[:, 0]))


def paired_difference(a: Sequence[int], b: Sequence[int], z: float = Z95) -> dict:
    """Success of row a minus row b on the same episodes (0 / 1 outcomes in the same order), paired.

    With n episodes of which n10 a alone and n01 b alone succeeded: the difference d = (n10 - n01) / n, its
    Wald interval for paired proportions d +- z sqrt(n10 + n01 - n d^2) / n (clipped to [-1, 1]), and McNemar's
    exact two-sided p-value: twice the binomial(n10 + n01, 1/2) tail at min(n10, n01), at most 1.
    """
    if len(a) != len(b) or not a:
        raise ValueError(f"paired outcomes need the same episodes (and at least one), got {len(a)} and {len(b)}")
    n = len(a)
    n10 = sum(1 for x, y in zip(a, b) if x and not y)
    n01 = sum(1 for x, y in zip(a, b) if y and not x)
    d = (n10 - n01) / n
    half = z * math.sqrt(max(n10 + n01 - n * d * d, 0.0)) / n
    discordant = n10 + n01
    tail = sum(math.comb(discordant, i) for i in range(min(n10, n01) + 1)) / 2**discordant
    return {
        "difference": d,
        "difference_ci95": [max(-1.0, d - half), min(1.0, d + half)],
        "only_first": n10,
        "only_second": n01,
        "episodes": n,
        "mcnemar_p": min(1.0, 2 * tail),
    }
