"""`beacon eval`: evaluate a trained row's checkpoint on N seeded episodes (experiments/evaluate.py)."""

from __future__ import annotations

import argparse
import dataclasses

from beacon_rl.cli.arg_types import add_device_argument, k_spec, non_negative_int, positive_int
from beacon_rl.cli.outputs import RUN_FORMAT, is_run_folder
from beacon_rl.experiments.evaluate import checkpoint_filter, evaluate_policy, format_table, save_videos
from beacon_rl.files import UserError, check_output_folder, write_json
from beacon_rl.tasks import get_row, get_task
from beacon_rl.tasks.stalk import BELIEF_FILTERS
from beacon_rl.trainers.loggers import LOGGERS, log_run, make_logger

HELP = "evaluate a trained row's checkpoint on N seeded episodes (each counted once): metrics.json, videos"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from beacon_rl.modules.diffusion_policy import SAMPLERS

    parser.add_argument("--checkpoint", required=True, help="best.pt / latest.pt written by `beacon train`")
    parser.add_argument("--episodes", type=positive_int, default=100, help="N evaluation episodes (each counted once)")
    parser.add_argument(
        "--seed", type=non_negative_int, default=0, help="seeds the N initial states (same for every row)"
    )
    parser.add_argument(
        "--k", type=k_spec, default=None, help="stalk initial-estimate noise scale (default 1.0); none for the door"
    )
    parser.add_argument(
        "--out", required=True, help="run folder: metrics.json, config.json, videos (new, empty or a run of ours)"
    )
    parser.add_argument("--envs", type=positive_int, default=50, help="batch size B of the env")
    parser.add_argument(
        "--workers",
        type=positive_int,
        default=1,
        help="W processes (MultiSyncCollector), each running B / W envs; 1: one batched env here",
    )
    parser.add_argument("--sampler", choices=SAMPLERS, default=None, help="override the stored sampler")
    parser.add_argument(
        "--action-horizon", type=positive_int, default=None, help="override the stored T_a (steps per chunk)"
    )
    parser.add_argument(
        "--replan-on-events",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also re-plan on event steps (door: grasp change, attempt); default: the stored choice",
    )
    parser.add_argument(
        "--inference-steps",
        type=positive_int,
        default=None,
        help="override the stored DDIM step count (DDIM sampling only: with a DDPM policy add --sampler ddim)",
    )
    parser.add_argument(
        "--particles", type=positive_int, default=None, help="stalk filter particles N (default: the demos'); not door"
    )
    parser.add_argument(
        "--belief-filter",
        choices=BELIEF_FILTERS,
        default=None,
        help="stalk filter settings (default: the demos'; 'paper' for datasets recorded before the choice); not door",
    )
    parser.add_argument(
        "--max-steps", type=positive_int, default=None, help="cap episodes at this many steps (default: the env's)"
    )
    parser.add_argument(
        "--videos", type=non_negative_int, default=0, help="V extra episodes saved as GIFs with the belief"
    )
    parser.add_argument("--logger", choices=LOGGERS, default="csv")
    add_device_argument(parser)
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint

    """Evaluate; the checkpoint, the options that apply to it and --out are checked before any episode."""
    if args.envs % args.workers:
        raise UserError(f"--workers {args.workers} must divide --envs {args.envs} (each worker runs B / W envs)")
    out = check_output_folder(args.out, is_run_folder, "run")
    state = read_checkpoint(args.checkpoint)
    row = get_row(state["row"])
    task = get_task(row.domain)
    k = task.k(args.k)
    sampler = args.sampler or state["policy_config"]["sampler"]
    if args.inference_steps is not None and sampler != "ddim":
        raise UserError(
            f"--inference-steps sets DDIM's step count; {args.checkpoint} samples with {sampler} (add --sampler ddim)"
        )
    for name in task.unused_settings(particles=args.particles, belief_filter=args.belief_filter):
        flag = "--" + name.replace("_", "-")
        raise UserError(f"{flag} sets the stalk's particle filter; row {row.name!r} is a {row.domain} row")
    policy = load_policy(
        args.checkpoint,
        sampler=args.sampler,
        num_inference_steps=args.inference_steps,
        action_horizon=args.action_horizon,
        replan_on_events=args.replan_on_events,
        device=args.device,
    )
    recorded = checkpoint_filter(state)
    settings = task.recording_settings(
        particles=recorded["particles"] if args.particles is None else args.particles,
        belief_filter=recorded["belief_filter"] if args.belief_filter is None else args.belief_filter,
    )
    config = task.env_config(k)
    if args.max_steps is not None:
        config = dataclasses.replace(config, max_steps=args.max_steps)
    result = evaluate_policy(
        row,
        policy,
        args.episodes,
        args.seed,
        config,
        num_envs=args.envs,
        showcase=args.videos,
        progress=not args.no_progress,
        workers=args.workers,
        **settings,
    )
    metrics = result.metrics
    out.mkdir(parents=True, exist_ok=True)
    run_config = {
        "format": RUN_FORMAT,
        "checkpoint": str(args.checkpoint),
        "row": row.name,
        "episodes": args.episodes,
        "seed": args.seed,
        "k": k,
        "max_steps": config.max_steps,
        "envs": args.envs,
        "workers": args.workers,
        "particles": settings.get("particles"),
        "belief_filter": settings.get("belief_filter"),
        "sampler": policy.config.sampler,
        "inference_steps": policy.config.num_inference_steps,
        "action_horizon": policy.config.action_horizon,
        "replan_on_events": policy.config.replan_on_events,
        "device": str(args.device),
    }
    write_json(out / "config.json", run_config)
    write_json(out / "metrics.json", metrics)
    videos = save_videos(row, result.showcase, out / "videos", config, progress=not args.no_progress)
    log_run(make_logger(args.logger, out, f"eval_{row.name}"), run_config, metrics, {p.stem: p for p in videos})
    print(format_table({row.name: metrics}))
    print(f"wrote {out / 'metrics.json'}" + (f" and {len(videos)} GIF(s) in {out / 'videos'}" if videos else ""))
    return 0
