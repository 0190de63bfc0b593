"""`beacon train`: train the diffusion policy of one table row on a demonstration folder."""

from __future__ import annotations

import argparse

from beacon_rl.cli.arg_types import add_device_argument, non_negative_int, positive_int
from beacon_rl.cli.config_args import add_config_arguments, overrides
from beacon_rl.cli.outputs import RUN_FORMAT, is_run_folder
from beacon_rl.experiments.training import TrainingRollouts, train_row
from beacon_rl.files import UserError, check_output_folder, to_json, write_json
from beacon_rl.modules.diffusion_policy import SAMPLERS, DiffusionPolicyConfig
from beacon_rl.tasks import ROWS, get_row
from beacon_rl.trainers.diffusion_trainer import TrainerConfig
from beacon_rl.trainers.loggers import LOGGERS, finish, flat_config, make_logger

HELP = "train a row's diffusion policy (DDPM, EMA, checkpoints latest.pt / best.pt) on a demonstration folder"
TRAINER_FLAGS = ("steps", "seed", "batch_size", "lr", "warmup_steps", "val_every", "checkpoint_every")
POLICY_FLAGS = ("obs_horizon", "pred_horizon", "action_horizon", "down_dims", "sampler", "num_inference_steps")
EVAL_EPISODES = 10  # --eval-episodes when not given


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset folder written by `beacon collect`")
    parser.add_argument("--row", required=True, help=f"table row name: {', '.join(ROWS)}")
    parser.add_argument(
        "--out", required=True, help="run folder for checkpoints, config and logs: new, empty or a run of ours"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/latest.pt (same data and config; --steps may grow, never below its step)",
    )
    parser.add_argument(
        "--stop-at",
        type=positive_int,
        default=None,
        help="stop after this step but keep the lr schedule of --steps (time-sliced jobs; resume later)",
    )
    parser.add_argument("--logger", choices=LOGGERS, default="csv")
    add_device_argument(parser)
    parser.add_argument(
        "--eval-every",
        type=non_negative_int,
        default=0,
        help="every this many steps, run closed-loop episodes and log their success rate, metrics and one GIF "
        "(0: never)",
    )
    parser.add_argument(
        "--eval-episodes",
        type=positive_int,
        default=None,
        help=f"episodes of each --eval-every evaluation (default {EVAL_EPISODES}; never the test episodes)",
    )
    add_config_arguments(
        parser,
        TrainerConfig,
        TRAINER_FLAGS,
        helps={"warmup_steps": "lr warm-up, at most --steps; when not given, min(this, steps / 10)"},
        types={"seed": non_negative_int, "warmup_steps": non_negative_int},
    )
    add_config_arguments(
        parser,
        DiffusionPolicyConfig,
        POLICY_FLAGS,
        helps={"sampler": "stored with the policy (evaluation may override it)", "num_inference_steps": "DDIM steps"},
        choices={"sampler": SAMPLERS},
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Train; every check (row, --out, --resume, data, configs) runs before the first step, and a
    refused --resume leaves latest.pt and config.json as they were. The logger gets the run's config at
    the start and is finished at the end, also when the run fails or is interrupted."""
    row = get_row(args.row)
    out = check_output_folder(args.out, is_run_folder, "run")
    latest = out / "latest.pt"
    if latest.exists() and not args.resume:
        raise UserError(f"{latest} exists: pass --resume to continue that run or choose another --out")
    if args.resume and not latest.exists():
        raise UserError(f"no checkpoint at {latest}")
    if args.eval_episodes is not None and not args.eval_every:
        raise UserError("--eval-episodes sets the episodes of --eval-every evaluations: add --eval-every STEPS")
    episodes = args.eval_episodes or EVAL_EPISODES
    rollouts = TrainingRollouts(args.eval_every, episodes) if args.eval_every else None
    loggers = []

    def start(trainer):  # after the resume and the --stop-at check: a refused run writes nothing
        out.mkdir(parents=True, exist_ok=True)
        config = {
            "format": RUN_FORMAT,
            "row": trainer.dataset.row,
            "domain": row.domain,
            "demos": row.demos,
            "data": str(args.data),
            "policy": trainer.policy_config.to_dict(),
            "trainer": trainer.config.to_dict(),
            "parameters": trainer.policy.num_parameters(),
            "eval_every": args.eval_every,
            "eval_episodes": episodes if rollouts else None,
        }
        trainer.logger = make_logger(args.logger, out, exp_name=f"{args.row}_seed{trainer.config.seed}")
        if trainer.logger is not None:
            loggers.append(trainer.logger)
            trainer.logger.log_hparams(flat_config(config))
        write_json(out / "config.json", config)

    def end(summary):
        write_json(out / "train_summary.json", summary)
        print(to_json(summary, indent=None))

    given = overrides(args, TRAINER_FLAGS + POLICY_FLAGS)
    try:
        train_row(
            row, args.data, out, given, progress=not args.no_progress, stop_at=args.stop_at,
            on_start=start, on_end=end, rollouts=rollouts, device=args.device,
        )  # fmt: skip
    finally:
        for logger in loggers:
            finish(logger)
    return 0
