"""The belief demonstrator's commit rule: success and failure classes of each candidate on the test episodes.

Each candidate is BeliefStalkExpert with other commit settings, run on the first N test episodes of
`--seed` (those `beacon eval` and `beacon reproduce` test on: the same env, filter and noise seeds),
N = 1000 particles, at k in [0, 1] and k = 1. The step budget (`commit_after`) is a count no policy
reads; the candidates without one commit on the belief alone (docs/results.md, "Demonstrators").

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/commit_rules.py [--episodes 100] [--seed 0] [--candidates belief,phi8]
"""

from __future__ import annotations

import argparse
import functools
import time

from beacon_rl.experiments.evaluate import eval_next_keys, run_first_episodes
from beacon_rl.experts.stalk_belief import UNTIMED_COMMIT, BeliefStalkExpert
from beacon_rl.heap import keep_freed_memory
from beacon_rl.tasks import env_config, get_task, make_recording_env, parse_k
from beacon_rl.tasks.task import ENTROPY
from beacon_rl.transforms.noise_keys import NoiseKeys

CANDIDATES = {
    "belief": {},  # thresholds 0.4 cm / 1 cm / 4 deg, or 300 steps
    "thresholds": {"commit_after": None},
    "phi6": {"commit_after": None, "max_std_phi_deg": 6.0},
    "phi8": UNTIMED_COMMIT,  # belief_untimed
    "phi10": {"commit_after": None, "max_std_phi_deg": 10.0},
    "along0.5_phi6": {"commit_after": None, "max_std_along": 0.5, "max_std_phi_deg": 6.0},
    "along0.5_phi8": {"commit_after": None, "max_std_along": 0.5, "max_std_phi_deg": 8.0},
}
TEST_KS = ("0:1", "1.0")
RECORDED_K = "0:1"  # the demonstrator is built for the config of the BEACON set it records


def make_env(config, env_seeds, filter_seeds, noise_seeds):
    """The recording stack on the test episodes' seeds, with their noise keys (the expert's draws per episode)."""
    env = make_recording_env("stalk", len(env_seeds), config, env_seeds, filter_seed=filter_seeds, particles=1000)
    return env.append_transform(NoiseKeys(noise_seeds))


def main() -> None:
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--envs", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--candidates", default=",".join(CANDIDATES))
    args = parser.parse_args()
    recorded_as = env_config("stalk", parse_k(RECORDED_K, "stalk"))
    print(
        f"{'candidate':14s} {'k':4s} {'success':>8s} {'never':>6s} {'wrong':>6s} {'motor':>6s} {'steps':>6s} {'s':>4s}"
    )
    for name in args.candidates.split(","):
        for k in TEST_KS:
            config = env_config("stalk", parse_k(k, "stalk"))
            start = time.perf_counter()
            run = run_first_episodes(
                functools.partial(make_env, config),
                functools.partial(BeliefStalkExpert, recorded_as, **CANDIDATES[name]),
                args.episodes,
                args.envs,
                args.seed,
                keys=[ENTROPY],
                next_keys=eval_next_keys("stalk"),
                progress=False,
            )
            m = get_task("stalk").metrics(run, config)
            print(
                f"{name:14s} {k:4s} {m['success_rate']:8.0%} {m['never_deployed_rate']:6.0%} "
                f"{m['belief_wrong_rate']:6.0%} {m['motor_rate']:6.0%} {m['steps_mean']:6.1f} "
                f"{time.perf_counter() - start:4.0f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
