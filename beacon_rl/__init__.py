"""beacon_rl: BEACON (Belief-Enabled Adaptive CONtrol) as a TorchRL pipeline.

The facade: a shipped (or trained) checkpoint, its row's evaluation env and a rollout, without
copying a policy's horizons or action size by hand. Each call imports its layers when it runs,
so `import beacon_rl` stays cheap. Example (tests/test_facade.py runs this very text)::

    import beacon_rl

    policy = beacon_rl.load_pretrained("PTHB_door")  # a shipped checkpoint ("beacon_stalk", ...) or a path
    env = beacon_rl.make_env(policy, num_envs=4, seed=0)  # its row's eval stack (the stalk's also takes k=)
    result = beacon_rl.rollout(policy, env)  # each env's first episode, with the metrics of `beacon eval`
    print(f"success {result.metrics['success_rate']:.0%} over {result.metrics['episodes']} episodes")
    print(result.episodes[0]["belief"].shape)  # [steps, 24]: the latch and handle histograms it read
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from beacon_rl.heap import keep_freed_memory  # the caller's choice, never applied at import (heap.py)

__version__ = "0.1.0"


@dataclass(frozen=True)
class Pretrained:
    """A loaded checkpoint: its EMA policy (eval mode), the row it was trained for, and the particle filter
    its demonstrations were recorded with ({"particles", "belief_filter"}: the stalk's; the eval env's default)."""

    policy: Any  # modules.diffusion_policy.DiffusionPolicy
    row: Any  # tasks.RowSpec
    stalk_filter: dict

    @property
    def config(self):
        """The policy's DiffusionPolicyConfig: horizons, action size, sampler."""
        return self.policy.config


def load_pretrained(name_or_path, device="auto", **overrides) -> Pretrained:
    """A checkpoint shipped in beacon_rl/pretrained/ (by name: "beacon_stalk", "PTHB_door", ...) or at a
    path, its policy on `device` ("auto": cuda when torch sees a GPU, else cpu; "cpu", "cuda" or a
    torch.device; make_env builds its env there). `overrides` go to trainers.checkpoint.load_policy (sampler,
    num_inference_steps, action_horizon, replan_on_events)."""
    from pathlib import Path

    from beacon_rl.devices import resolve_device
    from beacon_rl.experiments.evaluate import checkpoint_filter
    from beacon_rl.experiments.showcase import PRETRAINED
    from beacon_rl.files import UserError
    from beacon_rl.tasks import get_row
    from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint

    path = PRETRAINED / f"{name_or_path}.pt"
    if not path.is_file():
        path = Path(name_or_path)
    if not path.is_file():
        shipped = ", ".join(sorted(p.stem for p in PRETRAINED.glob("*.pt")))
        raise UserError(f"no checkpoint {str(name_or_path)!r}: give a path or a shipped name ({shipped})")
    state = read_checkpoint(path)
    policy = load_policy(path, device=resolve_device(device), **overrides)
    return Pretrained(policy, get_row(state["row"]), checkpoint_filter(state))


def make_env(
    row_or_policy,
    num_envs: int = 1,
    seed: int = 0,
    k=None,
    max_steps: int | None = None,
    particles: int | None = None,
    belief_filter: str | None = None,
    device="auto",
):
    """The batched env of a row (a RowSpec or its name: the recording stack plus its float "observation")
    or, for a Pretrained policy, its row's evaluation stack (observation windows, chunk executor, noise
    keys) sized from the policy's config. Env b runs episode b of `beacon eval --seed SEED` (its scene,
    filter and policy noise); `k`: the stalk's initial-estimate noise scale (a number or "LO:HI",
    default 1.0; none for the door); `max_steps` caps episodes (default: the env's); `particles` and
    `belief_filter` (tasks.stalk.BELIEF_FILTERS): the stalk filter's (default: the policy's demonstrations',
    else those the row's demonstrations are recorded with: tasks.row_settings); `device`: a row's env's (as
    load_pretrained's), a Pretrained's is its policy's."""
    import dataclasses

    from beacon_rl.devices import resolve_device
    from beacon_rl.experiments.evaluate import episode_seeds, eval_env_factory
    from beacon_rl.tasks import env_config, get_row, parse_k, row_settings
    from beacon_rl.tasks.eval_stack import make_row_env
    from beacon_rl.tasks.stalk import DEFAULT_FILTER

    pretrained = row_or_policy if isinstance(row_or_policy, Pretrained) else None
    row = pretrained.row if pretrained else row_or_policy
    row = get_row(row) if isinstance(row, str) else row
    config = env_config(row.domain, parse_k(k, row.domain))
    if max_steps is not None:
        config = dataclasses.replace(config, max_steps=max_steps)
    env_seeds, filter_seeds, noise_seeds = episode_seeds(seed, 0, num_envs)
    defaults = {"particles": 1000, "belief_filter": DEFAULT_FILTER}
    stalk_filter = pretrained.stalk_filter if pretrained else {**defaults, **row_settings(row)}
    particles = stalk_filter["particles"] if particles is None else particles
    belief_filter = stalk_filter["belief_filter"] if belief_filter is None else belief_filter
    if pretrained is None:
        device = resolve_device(device)
        return make_row_env(row, num_envs, config, env_seeds, particles, filter_seeds, belief_filter, device)
    return eval_env_factory(row, pretrained.policy, config, particles, belief_filter)(
        env_seeds, filter_seeds, noise_seeds
    )


def rollout(policy: Pretrained, env):
    """Each env's first episode under the policy (chunks executed as `beacon eval` does), every key kept,
    and the evaluator's metrics over them: an experiments.evaluate.Evaluation (metrics, episodes)."""
    import torch

    from beacon_rl.experiments.evaluate import Evaluation, eval_next_keys
    from beacon_rl.experiments.rollouts import first_episodes
    from beacon_rl.tasks import get_task
    from beacon_rl.tasks.eval_stack import eval_policy

    domain = policy.row.domain
    with torch.no_grad():
        episodes = first_episodes(
            env, eval_policy(policy.policy, policy.row), keys=None, next_keys=eval_next_keys(domain)
        )
    return Evaluation(get_task(domain).metrics(episodes), episodes, [])


__all__ = ["Pretrained", "keep_freed_memory", "load_pretrained", "make_env", "rollout"]
