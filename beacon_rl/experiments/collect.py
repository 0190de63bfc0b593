"""`beacon collect`: record scripted demonstrations of one domain into a dataset folder.

Episodes run in batches of B envs through the recording stack (tasks.make_recording_env); every
env contributes its first episode (rollouts.first_episodes), so kept episodes are not
biased towards short ones. Batch i seeds its env, its particle filter and its demonstrator
from (seed, i), so one seed reproduces the dataset byte for byte. Episodes are taken in
(batch, env) order; by default only successful ones are kept, until N are, and the failed
ones before the N-th success are counted as discarded (in the manifest). With
`--keep-failed` the first N episodes are kept whatever their outcome. With `--action-noise SIGMA`
the env executes the demonstrator's action plus seeded noise (experts/action_noise.py, seeding's
NOISE_STREAM of each batch) and "action" holds the demonstrator's clean action, "executed_action" what ran.
"""

from __future__ import annotations

import torch
from tqdm import tqdm

from beacon_rl.data.dataset_store import check_dataset_output, destination_state, write_dataset
from beacon_rl.experiments.rollouts import first_episodes
from beacon_rl.experts.action_noise import EXPERT_ACTION, ActionNoise, as_labelled
from beacon_rl.files import UserError
from beacon_rl.seeding import DEMO_FILTER_STREAM, DEMONSTRATOR_STREAM, ENV_SEED_STREAM, NOISE_STREAM, derive_seed
from beacon_rl.tasks import env_config, get_task, make_recording_env
from beacon_rl.tasks.stalk import DEFAULT_FILTER
from beacon_rl.tasks.stats import episode_outcomes

MAX_RUNS_PER_EPISODE = 10  # give up when the demonstrator needs more than this many runs per kept episode


def collect(
    domain: str,
    demonstrator: str,
    episodes: int,
    seed: int,
    out,
    k: str | None = None,
    envs: int = 50,
    keep_failed: bool = False,
    particles: int = 1000,
    overwrite: bool = False,
    progress: bool = True,
    action_noise: float | None = None,
    belief_filter: str = DEFAULT_FILTER,
    device=None,
) -> dict:
    """Record the episodes, write the dataset and return its manifest (with the run statistics).

    Every setting and `out` are checked before the first episode runs (UserError): `out` must be
    new, empty or (with `overwrite`) a dataset; `particles` and `belief_filter` (the settings' name) are the stalk
    filter's (a task takes the recording settings it names: the door none);
    `action_noise` None: the domain's default (Task.action_noise); `device`: the envs' (None: torch's default)."""
    task = get_task(domain)
    if episodes < 1 or envs < 1 or particles < 1:
        raise UserError(f"--episodes, --envs and --particles must be >= 1, got {episodes}, {envs}, {particles}")
    out = check_dataset_output(out, replace=overwrite)
    seen = destination_state(out)  # another collect that writes `out` before this one ends wins, this one refuses
    action_noise = task.action_noise if action_noise is None else action_noise
    if not action_noise >= 0:
        raise UserError(f"--action-noise must be >= 0, got {action_noise}")
    config = env_config(domain, task.k(k))
    task.make_demonstrator(demonstrator, config)  # an unknown name fails before any episode runs
    settings = task.recording_settings(particles=particles, belief_filter=belief_filter)

    kept, outcomes, lengths, discarded, batch = [], [], [], 0, 0
    bar = tqdm(total=episodes, desc=f"collect {domain}/{demonstrator}", unit="ep", disable=not progress)
    while len(kept) < episodes:
        if len(outcomes) >= MAX_RUNS_PER_EPISODE * episodes:
            bar.close()
            raise RuntimeError(
                f"demonstrator {demonstrator!r} succeeded in {len(kept)} of {len(outcomes)} episodes; "
                f"stopped before reaching {episodes} successful ones (try --keep-failed)"
            )
        size = min(envs, episodes - len(kept))
        env = make_recording_env(
            domain,
            size,
            config,
            derive_seed(seed, batch, ENV_SEED_STREAM),
            derive_seed(seed, batch, DEMO_FILTER_STREAM),
            particles,
            belief_filter,
            device,
        )
        policy = task.make_demonstrator(demonstrator, config, derive_seed(seed, batch, DEMONSTRATOR_STREAM))
        policy = policy.to(env.device)
        keys = task.record_keys()
        if action_noise > 0:
            bounds = env.action_spec.space
            policy = ActionNoise(policy, action_noise, bounds.low, bounds.high, derive_seed(seed, batch, NOISE_STREAM))
            keys = (*keys, EXPERT_ACTION)
        with torch.no_grad():
            run = first_episodes(env, policy, keys=keys, next_keys=task.record_next_keys(), progress=bar)
        env.close()
        if action_noise > 0:
            run = [as_labelled(episode) for episode in run]
        for episode in run:
            success = bool(episode.get(("next", "metrics", "success"))[-1])
            outcomes.append(episode_outcomes([episode])[0])
            lengths.append(episode.shape[0])
            if success or keep_failed:
                kept.append(episode)
            else:
                discarded += 1
            if len(kept) == episodes:
                break
        bar.total = bar.n + episodes - len(kept)
        bar.refresh()
        batch += 1
    bar.close()

    stats = run_statistics(torch.stack(outcomes), torch.tensor(lengths))
    info = {
        "domain": domain,
        "demonstrator": demonstrator,
        "source": "scripted",
        "seed": seed,
        "k": task.recorded_k(k),
        "envs": envs,
        "keep_failed": keep_failed,
        "action_noise": action_noise,
        "discarded": discarded,
        "episodes_run": len(outcomes),
        **settings,
        "expert": stats,
    }
    return write_dataset(out, kept, info, seen=seen)


def run_statistics(outcomes, lengths: torch.Tensor) -> dict:
    """Success rate, mean episode length, and mean grasps (door) or contacts (stalk) of the episodes run."""
    metrics = outcomes.get("metrics")
    stats = {
        "success_rate": float(metrics.get("success").float().mean()),
        "mean_steps": float(lengths.float().mean()),
    }
    if "n_grasp" in metrics.keys():
        stats["mean_n_grasp"] = float(metrics.get("n_grasp").float().mean())
    if "contacts" in outcomes.keys():
        stats["mean_contacts"] = float(outcomes.get("contacts").float().mean())
    return stats
