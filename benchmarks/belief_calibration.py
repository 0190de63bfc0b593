"""Does the stalk belief know what it knows? NEES coverage, the history test and the demonstrator, per filter.

For each filter setting (tasks/stalk.py BELIEF_FILTERS: "paper", the filter before docs/belief.md, and
"calibrated", the default, in the same run) and particle count N:
- the belief demonstrator's episodes at k = 1, seeded as `beacon collect --seed S --envs 50` seeds them
  (batch i of 50 envs: the env, filter and demonstrator streams of (S, i));
- random pushes: envs whose gripper drifts forward with random lateral moves and turns and never deploys,
  so it rests on and slides along the stalk for many steps (StalkAlignConfig.max_steps raised to --push-steps).
Per row: the NEES of the truth on every env-step from the episode's first contact on (tasks/calibration.py),
the fractions above the chi-square(5) 95% and 99% bounds (5% and 1% when calibrated), the share of episodes
whose final belief mean beats the truth on its own readings (truth_beaten), and the demonstrator's success.
The last lines are the calibrated filter's figures at N = 1000 (and its ratios to the paper filter's).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/belief_calibration.py [--quick] [--episodes 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from timing import cpu_model  # benchmarks/timing.py (run as scripts)

from beacon_rl.seeding import derive_seed
from beacon_rl.tasks import env_config, make_demonstrator, make_recording_env
from beacon_rl.tasks.calibration import belief_mean_state, nees, over_bounds, truth_beaten
from beacon_rl.tasks.stalk import BELIEF_FILTERS
from beacon_rl.transforms import ParticleBelief

STATES, WEIGHTS = ("particles", "states"), ("particles", "weights")
EVIDENCE = ("belief_info", "evidence_gripper")


class RandomPushes:
    """Forward drift U(-0.25, 1) x max step, lateral U(-1, 1) x max step, turn U(-1, 1) x max turn, no deploy."""

    def __init__(self, config, seed: int):
        self.scale = torch.tensor([config.max_translation, config.max_translation, config.max_rotation])
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, td):
        b = td.batch_size[0]
        u = torch.rand(b, 3, generator=self.generator)
        motion = torch.stack((u[:, 0] * 1.25 - 0.25, u[:, 1] * 2 - 1, u[:, 2] * 2 - 1), -1) * self.scale
        return td.set("action", torch.cat((motion, torch.zeros(b, 1)), -1))


def run_batch(env, policy, max_steps: int) -> dict:
    """Each env's first episode: post-contact NEES values, truth_beaten [B] and success [B]."""
    b = env.batch_size[0]
    filter_ = next(t for t in env.transform if isinstance(t, ParticleBelief)).filter
    td = env.reset()
    truth = td.get(("truth", "state"))
    finished = torch.zeros(b, dtype=torch.bool)
    touched = torch.zeros(b, dtype=torch.bool)
    success = torch.zeros(b, dtype=torch.bool)
    final_mean = torch.zeros(b, 6)
    values, grippers, contacts, taken = [], [], [], []
    for _ in range(max_steps):
        td, next_td = env.step_and_maybe_reset(policy(td))
        nxt = td.get("next")
        active = ~finished
        touched |= nxt.get("contacts").reshape(-1) > 0
        counted = active & touched
        if counted.any():
            rows = counted.nonzero().squeeze(-1)
            values.append(nees(nxt.get(STATES)[rows], nxt.get(WEIGHTS)[rows], nxt.get(("truth", "state"))[rows]))
        gripper = nxt.get("gripper")
        grippers.append(gripper)
        contacts.append(nxt.get("contact").reshape(-1))
        taken.append(active & (nxt.get(EVIDENCE) == gripper).all(-1))
        done = nxt.get("done").reshape(-1) & active
        if done.any():
            mean = belief_mean_state(nxt.get(STATES), nxt.get(WEIGHTS))
            final_mean = torch.where(done[:, None], mean, final_mean)
            success |= done & nxt.get(("metrics", "success")).reshape(-1)
        finished |= done
        if finished.all():
            break
        td = next_td
    final_mean = torch.where(finished[:, None], final_mean, belief_mean_state(nxt.get(STATES), nxt.get(WEIGHTS)))
    beaten = truth_beaten(filter_, torch.stack(grippers), torch.stack(contacts), torch.stack(taken), truth, final_mean)
    return {"nees": torch.cat(values) if values else torch.zeros(0), "beaten": beaten, "success": success}


