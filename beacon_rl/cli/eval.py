"""`beacon eval`: evaluate a trained row's checkpoint on N seeded episodes (experiments/evaluate.py)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from beacon_rl.experiments.evaluate import checkpoint_particles, evaluate_policy, format_table, save_videos
from beacon_rl.tasks import env_config, get_row, parse_k
from beacon_rl.trainers.loggers import LOGGERS, log_run, make_logger

HELP = "evaluate a trained row's checkpoint on N seeded episodes (each counted once): metrics.json, videos"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from beacon_rl.modules.diffusion_policy import SAMPLERS

    parser.add_argument("--checkpoint", required=True, help="best.pt / latest.pt written by `beacon train`")
    parser.add_argument("--episodes", type=int, default=100, help="N evaluation episodes (each counted once)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the N initial states (same for every row)")
    parser.add_argument("--k", default=None, help="stalk initial-estimate noise scale (default 1.0); none for the door")
    parser.add_argument("--out", required=True, help="run folder: metrics.json, config.json, videos")
    parser.add_argument("--envs", type=int, default=50, help="batch size B of the env")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="W processes (MultiSyncCollector), each running B / W envs; 1: one batched env here",
    )
    parser.add_argument("--sampler", choices=SAMPLERS, default=None, help="override the stored sampler")
    parser.add_argument("--inference-steps", type=int, default=None, help="override the stored DDIM step count")
    parser.add_argument("--action-horizon", type=int, default=None, help="override the stored T_a (steps per chunk)")
    parser.add_argument(
        "--replan-on-events",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also re-plan on event steps (door: grasp change, attempt); default: the stored choice",
    )
    parser.add_argument("--particles", type=int, default=None, help="filter particles N (default: the demos')")
    parser.add_argument(
        "--max-steps", type=int, default=None, help="cap episodes at this many steps (default: the env's)"
    )
    parser.add_argument("--videos", type=int, default=0, help="V extra episodes saved as GIFs with the belief")
    parser.add_argument("--logger", choices=LOGGERS, default="csv")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint

    state = read_checkpoint(args.checkpoint)
    row = get_row(state["row"])
    k = parse_k(args.k, row.domain)
    policy = load_policy(
        args.checkpoint,
        sampler=args.sampler,
        num_inference_steps=args.inference_steps,
        action_horizon=args.action_horizon,
        replan_on_events=args.replan_on_events,
    )
    particles = args.particles if args.particles is not None else checkpoint_particles(state)
    config = env_config(row.domain, k)
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
        config = dataclasses.replace(config, max_steps=args.max_steps)
    result = evaluate_policy(
        row,
        policy,
        args.episodes,
        args.seed,
        config,
        num_envs=args.envs,
        particles=particles,
        showcase=args.videos,
        progress=not args.no_progress,
        workers=args.workers,
    )
    metrics = result.metrics
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_config = {
        "checkpoint": str(args.checkpoint),
        "row": row.name,
        "episodes": args.episodes,
        "seed": args.seed,
        "k": k,
        "max_steps": config.max_steps,
        "envs": args.envs,
        "workers": args.workers,
        "particles": particles,
        "sampler": policy.config.sampler,
        "inference_steps": policy.config.num_inference_steps,
        "action_horizon": policy.config.action_horizon,
        "replan_on_events": policy.config.replan_on_events,
    }
    (out / "config.json").write_text(json.dumps(run_config, indent=2))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    videos = save_videos(row, result.showcase, out / "videos", config)
    log_run(make_logger(args.logger, out, f"eval_{row.name}"), run_config, metrics, {p.stem: p for p in videos})
    print(format_table({row.name: metrics}))
    print(f"wrote {out / 'metrics.json'}" + (f" and {len(videos)} GIF(s) in {out / 'videos'}" if videos else ""))
    return 0
