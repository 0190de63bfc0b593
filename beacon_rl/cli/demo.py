"""`beacon demo`: BEACON itself (the shipped pretrained policy), the filters alone, or the quick pipeline."""

from __future__ import annotations

import argparse
import importlib

from beacon_rl.cli.arg_types import add_device_argument, non_negative_int, positive_int
from beacon_rl.cli.outputs import is_demo_folder
from beacon_rl.files import check_output_folder, holds_json

HELP = "evaluate the shipped pretrained BEACON policy (default), or --probe: the belief filter on a scripted probe"

_PROBES = {"stalk": "probe_stalk", "door": "probe_door"}  # functions of experiments/filter_probe.py


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--domain", choices=sorted(_PROBES), default="stalk")
    parser.add_argument("--envs", type=positive_int, default=16, help="episodes, run as one batched env of this size")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--out", default="runs/demo", help="folder for metrics, GIFs and PNGs (new or a demo's)")
    parser.add_argument(
        "--videos", type=non_negative_int, default=2, help="episodes saved as GIFs with the belief drawn"
    )
    add_device_argument(parser)  # the pretrained policy's and --train's; the --probe printout runs on the CPU
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--probe",
        action="store_true",
        help="instead: a scripted probe with the belief filter, printing the belief sharpening",
    )
    mode.add_argument(
        "--train",
        action="store_true",
        help="instead: the quick reproduction from scratch (collect, train, evaluate) into --out",
    )


def run(args: argparse.Namespace) -> int:
    if args.train:
        check_output_folder(args.out, holds_json("preset.json", "domain", "preset"), "reproduction")
        from beacon_rl.experiments.reproduce import PRESETS, reproduce

        reproduce(args.domain, args.out, PRESETS["quick"], seed=args.seed, preset_name="quick", device=args.device)
        return 0
    check_output_folder(args.out, is_demo_folder, "demo output")
    if args.probe:
        return getattr(importlib.import_module("beacon_rl.experiments.filter_probe"), _PROBES[args.domain])(args)
    return importlib.import_module("beacon_rl.experiments.showcase").showcase_pretrained(args)
