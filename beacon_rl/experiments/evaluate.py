"""`beacon eval`: evaluate a trained row on seeded episodes, each counted exactly once.

Episodes run in batches of B envs (the row's eval stack, tasks/eval_stack.py) through a TorchRL
Collector; every env contributes its first episode, whatever its length (rollouts.first_episodes),
so the rates are over all N episodes, not over the first ones to finish. Episode i's scene, its
particle filter's draws and the policy's sampling noise come from seeds of (seed, i) on streams of
their own (one per env of its batch: seeding.env_seeds), so one seed gives every row the same N
episodes whatever the batch size B, the number of worker processes and the caller's thread count (rollouts run
on one intra-op thread: rollouts.ROLLOUT_THREADS), never those of the demonstrations recorded with
that seed.

Metrics (metrics.json), over the N episodes, at each one's last step:
- stalk: success and insertion rates with 95% Wilson intervals, steps, the final dist_cm and
  align_deg (of every episode, deployed or not), contact onsets, and the belief entropy
  (GaussianSummary's h): its per-step mean over the episodes still running (index 0 = reset)
  and its mean at each episode's end; where the failures come from (calibration.failure_classes:
  never deployed, deployed on a wrong belief, deployed off its own belief), as shares of all episodes;
- door: success rate with its interval, steps (T_exec), final dtheta_H / dtheta_L, n_grasp;
- both: each episode's success (0 / 1, in episode order), for paired comparisons of rows on the same episodes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from beacon_rl.experiments.calibration import FAILURES, as_stalk_state, failure_classes
from beacon_rl.experiments.rollouts import episode_outcomes, first_episodes
from beacon_rl.experiments.stats import rate_with_interval, running_mean_std
from beacon_rl.files import UserError
from beacon_rl.seeding import ENV_STREAM, FILTER_STREAM, NOISE_STREAM, POLICY_STREAM, SHOWCASE_STREAM, derive_seed
from beacon_rl.tasks import RowSpec, env_config, record_next_keys
from beacon_rl.tasks.eval_stack import eval_policy, make_eval_env
from beacon_rl.tasks.stalk import DEFAULT_FILTER, LEGACY_FILTER

ENTROPY = ("belief_info", "entropy")
STALK_METRICS = (
    "episodes",
    "success_rate",
    "success_ci95",
    "insertion_rate",
    "insertion_ci95",
    "steps_mean",
    "dist_cm_mean",
    "align_deg_mean",
    "contacts_mean",
    "entropy_per_step",
    "entropy_final_mean",
    "never_deployed_rate",
    "belief_wrong_rate",
    "motor_rate",
    "success_per_episode",
)
DOOR_METRICS = (
    "episodes",
    "success_rate",
    "success_ci95",
    "steps_mean",
    "dtheta_H_mean",
    "dtheta_L_mean",
    "n_grasp_mean",
    "success_per_episode",
)
# ("next", ...) keys an evaluation keeps besides the recorded ones, for the failure classes
FINAL_KEYS = {"stalk": ("belief", "gripper", ("truth", "state")), "door": ()}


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


def entropy_trace(episode) -> torch.Tensor:
    """The belief entropy [T + 1] of an episode: at reset, then after each of its T steps."""
    return torch.cat((episode.get(ENTROPY)[:1, 0], episode.get(("next", *ENTROPY))[:, 0]))


def _mean(x: torch.Tensor) -> float:
    return float(x.double().mean())


def stalk_metrics(episodes: list, config=None) -> dict:
    """The stalk metrics of STALK_METRICS over the episodes (see the module docstring); `config` (default the
    domain's) gives the success thresholds the failure classes test the belief mean against."""
    final = episode_outcomes(episodes)
    metrics = final.get("metrics")
    gripper = final.get("gripper")
    pose = torch.stack((gripper[:, 0], gripper[:, 1], torch.atan2(gripper[:, 3], gripper[:, 2])), -1)
    classes = failure_classes(
        final.get(("truth", "state")),
        as_stalk_state(final.get("belief")[:, :6]),
        pose,
        metrics.get("deployed").reshape(-1),
        metrics.get("success").reshape(-1),
        env_config("stalk") if config is None else config,
    )
    success, success_ci = rate_with_interval(metrics.get("success"))
    inserted, inserted_ci = rate_with_interval(metrics.get("inserted"))
    entropy_mean, _, _ = running_mean_std([entropy_trace(ep) for ep in episodes])
    return {
        "episodes": len(episodes),
        "success_rate": success,
        "success_ci95": success_ci,
        "insertion_rate": inserted,
        "insertion_ci95": inserted_ci,
        "steps_mean": _mean(torch.tensor([ep.shape[0] for ep in episodes])),
        "dist_cm_mean": _mean(metrics.get("dist_cm")),
        "align_deg_mean": _mean(metrics.get("align_deg")),
        "contacts_mean": _mean(final.get("contacts")),
        "entropy_per_step": entropy_mean.tolist(),
        "entropy_final_mean": _mean(final.get(ENTROPY)),
        **{f"{name}_rate": _mean(classes[name]) for name in FAILURES},
        "success_per_episode": metrics.get("success").reshape(-1).int().tolist(),
    }


def door_metrics(episodes: list, config=None) -> dict:
    """The door metrics of DOOR_METRICS over the episodes (`config` unused: the stalk's takes one)."""
    final = episode_outcomes(episodes).get("metrics")
    success, success_ci = rate_with_interval(final.get("success"))
    return {
        "episodes": len(episodes),
        "success_rate": success,
        "success_ci95": success_ci,
        "steps_mean": _mean(torch.tensor([ep.shape[0] for ep in episodes])),
        "dtheta_H_mean": _mean(final.get("dtheta_H")),
        "dtheta_L_mean": _mean(final.get("dtheta_L")),
        "n_grasp_mean": _mean(final.get("n_grasp")),
        "success_per_episode": final.get("success").reshape(-1).int().tolist(),
    }


METRICS = {"stalk": stalk_metrics, "door": door_metrics}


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
    state the failure classes read (METRICS)."""
    return (*record_next_keys(domain), ENTROPY, *FINAL_KEYS[domain])


def eval_env_factory(
    row: RowSpec, policy, config, particles: int = 1000, belief_filter: str = DEFAULT_FILTER
) -> Callable:
    """make_env(env_seeds, filter_seeds, noise_seeds) building the row's eval stack (base env `config`) for
    `policy`, on the policy's device; a partial of a module-level function, so worker processes can unpickle it."""
    device = next(policy.parameters()).device
    return functools.partial(_make_row_env, row, config, particles, belief_filter, policy.config, device=device)


@dataclass
class Evaluation:
    """metrics: METRICS[domain] over the N episodes; episodes: those N (light keys); showcase: the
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
    return Evaluation(METRICS[row.domain](run, config), run, shown)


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
    """A short fixed-width table of rows -> metrics (rates with their 95% interval and trial count)."""
    lines = []
    for name, m in rows.items():
        low, high = m["success_ci95"]
        parts = [f"{name:<28}", f"SR {m['success_rate']:6.1%} [{low:.1%}, {high:.1%}]"]
        if "insertion_rate" in m:
            parts += [
                f"Ins {m['insertion_rate']:6.1%}",
                f"steps {m['steps_mean']:6.1f}",
                f"dist {m['dist_cm_mean']:5.2f} cm",
                f"align {m['align_deg_mean']:5.1f} deg",
                f"contacts {m['contacts_mean']:5.2f}",
                f"H_end {m['entropy_final_mean']:6.2f}",
            ]
        else:
            parts += [
                f"T_exec {m['steps_mean']:6.1f}",
                f"dH/dL {m['dtheta_H_mean']:.1f}/{m['dtheta_L_mean']:.1f} deg",
                f"N_grasp {m['n_grasp_mean']:.2f}",
            ]
        lines.append("  ".join(parts) + f"  (n={m['episodes']})")
    return "\n".join(lines)


def checkpoint_filter(state: dict) -> dict:
    """{"particles", "belief_filter"} of the stalk filter the row's demonstrations were recorded with, from the
    manifest a checkpoint (or {"manifest": a dataset's}) holds: 1000 and the legacy settings where it does not say."""
    manifest = state.get("manifest", {})
    return {
        "particles": int(manifest.get("particles", 1000)),
        "belief_filter": str(manifest.get("belief_filter", LEGACY_FILTER)),
    }
