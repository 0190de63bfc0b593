"""`beacon collect`: record scripted demonstrations of one domain into a dataset folder."""

from __future__ import annotations

import argparse

from beacon_rl.cli.arg_types import add_device_argument, k_spec, non_negative_float, non_negative_int, positive_int
from beacon_rl.experiments.collect import collect
from beacon_rl.files import UserError
from beacon_rl.tasks import get_task, task_names
from beacon_rl.tasks.stalk import BELIEF_FILTERS, DEFAULT_FILTER

HELP = "record scripted demonstrations (one domain, one demonstrator) into a dataset folder"


def _demonstrators_help() -> str:
    """The registered demonstrators by domain, e.g. 'belief | privileged (stalk); belief | oracle (door)'."""
    return "; ".join(f"{' | '.join(sorted(get_task(d).demonstrators))} ({d})" for d in task_names())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--domain", choices=task_names(), required=True)
    parser.add_argument("--demonstrator", required=True, help=_demonstrators_help())
    parser.add_argument("--episodes", type=positive_int, required=True, help="N episodes to store")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument(
        "--k", type=k_spec, default=None, help='stalk estimate noise scale: "1.0" or a range "0:1" (default 1.0)'
    )
    parser.add_argument(
        "--out",
        required=True,
        help="dataset folder to write: new, empty, or (with --overwrite) a dataset; any other folder is refused",
    )
    parser.add_argument("--envs", type=positive_int, default=50, help="batch size B of the env")
    parser.add_argument("--keep-failed", action="store_true", help="also store failed episodes")
    parser.add_argument(
        "--particles", type=positive_int, default=None, help="particles N of the stalk filter (default 1000)"
    )
    parser.add_argument(
        "--belief-filter",
        choices=BELIEF_FILTERS,
        default=None,
        help=f"settings of the stalk filter (default {DEFAULT_FILTER}; 'paper': eq. 1 as written, docs/belief.md)",
    )
    parser.add_argument(
        "--action-noise",
        type=non_negative_float,
        default=None,
        metavar="SIGMA",
        help="execute the demonstrator's motion + N(0, (SIGMA * max step)^2) and store its clean action as the label "
        f"(default: {', '.join(f'{d} {get_task(d).action_noise:g}' for d in task_names())})",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace the dataset in --out (only a dataset)")
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    for name in get_task(args.domain).unused_settings(particles=args.particles, belief_filter=args.belief_filter):
        flag = "--" + name.replace("_", "-")
        raise UserError(f"{flag} sets the stalk's particle filter; the {args.domain}'s belief has none")
    manifest = collect(
        args.domain,
        args.demonstrator,
        args.episodes,
        args.seed,
        args.out,
        k=args.k,
        envs=args.envs,
        keep_failed=args.keep_failed,
        particles=1000 if args.particles is None else args.particles,
        belief_filter=args.belief_filter or DEFAULT_FILTER,
        overwrite=args.overwrite,
        action_noise=args.action_noise,
        progress=not args.no_progress,
        device=args.device,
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
