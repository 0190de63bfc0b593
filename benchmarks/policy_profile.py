"""Per-stage profile of one policy query and one training step, reference path vs fast path.

Default row network (benchmarks/policy_latency.py's), one thread. A query is DDIM-10 at batch 64:
condition encoder, the fast path's per-query preparation (`ConditionalUnet1D.prepare` and the
timesteps' step shares), the 10 denoiser calls, the 10 scheduler steps. A training step is
`DiffusionTrainer.train_step` at batch 256: batch gather, loss forward, backward, gradient clipping,
optimizer + lr schedule, EMA. Stage times are medians over `--reps` repetitions (in ms), then the
operators with the most self time (torch.profiler, over the same repetitions) for each path.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/policy_profile.py [--reps R] [--ops N]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import defaultdict

import torch
from policy_latency import ACTION_DIM, OBS_DIM, make_policy  # benchmarks/ (run as scripts)
from timing import cpu_model
from torch.profiler import ProfilerActivity, profile

from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.heap import keep_freed_memory
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.modules.noise_schedules import DDIMSchedule
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig


class Stages:
    """Accumulates wall time per named stage within one repetition."""

    def __init__(self):
        self.times, self.current = defaultdict(list), defaultdict(float)

    def run(self, name, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        self.current[name] += time.perf_counter() - t0
        return out

    def next_rep(self):
        for name, seconds in self.current.items():
            self.times[name].append(seconds)
        self.current = defaultdict(float)

    def medians_ms(self) -> dict[str, float]:
        return {name: statistics.median(v[1:]) * 1e3 for name, v in self.times.items()}  # rep 0: warm-up


def query_stages(policy, obs, stages: Stages) -> torch.Tensor:
    """DiffusionPolicy.sample_chunk's steps, each timed (same calls, same order)."""
    with torch.no_grad():
        net, dense, schedule = policy.noise_net, policy.dense_noise_net, policy.sample_schedule
        cond = stages.run("condition encoder", policy.condition_encoder, obs)
        x = torch.randn(cond.shape[0], policy.config.pred_horizon, policy.config.action_dim)
        timesteps = schedule.timesteps()
        if policy.fast:
            plan = stages.run("prepare (condition FiLM, dense convs)", dense.prepare, cond)
            films = stages.run("step embeddings (all timesteps)", dense.step_film, plan, torch.tensor(timesteps))
        for i, t in enumerate(timesteps):
            if policy.fast:
                eps = stages.run("denoiser x10", dense.denoise, plan, x, plan.films(films[i : i + 1]))
            else:
                eps = stages.run("denoiser x10", net, x, torch.full((1,), t), cond)
            x = stages.run("scheduler step x10", schedule.step, eps, t, x)
        return x


def train_stages(trainer: DiffusionTrainer, stages: Stages) -> None:
    """DiffusionTrainer.train_step's steps, each timed (same calls, same order)."""
    policy, config = trainer.policy, trainer.config
    pick = torch.randint(trainer.train_idx.numel(), (config.batch_size,), generator=trainer.generator)
    batch = stages.run("batch gather", trainer.dataset.__getitem__, trainer.train_idx[pick])
    loss = stages.run("loss forward", policy.loss, batch, trainer.generator)
    trainer.zero_grad()
    stages.run("backward", loss.backward)
    stages.run("grad clip", trainer.clip_gradients)
    stages.run("optimizer + lr", lambda: (trainer.optimizer.step(), trainer.lr_scheduler.step()))
    stages.run("EMA", trainer.ema.update, policy)


def top_ops(fn, reps: int, n: int) -> list[str]:
    fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(reps):
            fn()
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:n]
    total = sum(e.self_cpu_time_total for e in prof.key_averages())
    return [
        f"{e.key} {e.self_cpu_time_total / reps / 1e3:.1f} ms ({100 * e.self_cpu_time_total / total:.0f}%)"
        for e in events
    ]


def print_stages(title: str, medians: dict[str, dict[str, float]]) -> None:
    print(title)
    names = list(dict.fromkeys(name for path in medians.values() for name in path))
    print(f"  {'stage':40s} {'reference':>10s} {'fast':>10s}")
    for name in names:
        ref, fast = medians["reference"].get(name), medians["fast"].get(name)
        cells = [f"{v:10.2f}" if v is not None else f"{'-':>10s}" for v in (ref, fast)]
        print(f"  {name:40s} {cells[0]} {cells[1]}")
    totals = {path: sum(m.values()) for path, m in medians.items()}
    print(f"  {'total':40s} {totals['reference']:10.2f} {totals['fast']:10.2f}")


def main() -> None:
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--ops", type=int, default=6, help="top operators listed per path")
    args = parser.parse_args()
    print(f"machine: {cpu_model()}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    policy, data = make_policy({})
    policy.sample_schedule = DDIMSchedule(100, 10, clip_sample=True)
    obs = data[:64].select(*policy.in_keys)
    paths = {"reference": False, "fast": True}
    stages = {label: Stages() for label in paths}
    for _ in range(args.reps + 1):  # alternating paths, so a load change hits both alike
        for label, fast in paths.items():
            policy.fast = fast
            query_stages(policy, obs, stages[label])
            stages[label].next_rep()
    print_stages("one query (DDIM-10, batch 64), ms:", {label: s.medians_ms() for label, s in stages.items()})
    for label, fast in paths.items():
        policy.fast = fast
        print(f"  top ops, {label}: " + "; ".join(top_ops(lambda: policy.sample_chunk(obs), args.reps, args.ops)))

    config = DiffusionPolicyConfig(obs_dim=OBS_DIM, action_dim=ACTION_DIM)
    dataset = synthetic_row_dataset(episodes=64, steps_per_episode=64, obs_dim=OBS_DIM, action_dim=ACTION_DIM)
    with tempfile.TemporaryDirectory() as out:
        trainers = {
            label: DiffusionTrainer(dataset, config, TrainerConfig(), out, fast=f) for label, f in paths.items()
        }
        stages = {label: Stages() for label in paths}
        for _ in range(args.reps + 1):
            for label, trainer in trainers.items():
                train_stages(trainer, stages[label])
                stages[label].next_rep()
        print_stages(
            f"one training step (batch {TrainerConfig().batch_size}), ms:",
            {label: s.medians_ms() for label, s in stages.items()},
        )
        for label, trainer in trainers.items():
            print(f"  top ops, {label}: " + "; ".join(top_ops(trainer.train_step, args.reps, args.ops)))


if __name__ == "__main__":
    main()
