"""`beacon dagger`: train a row on the states its policy visits, labelled by the row's scripted demonstrator."""

from __future__ import annotations

import argparse
from pathlib import Path

from beacon_rl.cli.arg_types import add_device_argument, non_negative_int, positive_int
from beacon_rl.cli.config_args import add_config_arguments, overrides
from beacon_rl.cli.outputs import is_dagger_folder
from beacon_rl.cli.train import POLICY_FLAGS, TRAINER_FLAGS
from beacon_rl.experiments.dagger import LOG, DaggerConfig, run_dagger
from beacon_rl.files import UserError, check_output_folder, to_json
from beacon_rl.modules.diffusion_policy import SAMPLERS, DiffusionPolicyConfig
from beacon_rl.tasks import get_row
from beacon_rl.trainers.checkpoint import read_checkpoint
from beacon_rl.trainers.diffusion_trainer import TrainerConfig

HELP = (
    "DAgger: roll out a trained row, have its demonstrator label every visited step, aggregate and fine-tune "
    "(R rounds, resumable)"
)
DEFAULTS = DaggerConfig()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="the demonstrations the row was (or is to be) trained on")
    parser.add_argument("--out", required=True, help="run folder: dagger.json, data/, round_*/ (new, empty or ours)")
    parser.add_argument("--row", default=None, help="table row (default: the --checkpoint's)")
    parser.add_argument(
        "--checkpoint", default=None, help="round 0: a trained checkpoint of the row on --data (default: train one)"
    )
    parser.add_argument("--resume", action="store_true", help="continue OUT at its last finished round")
    parser.add_argument(
        "--rounds", type=positive_int, default=DEFAULTS.rounds, help="DAgger rounds R (default: %(default)s)"
    )
    parser.add_argument(
        "--episodes-per-round",
        type=positive_int,
        default=DEFAULTS.episodes_per_round,
        help="labelled episodes (default: %(default)s)",
    )
    parser.add_argument(
        "--beta",
        type=float,
        default=DEFAULTS.beta,
        help="round 1's probability per step of executing the demonstrator (default: %(default)s)",
    )
    parser.add_argument(
        "--beta-decay",
        type=float,
        default=DEFAULTS.beta_decay,
        help="beta_r = beta * decay^(r-1) (default: %(default)s)",
    )
    parser.add_argument(
        "--steps-per-round",
        type=positive_int,
        default=DEFAULTS.steps_per_round,
        help="fine-tune steps per round (default: %(default)s)",
    )
    parser.add_argument(
        "--envs", type=positive_int, default=DEFAULTS.envs, help="batch size B of the rollouts (default: %(default)s)"
    )
    parser.add_argument(
        "--max-steps", type=positive_int, default=None, help="cap the labelled episodes (default: the env's)"
    )
    parser.add_argument(
        "--max-labels-per-episode",
        type=positive_int,
        default=DEFAULTS.max_labels_per_episode,
        help="aggregate each labelled episode's first M steps only (default: all of them)",
    )
    parser.add_argument("--demonstrator", default=None, help="who labels (default: the one that recorded --data)")
    add_config_arguments(
        parser,
        TrainerConfig,
        TRAINER_FLAGS,
        helps={"steps": "round 0's BC steps (without --checkpoint)", "seed": "training and rollout seed"},
        types={"seed": non_negative_int, "warmup_steps": non_negative_int},
    )
    add_config_arguments(
        parser,
        DiffusionPolicyConfig,
        POLICY_FLAGS,
        helps={"sampler": "stored with the round-0 policy (without --checkpoint)"},
        choices={"sampler": SAMPLERS},
    )
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def run(args: argparse.Namespace) -> int:
    out = check_output_folder(args.out, is_dagger_folder, "DAgger run")
    if (out / LOG).exists() and not args.resume:
        raise UserError(f"{out / LOG} exists: pass --resume to continue that run or choose another --out")
    if args.resume and not (out / LOG).exists():
        raise UserError(f"no DAgger run in {out} to resume")
    checkpoint = None if args.checkpoint is None else Path(args.checkpoint)
    given = overrides(args, TRAINER_FLAGS + POLICY_FLAGS)
    if checkpoint is not None:
        row_name = args.row or read_checkpoint(checkpoint)["row"]
        fixed = sorted(set(given) & {*POLICY_FLAGS, "steps", "warmup_steps"})
        if fixed:
            raise UserError(f"--{fixed[0].replace('_', '-')} sets round 0's training: the --checkpoint is round 0")
    elif args.row is None:
        raise UserError("name the --row to train (or give its --checkpoint)")
    else:
        row_name = args.row
    config = DaggerConfig(
        rounds=args.rounds,
        episodes_per_round=args.episodes_per_round,
        beta=args.beta,
        beta_decay=args.beta_decay,
        steps_per_round=args.steps_per_round,
        seed=given.get("seed", TrainerConfig.seed),
        envs=args.envs,
        max_steps=args.max_steps,
        max_labels_per_episode=args.max_labels_per_episode,
    )
    log = run_dagger(
        get_row(row_name),
        Path(args.data),
        out,
        config,
        checkpoint=checkpoint,
        training=given,
        demonstrator=args.demonstrator,
        progress=not args.no_progress,
        device=args.device,
    )
    print(to_json({"final": log["final"], "rounds": log["rounds"]}, indent=None))
    return 0
