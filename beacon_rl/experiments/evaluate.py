"""`beacon eval`: evaluate a trained row on seeded episodes, each counted exactly once.

Episodes run in batches of B envs (the row's eval stack, tasks/eval_stack.py) through a TorchRL
Collector; every env contributes its first episode, whatever its length (rollouts.first_episodes),
so the rates are over all N episodes, not over the first ones to finish. Episode i's scene, its
particle filter's draws and the policy's sampling noise come from seeds of (seed, i) on streams of
their own (one per env of its batch: seeding.env_seeds), so one seed gives every row the same N
episodes whatever the batch size B, the number of worker processes and the caller's thread count (rollouts run
on one intra-op thread: rollouts.ROLLOUT_THREADS), never those of the demonstrations recorded with
that seed.

Metrics (metrics.json: the task's, Task.metrics), over the N episodes, at each one's last step:
- stalk: success and insertion rates with 95% Wilson intervals, steps, the final dist_cm and
  align_deg (of every episode, deployed or not), contact onsets, and the belief entropy
  (GaussianSummary's h): its per-step mean over the episodes still running (index 0 = reset)
  and its mean at each episode's end; where the failures come from (calibration.failure_classes:
  never deployed, deployed on a wrong belief, deployed off its own belief), as shares of all episodes;
- door: success rate with its interval, steps (T_exec), final dtheta_H / dtheta_L, n_grasp;
- every task: each episode's success (0 / 1, in episode order), for paired comparisons of rows on the same episodes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from beacon_rl.experiments.rollouts import first_episodes
from beacon_rl.files import UserError
from beacon_rl.seeding import ENV_STREAM, FILTER_STREAM, NOISE_STREAM, POLICY_STREAM, SHOWCASE_STREAM, derive_seed
from beacon_rl.tasks import RowSpec, env_config, get_row, get_task, record_next_keys
from beacon_rl.tasks.eval_stack import eval_policy, make_eval_env
from beacon_rl.tasks.stalk import DEFAULT_FILTER, LEGACY_FILTER
from beacon_rl.tasks.task import ENTROPY


def episode_seeds(seed: int, first: int, count: int) -> tuple[list[int], list[int], list[int]]:
    """The env, filter and noise seeds of evaluation episodes first, ..., first + count - 1 of `seed`."""
    ids = range(first, first + count)
    return tuple([derive_seed(seed, i, stream) for i in ids] for stream in (ENV_STREAM, FILTER_STREAM, NOISE_STREAM))


def run_first_episodes(
    make_env: Callable,
    make_policy: Callable,
    episodes: int,
    num_envs: int,
    seed: int,
    keys=None,
    next_keys=(),
    desc: str = "eval",
    progress: bool = True,
    workers: int = 1,
) -> list:
    """N first episodes over ceil(N / B) batches: make_env(env_seeds, filter_seeds, noise_seeds) builds a
    batch of len(env_seeds) envs, env b running the episode of those seeds; make_policy(seed) a policy.

    Episode i gets derive_seed(seed, i, stream) on the env, filter and noise streams, so its outcome
    does not depend on B or W. With workers W > 1 each batch of B envs runs as W processes of B / W
    envs (make_env must then be picklable: a module-level function or a partial of one); the last
    batch's extra episodes (indices N and above, in env order) are dropped. A policy with a generator
    of its own (make_policy's seed is derive_seed(seed, batch, POLICY_STREAM)) still depends on the batch.
    """
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes and envs must be >= 1, got {episodes} and {num_envs}")
    if workers < 1 or num_envs % workers:
        raise ValueError(f"workers must be >= 1 and divide the batch size B = {num_envs}, got {workers}")

    seeds = functools.partial(episode_seeds, seed)
    out = []
    bar = tqdm(total=episodes, desc=desc, unit="ep", disable=not progress)
    for batch in range(math.ceil(episodes / num_envs)):
        first, size = len(out), min(num_envs, episodes - len(out))
        policy = make_policy(derive_seed(seed, batch, POLICY_STREAM))
        with torch.no_grad():
            if workers == 1:
                env = make_env(*seeds(first, size))
                out += first_episodes(env, policy, keys=keys, next_keys=next_keys, progress=bar)
                env.close()
            else:
                per = num_envs // workers
                factories = [functools.partial(make_env, *seeds(first + w * per, per)) for w in range(workers)]
                out += first_episodes(
                    factories, policy, keys=keys, next_keys=next_keys, progress=bar, envs_per_worker=per
                )[:size]
    bar.close()
    return out


def _make_row_env(
    row: RowSpec,
    config,
    particles: int,
    belief_filter: str,
    policy_config,
    env_seeds,
    filter_seeds,
    noise_seeds,
    device=None,
):
    """The row's eval stack for a policy of `policy_config`; a policy whose observation size is not the
    row's (trained on an earlier version of its inputs) is refused before any episode runs."""
    c = policy_config
    env = make_eval_env(
        row,
        len(env_seeds),
        config,
        env_seeds,
        c.obs_horizon,
        c.pred_horizon,
        c.action_dim,
        particles=particles,
        filter_seed=filter_seeds,
        noise_seed=noise_seeds,
        belief_filter=belief_filter,
        device=device,
    )
    size = env.observation_spec["observation"].shape[-1]
    if size != c.obs_dim:
        env.close()
        raise UserError(
            f"the policy reads {c.obs_dim} observation numbers per step, row {row.name!r} gives {size}: "
            "it was trained on another version of the row's inputs; retrain it on this version"
        )
    return env


def eval_next_keys(domain: str) -> tuple:
    """The ("next", ...) entries an evaluated step keeps: the recorded ones, the belief entropy and the final
    state the task's metrics read (Task.final_keys: the stalk's failure classes)."""
    return (*record_next_keys(domain), ENTROPY, *get_task(domain).final_keys)


def eval_env_factory(
    row: RowSpec, policy, config, particles: int = 1000, belief_filter: str = DEFAULT_FILTER
) -> Callable:
    """make_env(env_seeds, filter_seeds, noise_seeds) building the row's eval stack (base env `config`) for
    `policy`, on the policy's device; a partial of a module-level function, so worker processes can unpickle it."""
    device = next(policy.parameters()).device
    return functools.partial(_make_row_env, row, config, particles, belief_filter, policy.config, device=device)


@dataclass
class Evaluation:
    """metrics: the task's metrics over the N episodes; episodes: those N (light keys); showcase: the
    extra episodes recorded with every key (particle clouds, beliefs) for videos and figures."""

    metrics: dict
    episodes: list
    showcase: list


def evaluate_policy(
    row: RowSpec,
    policy,
    episodes: int,
    seed: int,
    config=None,
    num_envs: int = 50,
    particles: int = 1000,
    showcase: int = 0,
    progress: bool = True,
    workers: int = 1,
    belief_filter: str = DEFAULT_FILTER,
) -> Evaluation:
    """Evaluate a trained diffusion policy of `row` on N seeded episodes of the base env `config`
    (default: the domain's, k = 1.0), plus `showcase` episodes of a batch of their own; `particles` and
    `belief_filter` set the stalk's filter (checkpoint_filter gives those its demonstrations were recorded with)."""
    config = env_config(row.domain) if config is None else config
    make_env = eval_env_factory(row, policy, config, particles, belief_filter)
    step_policy = eval_policy(policy, row)

    def make_policy(_batch_seed):  # the policy's noise is keyed per episode by the eval env (NoiseKeys)
        return step_policy

    next_keys = eval_next_keys(row.domain)
    run = run_first_episodes(
        make_env,
        make_policy,
        episodes,
        num_envs,
        seed,
        keys=[ENTROPY],
        next_keys=next_keys,
        desc=f"eval {row.name}",
        progress=progress,
        workers=workers,
    )
    shown = []
    if showcase > 0:
        shown = run_first_episodes(
            make_env,
            make_policy,
            showcase,
            showcase,
            derive_seed(seed, 0, SHOWCASE_STREAM),
            keys=None,
            next_keys=next_keys,
            desc=f"videos {row.name}",
            progress=progress,
        )
    return Evaluation(get_task(row.domain).metrics(run, config), run, shown)


def save_videos(row: RowSpec, episodes: list, out, config, progress: bool = True) -> list[Path]:
    """One GIF per episode (stalk: particles drawn; door: with its belief panel; a status bar, the outcome held).

    The row's GIFs of an earlier (or killed) run in `out` are removed first, so the folder never mixes
    two runs' GIFs; a bar counts the frames drawn (a long stalk episode takes a minute)."""
    from beacon_rl.experiments.episode_videos import save_episode_gif

    for stale in Path(out).glob(f"{row.name}_episode*.gif"):
        stale.unlink()
    bar = tqdm(
        total=sum(ep.shape[0] for ep in episodes), desc="GIFs", unit="frame", disable=not progress or not episodes
    )
    paths = []
    for i, ep in enumerate(episodes):
        paths.append(save_episode_gif(ep, row.domain, config, Path(out) / f"{row.name}_episode{i}.gif"))
        bar.update(ep.shape[0])
    bar.close()
    return paths


def format_table(rows: dict[str, dict]) -> str:
    """A short fixed-width table of rows -> metrics (rates with their 95% interval and trial count; then the
    row's task's own columns, Task.summary)."""
    lines = []
    for name, m in rows.items():
        low, high = m["success_ci95"]
        parts = [f"{name:<28}", f"SR {m['success_rate']:6.1%} [{low:.1%}, {high:.1%}]"]
        summary = get_task(get_row(name).domain).summary
        lines.append("  ".join(parts + (summary(m) if summary else [])) + f"  (n={m['episodes']})")
    return "\n".join(lines)


def checkpoint_filter(state: dict) -> dict:
    """{"particles", "belief_filter"} of the stalk filter the row's demonstrations were recorded with, from the
    manifest a checkpoint (or {"manifest": a dataset's}) holds: 1000 and the legacy settings where it does not say."""
    manifest = state.get("manifest", {})
    return {
        "particles": int(manifest.get("particles", 1000)),
        "belief_filter": str(manifest.get("belief_filter", LEGACY_FILTER)),
    }
