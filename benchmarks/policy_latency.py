"""Policy query latency (DDPM-100 vs DDIM-10, batch 1 and 64) and training throughput, in one run.

Prints the machine, per-row medians and parameter counts (the default, fast path:
`DiffusionPolicy.fast`), `encoder_ratio: <ratio>x` (DDIM-10 at batch 64 of the particle-set encoder
row, N = 1000 particles and its default K, over the Gaussian-summary default network; the encoder
runs once per query, not per denoising step), then for the default row the reference path
(`fast = False`: the plain module forward at every step; the per-module, per-parameter trainer) on
the same weights, and last `query_speedup: <ratio>x` (reference over fast, DDIM-10 at batch 64),
`train_speedup: <ratio>x` (`DiffusionTrainer.train_step` steps/s at batch 256, fast over reference,
both trainers stepping in lockstep on the same batches and noise; their losses are compared) and
`ddim_speedup: <ratio>x` (DDPM-100 over DDIM-10 at batch 64, default network, fast path), the
baselines being measured in the same run.
Targets: DDIM-10 at batch 64 under 100 ms with the default network; DDIM-10 >= 8x faster than DDPM-100;
query_speedup >= 2x; train_speedup >= 1.5x.
Rows are network variants: add one to `ROWS` (e.g. the particle-set encoder's condition) to time it
against the same baseline.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/policy_latency.py [--threads N] [--reps R]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import torch
from tensordict import TensorDict
from timing import cpu_model, median_seconds  # benchmarks/timing.py (run as scripts)

from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.heap import keep_freed_memory
from beacon_rl.modules.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from beacon_rl.modules.noise_schedules import DDIMSchedule
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig

OBS_DIM, ACTION_DIM = 32, 4  # the paper's Gaussian-belief observation and action
NUM_PARTICLES = 1000  # the paper's particle count, read by the particle-set encoder rows
ENCODER_ROW = "particle-set encoder (default K)"

# name -> policy config overrides; "default" is the shipped network (Gaussian-summary condition)
ROWS: dict[str, dict] = {
    "default": {},
    "wide (64,128,256)": {"down_dims": (64, 128, 256)},
    ENCODER_ROW: {"obs_dim": 5, "condition": "particle_set"},
    "particle-set encoder (all 1000)": {
        "obs_dim": 5,
        "condition": "particle_set",
        "condition_kwargs": {"num_particles": None},
    },
}


def make_policy(overrides: dict) -> tuple[DiffusionPolicy, TensorDict]:
    torch.manual_seed(0)
    policy = DiffusionPolicy(DiffusionPolicyConfig(**{"obs_dim": OBS_DIM, "action_dim": ACTION_DIM, **overrides}))
    m = 512 if policy.config.condition == "particle_set" else 4096  # 512 clouds of 1000 particles: 28 MB
    data = TensorDict(
        observation=torch.randn(m, 2, policy.config.obs_dim),
        action=torch.rand(m, 4, ACTION_DIM) * 2 - 1,
        batch_size=[m],
    )
    if policy.config.condition == "particle_set":
        weights = torch.rand(m, 2, NUM_PARTICLES)
        data["particles", "states"] = torch.randn(m, 2, NUM_PARTICLES, 6)
        data["particles", "weights"] = weights / weights.sum(-1, keepdim=True)
    policy.fit_normalizers(data)
    return policy.eval(), data


def time_row(name: str, overrides: dict, reps: int, train_reps: int) -> dict[str, float]:
    policy, data = make_policy(overrides)
    schedules = {"DDPM-100": policy.train_schedule, "DDIM-10": DDIMSchedule(100, 10, clip_sample=True)}
    result = {}
    for label, schedule in schedules.items():
        policy.sample_schedule = schedule
        for batch in (1, 64):
            obs = data[:batch].select(*policy.in_keys)
            g = torch.Generator().manual_seed(0)
            result[f"{label} b{batch}"] = median_seconds(lambda obs=obs, g=g: policy.sample_chunk(obs, g), reps)
    batch_size = TrainerConfig().batch_size
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, fused=True)  # as DiffusionTrainer (fast) builds it
    g = torch.Generator().manual_seed(0)

    def train_step():
        batch = data[torch.randint(len(data), (batch_size,), generator=g)]
        loss = policy.loss(batch, g)
        opt.zero_grad()
        loss.backward()
        opt.step()

    result["train_steps_per_s"] = 1 / median_seconds(train_step, train_reps)
    result["parameters"] = policy.num_parameters()
    print(
        f"{name}: {result['parameters']:,} parameters, down_dims {policy.config.down_dims}, "
        f"condition {policy.config.condition} ({policy.condition_encoder.out_dim}D)"
    )
    for label in schedules:
        print(
            f"  {label:9s} batch 1: {result[f'{label} b1'] * 1e3:8.1f} ms   batch 64: {result[f'{label} b64'] * 1e3:8.1f} ms"
        )
    print(f"  training: {result['train_steps_per_s']:.1f} steps/s at batch {batch_size}")
    return result


def time_reference(reps: int, train_reps: int) -> dict[str, float]:
    """The default row's reference path against its fast path on the same weights: DDIM-10 queries at
    batch 64 (alternating, same noise, actions compared), and the two trainers' steps in lockstep."""
    policy, data = make_policy({})
    policy.sample_schedule = DDIMSchedule(100, 10, clip_sample=True)
    obs = data[:64].select(*policy.in_keys)
    result, chunks, times = {}, {}, {False: [], True: []}
    for rep in range(reps + 1):  # alternating, so a load change hits both paths alike; rep 0 is a warm-up
        for fast in (False, True):
            policy.fast = fast
            t0 = time.perf_counter()
            chunk = policy.sample_chunk(obs, torch.Generator().manual_seed(rep))
            times[fast].append(time.perf_counter() - t0)
            chunks[fast] = chunk
    for fast in (False, True):
        result[f"query fast={fast}"] = statistics.median(times[fast][1:])
    result["action_diff"] = float((chunks[True] - chunks[False]).abs().max())
    config = DiffusionPolicyConfig(obs_dim=OBS_DIM, action_dim=ACTION_DIM)
    dataset = synthetic_row_dataset(episodes=64, steps_per_episode=64, obs_dim=OBS_DIM, action_dim=ACTION_DIM)
    with tempfile.TemporaryDirectory() as out:
        trainers = {fast: DiffusionTrainer(dataset, config, TrainerConfig(), out, fast=fast) for fast in (False, True)}
        times, losses = {False: [], True: []}, {False: [], True: []}
        for _ in range(train_reps + 1):  # the first step of each is a warm-up
            for fast, trainer in trainers.items():
                t0 = time.perf_counter()
                losses[fast].append(trainer.train_step())
                times[fast].append(time.perf_counter() - t0)
    for fast in (False, True):
        result[f"train fast={fast}"] = 1 / statistics.median(times[fast][1:])
    result["loss_rel_diff"] = max(abs(a - b) / abs(b) for a, b in zip(losses[True], losses[False]))
    print("default, reference path (fast = False) vs fast path, same weights:")
    print(
        f"  DDIM-10 batch 64: reference {result['query fast=False'] * 1e3:.1f} ms, "
        f"fast {result['query fast=True'] * 1e3:.1f} ms; max |action difference| {result['action_diff']:.2e}"
    )
    print(
        f"  trainer steps/s at batch {TrainerConfig().batch_size}: reference {result['train fast=False']:.1f}, "
        f"fast {result['train fast=True']:.1f}; max relative loss difference over {train_reps + 1} lockstep steps "
        f"{result['loss_rel_diff']:.1e}"
    )
    return result


def main() -> None:
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--reps", type=int, default=5, help="timed repetitions per query (median)")
    parser.add_argument("--train-reps", type=int, default=10)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    results = {name: time_row(name, overrides, args.reps, args.train_reps) for name, overrides in ROWS.items()}
    default = results["default"]
    ok_latency = default["DDIM-10 b64"] < 0.100
    speedup = default["DDPM-100 b64"] / default["DDIM-10 b64"]
    print(
        f"target DDIM-10 batch 64 < 100 ms (default): {'met' if ok_latency else 'MISSED'}; "
        f"target speedup >= 8x: {'met' if speedup >= 8 else 'MISSED'}"
    )
    print(f"encoder_ratio: {results[ENCODER_ROW]['DDIM-10 b64'] / default['DDIM-10 b64']:.2f}x")
    reference = time_reference(args.reps, args.train_reps)
    print(f"query_speedup: {reference['query fast=False'] / reference['query fast=True']:.2f}x")
    print(f"train_speedup: {reference['train fast=True'] / reference['train fast=False']:.2f}x")
    print(f"ddim_speedup: {speedup:.1f}x")


if __name__ == "__main__":
    main()
