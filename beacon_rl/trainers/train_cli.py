"""`beacon train`: train the diffusion policy of one table row on a demonstration folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from beacon_rl.modules.diffusion_policy import SAMPLERS, DiffusionPolicyConfig
from beacon_rl.trainers.diffusion_trainer import LOGGERS, DiffusionTrainer, TrainerConfig, make_logger

HELP = "train a row's diffusion policy (DDPM, EMA, checkpoints latest.pt / best.pt) on a demonstration folder"

_DEFAULT_TRAINER = TrainerConfig()
_DEFAULT_POLICY = {
    f: getattr(DiffusionPolicyConfig(obs_dim=1, action_dim=1), f)
    for f in ("obs_horizon", "pred_horizon", "action_horizon", "down_dims", "sampler", "num_inference_steps")
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset folder written by `beacon collect`")
    parser.add_argument("--row", required=True, help="table row name (e.g. beacon, init_estimate, PTHB)")
    parser.add_argument("--out", required=True, help="run folder for checkpoints, config and logs")
    parser.add_argument("--steps", type=int, default=_DEFAULT_TRAINER.steps)
    parser.add_argument("--seed", type=int, default=_DEFAULT_TRAINER.seed)
    parser.add_argument("--resume", action="store_true", help="continue from OUT/latest.pt (same data and config)")
    parser.add_argument(
        "--stop-at",
        type=int,
        default=None,
        help="stop after this step but keep the lr schedule of --steps (time-sliced jobs; resume later)",
    )
    parser.add_argument("--logger", choices=LOGGERS, default="csv")
    parser.add_argument("--batch-size", type=int, default=_DEFAULT_TRAINER.batch_size)
    parser.add_argument("--lr", type=float, default=_DEFAULT_TRAINER.lr)
    parser.add_argument("--warmup-steps", type=int, default=_DEFAULT_TRAINER.warmup_steps)
    parser.add_argument("--val-every", type=int, default=_DEFAULT_TRAINER.val_every)
    parser.add_argument("--checkpoint-every", type=int, default=_DEFAULT_TRAINER.checkpoint_every)
    parser.add_argument("--obs-horizon", type=int, default=_DEFAULT_POLICY["obs_horizon"])
    parser.add_argument("--pred-horizon", type=int, default=_DEFAULT_POLICY["pred_horizon"])
    parser.add_argument("--action-horizon", type=int, default=_DEFAULT_POLICY["action_horizon"])
    parser.add_argument("--down-dims", type=int, nargs="+", default=list(_DEFAULT_POLICY["down_dims"]))
    parser.add_argument(
        "--sampler",
        choices=SAMPLERS,
        default=_DEFAULT_POLICY["sampler"],
        help="sampler stored with the policy (evaluation may override it)",
    )
    parser.add_argument(
        "--num-inference-steps", type=int, default=_DEFAULT_POLICY["num_inference_steps"], help="DDIM steps"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _load_dataset(args: argparse.Namespace):
    # imported here: the demonstrations module is heavier and optional for the other subcommands
    from beacon_rl.data import row_dataset

    return row_dataset.load_row_dataset(
        args.data, args.row, obs_horizon=args.obs_horizon, pred_horizon=args.pred_horizon
    )


def _row_condition(row: str) -> str:
    """The row's condition encoder; datasets outside the row registry (synthetic ones) use the default."""
    from beacon_rl.experiments.rows import ROWS

    return ROWS[row].condition if row in ROWS else DiffusionPolicyConfig.condition


def run(args: argparse.Namespace) -> int:
    dataset = _load_dataset(args)
    sample = dataset[dataset.episode_index.new_zeros(1)]
    policy_config = DiffusionPolicyConfig(
        obs_dim=sample["observation"].shape[-1],
        action_dim=sample["action"].shape[-1],
        obs_horizon=args.obs_horizon,
        pred_horizon=args.pred_horizon,
        action_horizon=args.action_horizon,
        down_dims=tuple(args.down_dims),
        sampler=args.sampler,
        num_inference_steps=args.num_inference_steps,
        condition=_row_condition(dataset.row),
    )
    trainer_config = TrainerConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup_steps,
        val_every=args.val_every,
        checkpoint_every=args.checkpoint_every,
        seed=args.seed,
    )
    out = Path(args.out)
    latest = out / "latest.pt"
    if latest.exists() and not args.resume:
        raise ValueError(f"{latest} exists: pass --resume to continue that run or choose another --out")
    logger = make_logger(args.logger, out, exp_name=f"{args.row}_seed{args.seed}")
    trainer = DiffusionTrainer(dataset, policy_config, trainer_config, out, logger)
    if args.resume:
        trainer.resume(latest)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps(
            {
                "row": dataset.row,
                "policy": policy_config.to_dict(),
                "trainer": trainer_config.to_dict(),
                "parameters": trainer.policy.num_parameters(),
            },
            indent=2,
        )
    )
    summary = trainer.fit(stop_at=args.stop_at, progress=not args.no_progress)
    (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return 0