def measure(source: str, belief_filter: str, particles: int, episodes: int, seed: int, push_steps: int) -> dict:
    """One row: pooled over batches of at most 50 envs."""
    runs = []
    for batch in range(-(-episodes // 50)):
        size = min(50, episodes - 50 * batch)
        config = env_config("stalk", 1.0)
        if source == "pushes":
            config = dataclasses.replace(config, max_steps=push_steps)
        env = make_recording_env(
            "stalk", size, config, derive_seed(seed, batch, 0), derive_seed(seed, batch, 1), particles, belief_filter
        )
        if source == "demonstrator":
            policy = make_demonstrator("stalk", "belief", config, derive_seed(seed, batch, 2))
            env.append_transform(policy.make_tensordict_primer())  # the phase machine's state in the tensordict
        else:
            policy = RandomPushes(config, derive_seed(seed, batch, 2))
        with torch.no_grad():
            runs.append(run_batch(env, policy, config.max_steps))
        env.close()
    values = torch.cat([r["nees"] for r in runs])
    above_95, above_99 = over_bounds(values)
    return {
        "steps": values.numel(),
        "above_95": above_95,
        "above_99": above_99,
        "truth_beaten": float(torch.cat([r["beaten"] for r in runs]).double().mean()),
        "success": float(torch.cat([r["success"] for r in runs]).double().mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="50 episodes at N = 1000 and 50 x 400 push steps only")
    parser.add_argument("--episodes", type=int, default=200, help="demonstrator episodes at N = 1000")
    parser.add_argument("--other-episodes", type=int, default=100, help="demonstrator episodes at the other N")
    parser.add_argument("--particles", default="200,1000,5000", help="N of the demonstrator rows")
    parser.add_argument("--push-envs", type=int, default=64)
    parser.add_argument("--push-steps", type=int, default=800)
    parser.add_argument("--filters", default=",".join(reversed(BELIEF_FILTERS)), help="settings to compare")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.quick:
        args.episodes, args.particles, args.push_envs, args.push_steps = 50, "1000", 50, 400
    counts = [int(n) for n in args.particles.split(",")]
    print(f"machine: {cpu_model()}, torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    print(
        f"{'trajectories':13s} {'filter':10s} {'N':>5s} {'steps':>7s} {'>95%':>7s} {'>99%':>7s} {'beaten':>7s} {'success':>7s} {'s':>5s}"
    )
    results = {}
    for belief_filter in args.filters.split(","):
        rows = [("demonstrator", n, args.episodes if n == 1000 else args.other_episodes) for n in counts]
        rows.append(("pushes", 1000, args.push_envs))
        for source, n, episodes in rows:
            start = time.perf_counter()
            m = measure(source, belief_filter, n, episodes, args.seed, args.push_steps)
            results[source, belief_filter, n] = m
            success = f"{m['success']:7.1%}" if source == "demonstrator" else f"{'-':>7s}"
            print(
                f"{source:13s} {belief_filter:10s} {n:5d} {m['steps']:7d} {m['above_95']:7.1%} {m['above_99']:7.1%} "
                f"{m['truth_beaten']:7.1%} {success} {time.perf_counter() - start:5.0f}",
                flush=True,
            )
    final = results.get(("demonstrator", "calibrated", 1000))
    if final is not None:
        print(f"calibration_over_95: {final['above_95']:.4f}")
        print(f"calibration_over_99: {final['above_99']:.4f}")
        print(f"truth_beaten: {final['truth_beaten']:.4f}")
        print(f"demonstrator_success: {final['success']:.4f}")
        print(f"random_pushes_over_99: {results['pushes', 'calibrated', 1000]['above_99']:.4f}")
        before = results.get(("demonstrator", "paper", 1000))
        if before is not None and final["above_99"] > 0:
            print(f"over_99_ratio_paper_to_calibrated: {before['above_99'] / final['above_99']:.1f}x")


if __name__ == "__main__":
    main()
