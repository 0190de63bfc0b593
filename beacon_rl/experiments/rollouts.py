"""Episode collection shared by `beacon collect` and evaluation: each env's first episode, unbiased.

A TorchRL `Collector` steps the batched env in chunks of `chunk` steps per env. Keeping the
first N episodes to finish would over-represent short episodes (the evaluation trap), so
every env contributes exactly its first episode, whatever its length, and the collector
stops as soon as the last of them ends: at most `chunk - 1` steps per env are run past it.

Rollouts run on ROLLOUT_THREADS intra-op threads, here and in every worker process: CPU BLAS
picks its summation order by thread count (the policy's small GEMMs differ in the last float
bits between 1 and 2 threads), so an episode would otherwise depend on the caller's thread
count and on whether it ran in a worker. Parallelism across envs comes from worker processes,
which also keep freed memory as their parent does (heap.py).
"""

from __future__ import annotations

import contextlib
import functools
import pickle
from collections.abc import Callable, Iterator, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase

from beacon_rl.heap import applied_megabytes, keep_freed_memory
from beacon_rl.tasks import OUTCOME_KEYS

ROLLOUT_THREADS = 1


@contextlib.contextmanager
def rollout_threads() -> Iterator[None]:
    """torch's intra-op thread count at ROLLOUT_THREADS inside, the caller's restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(ROLLOUT_THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _worker_env(heap_megabytes: int, make_env: Callable[[], EnvBase]) -> EnvBase:
    """A worker process's env, built after applying its parent's heap setting (heap.applied_megabytes)."""
    keep_freed_memory(heap_megabytes)
    return make_env()


@rollout_threads()
def first_episodes(
    env: EnvBase | Sequence[Callable[[], EnvBase]],
    policy,
    chunk: int = 16,
    keys: Sequence | None = None,
    next_keys: Sequence = OUTCOME_KEYS,
    progress=None,
    envs_per_worker: int | None = None,
) -> list[TensorDictBase]:
    """Each env's first episode as a [T_i] TensorDict, in env order.

    `env` is a batched env [B], run in this process by a `Collector`, or a list of W picklable
    factories each building a batched env of `envs_per_worker` envs, run in W processes by a
    `MultiSyncCollector`: their envs count as one batch of W * envs_per_worker, in factory order.
    A step holds the `keys` at t (all of them when None; "action" is always kept) and
    ("next", k) for k in `next_keys` (reward, done and the metrics at t + 1 by default),
    so large t + 1 observations (particle clouds) are not stored twice; the episodes are on the CPU
    whatever the env's device. `progress` (a
    tqdm bar, optional) is advanced by one per finished episode. The collectors append the
    env transforms the policy declares (its state's primer, experts/policy_state.py) when
    the env lacks them. Runs on ROLLOUT_THREADS threads (see the module docstring).
    """
    if chunk < 1:
        raise ValueError(f"chunk (steps per env per collector batch) must be >= 1, got {chunk}")
    if isinstance(env, EnvBase):
        if len(env.batch_size) != 1:
            raise ValueError(f"first_episodes needs an env with batch_size [B], got {list(env.batch_size)}")
        num_envs = env.batch_size[0]
        collector = Collector(
            env, policy, frames_per_batch=num_envs * chunk, total_frames=-1, auto_register_policy_transforms=True
        )
    else:
        if envs_per_worker is None or envs_per_worker < 1:
            raise ValueError(f"env factories need envs_per_worker >= 1, got {envs_per_worker}")
        num_envs = len(env) * envs_per_worker
        # each worker unpickles its own copy of the policy: sent as an object, a torch.Generator in it travels
        # as a temporary shared-memory tensor, freed before a spawned worker maps it ("unable to resize file")
        collector = MultiSyncCollector(
            [functools.partial(_worker_env, applied_megabytes(), make_env) for make_env in env],
            policy_factory=functools.partial(pickle.loads, pickle.dumps(policy)),
            frames_per_batch=num_envs * chunk,
            total_frames=-1,
            cat_results="stack",
            auto_register_policy_transforms=True,
            num_sub_threads=ROLLOUT_THREADS,
        )
    pieces, ends, elapsed = [], torch.full((num_envs,), -1, dtype=torch.long, device="cpu"), 0
    try:
        for batch in collector:  # [B, chunk], or [W, B / W, chunk] from the workers
            batch = batch.reshape(num_envs, chunk)
            done = batch.get(("next", "done")).reshape(num_envs, chunk).cpu()
            step = batch.exclude("next", "collector") if keys is None else batch.select(*keys, "action")
            step.set("next", batch.get("next").select(*next_keys))
            pieces.append(step.cpu())
            newly = (ends < 0) & done.any(1)
            ends = torch.where(newly, elapsed + done.long().argmax(1), ends)
            elapsed += chunk
            if progress is not None and newly.any():
                progress.update(int(newly.sum()))
            if bool((ends >= 0).all()):
                break
    finally:
        collector.shutdown()
    steps = torch.cat(pieces, 1)
    return [steps[b, : int(ends[b]) + 1].clone() for b in range(num_envs)]
