"""The filter, the policy and training on the GPU against the CPU, in one run (issue targets on one H100/H200).

- filter update (belief_update.py's scene: every env touching its stalk, manifold step, resampling) at
  B = 64 / 1024 / 4096 envs x N = 1000 particles: the CPU's default path (the fused C++ kernels) against
  the torch path on the GPU; target: 4096 x 1000 in <= 2 ms (real time at 500 Hz);
- DDIM-10 query of the default network (policy_latency.py's) at batch 64 / 1024;
- DiffusionTrainer.train_step steps/s at batch 256 / 1024; target: >= 10x the CPU's at batch 256;
- with --reproduce OUT: `beacon reproduce --domain D --quick --device cuda` per domain into OUT/D, its wall
  time printed; its results.json's success rates are to fall in the 95% intervals of the CPU run's
  (docs/results/quick/D).
Each line gives both absolute figures with the devices named, then `gpu_speedup: <name> <ratio>x` (CPU time
over GPU time, both measured here). The filter's random numbers are drawn on the CPU on both devices
(FilterDraws), so the GPU figure includes moving them. On a machine where torch sees no GPU it prints one
line saying so and exits 0.

    OMP_NUM_THREADS=<cores> .venv/bin/python benchmarks/gpu.py [--reps R] [--reproduce OUT]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from belief_update import filter_draws, make_scene  # benchmarks/ (run as scripts)
from policy_latency import ACTION_DIM, OBS_DIM, make_policy
from timing import cpu_model, median_seconds

from beacon_rl.cli import main as beacon
from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.heap import keep_freed_memory
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.modules.noise_schedules import DDIMSchedule
from beacon_rl.seeding import env_generators
from beacon_rl.tasks import task_names
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig
from beacon_rl.transforms import ParticleFilter
from beacon_rl.transforms.particle_belief import FilterDraws

CUDA = torch.device("cuda")


def timed(fn, reps: int, device: torch.device) -> float:
    """median_seconds of fn, waiting for the GPU's queue at the end of each call on cuda."""
    if device.type != "cuda":
        return median_seconds(fn, reps)
    return median_seconds(lambda: (fn(), torch.cuda.synchronize()), reps)


def report(name: str, cpu: float, gpu: float, unit: str = "ms") -> None:
    scale = 1e3 if unit == "ms" else 1.0
    speedup = cpu / gpu if unit == "ms" else gpu / cpu  # steps/s: higher is better
    print(f"{name}: cpu {cpu * scale:.2f} {unit}, {torch.cuda.get_device_name()} {gpu * scale:.2f} {unit}")
    print(f"gpu_speedup: {name} {speedup:.1f}x")


def filter_update(batch: int, n: int, reps: int) -> None:
    *scene, geometry = make_scene(batch, n)
    pf = ParticleFilter(n, resample_below=1.0, gripper=geometry)
    cpu = timed(lambda: pf.update(*scene, filter_draws(batch, 1)), reps, torch.device("cpu"))
    on_gpu = [t.to(CUDA) for t in scene]
    draws = FilterDraws(env_generators(1, batch), torch.float32, CUDA)
    gpu = timed(lambda: pf.update(*on_gpu, draws), reps, CUDA)
    report(f"filter_b{batch}_n{n}", cpu, gpu)


def ddim_query(batch: int, reps: int) -> None:
    policy, data = make_policy({})
    policy.sample_schedule = DDIMSchedule(100, 10, clip_sample=True)
    obs = data[:batch].select(*policy.in_keys)
    cpu = timed(lambda: policy.sample_chunk(obs, torch.Generator().manual_seed(0)), reps, torch.device("cpu"))
    policy, obs = policy.to(CUDA), obs.to(CUDA)
    gpu = timed(lambda: policy.sample_chunk(obs, torch.Generator().manual_seed(0)), reps, CUDA)
    report(f"ddim10_b{batch}", cpu, gpu)


def training(batch: int, reps: int) -> None:
    config = DiffusionPolicyConfig(obs_dim=OBS_DIM, action_dim=ACTION_DIM)
    rates = []
    with tempfile.TemporaryDirectory() as out:
        for device in (torch.device("cpu"), CUDA):
            dataset = synthetic_row_dataset(episodes=64, steps_per_episode=64, obs_dim=OBS_DIM, action_dim=ACTION_DIM)
            trainer = DiffusionTrainer(dataset, config, TrainerConfig(batch_size=batch), out, device=device)
            rates.append(1 / timed(trainer.train_step, reps, device))
    report(f"train_steps_per_s_b{batch}", *rates, unit="steps/s")


def quick_reproduction(domain: str, out: Path) -> None:
    start = time.perf_counter()
    rc = beacon(
        ["reproduce", "--domain", domain, "--quick", "--device", "cuda", "--out", str(out / domain), "--no-progress"]
    )
    print(f"reproduce_quick_{domain}: {torch.cuda.get_device_name()} {time.perf_counter() - start:.0f} s, exit {rc}")


def main(argv=None) -> None:
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--reproduce", type=Path, metavar="OUT", help="also the quick reproduction of each domain")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print("gpu: torch sees no CUDA GPU on this machine; nothing to time")
        return
    print(f"cpu: {cpu_model()}, {torch.get_num_threads()} threads; gpu: {torch.cuda.get_device_name()}")
    for batch in (64, 1024, 4096):
        filter_update(batch, 1000, args.reps)
    for batch in (64, 1024):
        ddim_query(batch, args.reps)
    for batch in (256, 1024):
        training(batch, args.reps)
    if args.reproduce:
        for domain in task_names():
            quick_reproduction(domain, args.reproduce)


if __name__ == "__main__":
    main()
