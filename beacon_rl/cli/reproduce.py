"""`beacon reproduce`: the paper's experiment of one domain, end to end (experiments/reproduce.py)."""

from __future__ import annotations

import argparse
import dataclasses

from beacon_rl.cli.arg_types import add_device_argument, non_negative_int, positive_int
from beacon_rl.experiments.reproduce import PRESETS, STALK_BELIEF_DEMONSTRATORS, Preset, reproduce
from beacon_rl.files import UserError, check_output_folder, holds_json
from beacon_rl.tasks import task_names
from beacon_rl.trainers.loggers import LOGGERS

BACKENDS = ("local", "ray")
HELP = "run a domain's whole experiment: collect demos, train and evaluate every row, write results.md/json and plots"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--domain", choices=sorted(task_names()), required=True)
    parser.add_argument("--quick", action="store_true", help="the quick preset (< 15 min on 2 cores); see README")
    parser.add_argument("--out", required=True, help="reproduction folder: new, empty, or a reproduction to continue")
    parser.add_argument(
        "--demos", type=positive_int, default=None, help="demonstrations per set (full: 200, the paper: 50)"
    )
    parser.add_argument("--episodes", type=positive_int, default=None, help="evaluation episodes per row (full: 100)")
    parser.add_argument("--steps", type=positive_int, default=None, help="training steps per row (full: 3000)")
    parser.add_argument("--envs", type=positive_int, default=None, help="batch size B of the eval env")
    parser.add_argument(
        "--stalk-demonstrator",
        choices=STALK_BELIEF_DEMONSTRATORS,
        default=None,
        help="who records the stalk belief demos (default: belief_untimed, the phase machine without a step budget)",
    )
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--logger", choices=LOGGERS, default="csv")
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="local: every stage in turn in this process; ray: the stages as Ray tasks (pip install 'beacon_rl[ray]')",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="ray: the cluster to join, auto or HOST:PORT (default: a new Ray instance on this machine)",
    )
    parser.add_argument(
        "--cpus-per-task",
        type=positive_int,
        default=None,
        help="ray: CPUs (and torch threads) of each task (default 1)",
    )


def preset_from_args(args: argparse.Namespace) -> tuple[str, Preset]:
    name = "quick" if args.quick else "full"
    overrides = {f: getattr(args, f) for f in ("demos", "episodes", "envs") if getattr(args, f) is not None}
    if args.steps is not None:  # a training setting (Preset.training)
        overrides["training"] = {**PRESETS[name].training, "steps": args.steps}
    if args.stalk_demonstrator is not None:
        overrides["stalk_demonstrator"] = args.stalk_demonstrator
    return (name if not overrides else f"{name}+overrides"), dataclasses.replace(PRESETS[name], **overrides)


def backend_from_args(args: argparse.Namespace):
    """None (reproduce's local backend) or a RayBackend; Ray's options without --backend ray are an error."""
    if args.backend == "local":
        given = [
            flag
            for flag, value in (("--address", args.address), ("--cpus-per-task", args.cpus_per_task))
            if value is not None
        ]
        if given:
            raise UserError(f"{' and '.join(given)} only apply with --backend ray")
        return None
    from beacon_rl.experiments.ray_backend import RayBackend

    return RayBackend(address=args.address, cpus_per_task=args.cpus_per_task or 1)


def run(args: argparse.Namespace) -> int:
    name, preset = preset_from_args(args)
    backend = backend_from_args(args)
    check_output_folder(args.out, holds_json("preset.json", "domain", "preset"), "reproduction")
    reproduce(
        args.domain,
        args.out,
        preset,
        seed=args.seed,
        logger=args.logger,
        preset_name=name,
        progress=not args.no_progress,
        backend=backend,
        device=args.device,
    )
    return 0
