"""`beacon demo`: a short scripted run of one domain with its belief, printed and plotted."""

from __future__ import annotations

import argparse
import importlib

HELP = "run a batch of scripted episodes with the belief filter and plot it (stalk by default)"

_DOMAINS = {
    "stalk": "beacon_rl.experiments.stalk_demo",
    "door": "beacon_rl.experiments.door_demo",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--domain", choices=sorted(_DOMAINS), default="stalk")
    parser.add_argument("--envs", type=int, default=8, help="batch size B of the env")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/demo", help="folder for the PNGs")
    parser.add_argument("--train", action="store_true",
                        help="instead: the quick reproduction from scratch (collect, train, evaluate) into --out")


def run(args: argparse.Namespace) -> int:
    if args.train:
        from beacon_rl.experiments.reproduce import PRESETS, reproduce

        reproduce(args.domain, args.out, PRESETS["quick"], seed=args.seed, preset_name="quick")
        return 0
    return importlib.import_module(_DOMAINS[args.domain]).run(args)
