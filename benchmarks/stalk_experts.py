"""Success, episode length and contact count of the scripted stalk demonstrators (README "Stalk demonstrators").

One batched env of B envs runs until every env has finished its first episode; each env's
first episode is counted once (no bias towards short episodes). Settings: k = 0.1, k = 1,
k in [0, 1]; experts: privileged on the truth, privileged on the initial estimate (the prior's
calibration check), the belief-reading expert on the particle filter (a phase machine), and
the Markovian belief-reading expert (`markov`).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/stalk_experts.py [--envs 200] [--particles 1000] [--seed 0] [--experts truth,estimate,belief,markov]
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv

from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv
from beacon_rl.experts.stalk_belief import BeliefStalkExpert
from beacon_rl.experts.stalk_belief_markov import MarkovianBeliefStalkExpert
from beacon_rl.experts.stalk_privileged import PrivilegedStalkExpert
from beacon_rl.heap import keep_freed_memory
from beacon_rl.transforms.gaussian_summary import GaussianSummary
from beacon_rl.transforms.particle_belief import ParticleBelief

SETTINGS = {"k=0.1": 0.1, "k=1": 1.0, "k=0..1": (0.0, 1.0)}


def make_env(k, num_envs: int, particles: int, seed: int) -> TransformedEnv:
    """The demonstration stack: stalk env, InitTracker, particle filter, Gaussian summary."""
    env = StalkAlignEnv(StalkAlignConfig(k=k), num_envs=num_envs, seed=seed)
    return TransformedEnv(env, Compose(InitTracker(), ParticleBelief(particles, seed=seed), GaussianSummary()))


def first_episodes(env: TransformedEnv, expert, max_steps: int) -> dict[str, torch.Tensor]:
    """Per-env metrics [B] of each env's first episode: success, steps, contacts, dist_cm, align_deg."""
    B = env.batch_size[0]
    td = env.reset()
    finished = torch.zeros(B, dtype=torch.bool)
    out = {key: torch.zeros(B) for key in ("success", "steps", "contacts", "dist_cm", "align_deg", "inserted")}
    for t in range(1, max_steps + 1):
        td = expert(td)
        td, next_td = env.step_and_maybe_reset(td)
        nxt = td.get("next")
        done = nxt.get("done").reshape(-1) & ~finished
        for key in ("success", "dist_cm", "align_deg", "inserted"):
            out[key] = torch.where(done, nxt.get(("metrics", key)).reshape(-1).float(), out[key])
        out["contacts"] = torch.where(done, nxt.get("contacts").reshape(-1).float(), out["contacts"])
        out["steps"] = torch.where(done, float(t), out["steps"])
        finished |= done
        if finished.all():
            break
        td = next_td
    return out


def main() -> None:
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, default=200)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--experts", default="truth,estimate,belief,markov")
    parser.add_argument("--settings", default=",".join(SETTINGS))
    args = parser.parse_args()
    print(
        f"{'expert':10s} {'setting':9s} {'episodes':>8s} {'success':>8s} {'inserted':>8s} {'steps':>7s} "
        f"{'contacts':>8s} {'dist':>6s} {'align':>6s} {'time_s':>6s}"
    )
    for name in args.experts.split(","):
        for setting in args.settings.split(","):
            k = SETTINGS[setting]
            config = StalkAlignConfig(k=k)
            env = make_env(k, args.envs, args.particles, args.seed)
            if name == "belief":
                expert = BeliefStalkExpert(config, seed=args.seed)
            elif name == "markov":
                expert = MarkovianBeliefStalkExpert(config)
            else:
                expert = PrivilegedStalkExpert(config, name)
            start = time.perf_counter()
            m = first_episodes(env, expert, config.max_steps)
            print(
                f"{name:10s} {setting:9s} {args.envs:8d} {m['success'].mean():8.1%} {m['inserted'].mean():8.1%} "
                f"{m['steps'].mean():7.1f} {m['contacts'].mean():8.2f} {m['dist_cm'].mean():6.2f} "
                f"{m['align_deg'].mean():6.1f} {time.perf_counter() - start:6.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
