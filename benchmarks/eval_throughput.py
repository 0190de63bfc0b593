"""Whole-evaluation throughput: env + filter + policy env-steps/s of a shipped checkpoint's eval stack.

Builds the row's evaluation stack exactly as `beacon eval` does (experiments.evaluate's
`eval_env_factory` and `eval_policy`: the env, its belief filter, the observation windows and the
chunk executor) for B envs, and times S env steps of a rollout with the policy's reference path
(`policy.fast = False`) and its fast path, in the same run, on the same seeds. Each line splits the
wall time into the policy's share (its queries, timed by forward hooks) and the rest (env, filter,
transforms). `--episodes N` also times one row's N-episode evaluation (`evaluate_policy`) per path.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/eval_throughput.py [--domain stalk|door] [--envs 50] [--steps 40]
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from timing import cpu_model  # benchmarks/timing.py (run as scripts)

from beacon_rl.experiments.evaluate import checkpoint_particles, eval_env_factory, evaluate_policy
from beacon_rl.experiments.showcase import BEACON_ROW, pretrained_checkpoint
from beacon_rl.heap import keep_freed_memory
from beacon_rl.seeding import env_seeds
from beacon_rl.tasks import env_config, get_row
from beacon_rl.tasks.eval_stack import eval_policy
from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint


class QueryTimer:
    """Wall time spent inside a module's forward calls (forward pre-hook and hook)."""

    def __init__(self, module: torch.nn.Module):
        self.seconds, self.calls, self._start = 0.0, 0, 0.0
        module.register_forward_pre_hook(self._begin)
        module.register_forward_hook(self._end)

    def _begin(self, *_):
        self._start = time.perf_counter()

    def _end(self, *_):
        self.seconds += time.perf_counter() - self._start
        self.calls += 1


def time_rollout(domain: str, fast: bool, envs: int, steps: int, seed: int) -> dict[str, float]:
    path = pretrained_checkpoint(domain)
    row = get_row(BEACON_ROW[domain])
    policy = load_policy(path, row=row.name)
    policy.fast = fast
    timer = QueryTimer(policy)
    env = eval_env_factory(row, policy, env_config(domain), checkpoint_particles(read_checkpoint(path)))(
        *(env_seeds(seed + stream, envs) for stream in range(3))
    )
    with torch.no_grad():
        env.rollout(2, eval_policy(policy, row), break_when_any_done=False)  # warm-up (first query, allocations)
        timer.seconds, timer.calls = 0.0, 0
        t0 = time.perf_counter()
        env.rollout(steps, eval_policy(policy, row), break_when_any_done=False)
        wall = time.perf_counter() - t0
    env.close()
    return {"wall": wall, "policy": timer.seconds, "queries": timer.calls, "sampler": policy.config.sampler}


def time_evaluation(domain: str, fast: bool, episodes: int, envs: int, seed: int) -> float:
    path = pretrained_checkpoint(domain)
    row = get_row(BEACON_ROW[domain])
    policy = load_policy(path, row=row.name)
    policy.fast = fast
    t0 = time.perf_counter()
    evaluate_policy(row, policy, episodes, seed, num_envs=envs, particles=checkpoint_particles(read_checkpoint(path)))
    return time.perf_counter() - t0


def main() -> None:
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", choices=sorted(BEACON_ROW), default="stalk")
    parser.add_argument("--envs", type=int, default=50, help="batch size B of the eval env")
    parser.add_argument("--steps", type=int, default=40, help="timed env steps of the rollout")
    parser.add_argument("--episodes", type=int, default=0, help="also time an N-episode evaluation per path")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    rates = {}
    for label, fast in (("reference", False), ("fast", True)):
        r = time_rollout(args.domain, fast, args.envs, args.steps, args.seed)
        rates[label] = args.envs * args.steps / r["wall"]
        print(
            f"{args.domain} {BEACON_ROW[args.domain]} ({r['sampler']}), B = {args.envs}, {args.steps} steps, {label:9s}: "
            f"{rates[label]:7.1f} env-steps/s; policy {r['policy']:.2f} s over {r['queries']} queries, "
            f"env + filter + transforms {r['wall'] - r['policy']:.2f} s"
        )
    if args.episodes:
        walls = {
            label: time_evaluation(args.domain, fast, args.episodes, args.envs, args.seed)
            for label, fast in (("reference", False), ("fast", True))
        }
        for label, wall in walls.items():
            print(f"{args.episodes}-episode evaluation, {label:9s}: {wall:.1f} s")
    print(f"eval_speedup: {rates['fast'] / rates['reference']:.2f}x")


if __name__ == "__main__":
    main()
