"""`beacon collect`: record scripted demonstrations of one domain into a dataset folder."""

from __future__ import annotations

import argparse

from beacon_rl.experiments.collect import collect
from beacon_rl.tasks import DOMAINS

HELP = "record scripted demonstrations (one domain, one demonstrator) into a dataset folder"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--domain", choices=DOMAINS, required=True)
    parser.add_argument(
        "--demonstrator", required=True, help="belief | belief_markov | privileged (stalk), belief (door)"
    )
    parser.add_argument("--episodes", type=int, required=True, help="N episodes to store")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--k", default=None, help='stalk estimate noise scale: "1.0" or a range "0:1" (default 1.0)')
    parser.add_argument("--out", required=True, help="dataset folder to write")
    parser.add_argument("--envs", type=int, default=50, help="batch size B of the env")
    parser.add_argument("--keep-failed", action="store_true", help="also store failed episodes")
    parser.add_argument("--particles", type=int, default=1000, help="particles N of the stalk filter")
    parser.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="execute the demonstrator's motion + N(0, (SIGMA * max step)^2) and store its clean action as the label",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")


def run(args: argparse.Namespace) -> int:
    manifest = collect(
        args.domain,
        args.demonstrator,
        args.episodes,
        args.seed,
        args.out,
        k=args.k,
        envs=args.envs,
        keep_failed=args.keep_failed,
        particles=args.particles,
        overwrite=args.overwrite,
        action_noise=args.action_noise,
    )
    s = manifest["expert"]
    extra = "".join(
        f", {label} {s[key]:.2f}"
        for key, label in (("mean_n_grasp", "mean n_grasp"), ("mean_contacts", "mean contacts"))
        if key in s
    )
    print(
        f"{manifest['domain']}/{manifest['demonstrator']}: success {s['success_rate']:.1%} over "
        f"{manifest['episodes_run']} episodes, mean length {s['mean_steps']:.1f} steps{extra}; "
        f"stored {manifest['episodes']} episodes ({manifest['steps']} steps), discarded {manifest['discarded']} "
        f"-> {args.out}"
    )
    return 0
