"""The showcase of `beacon demo`: the shipped pretrained BEACON policy of a domain, evaluated on a batch of episodes.

The checkpoints under beacon_rl/pretrained/ were made by `beacon reproduce`; the next ones are written by
`beacon export` (the commands are in beacon_rl/pretrained/README.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from beacon_rl.experiments.evaluate import checkpoint_filter, evaluate_policy, format_table, save_videos
from beacon_rl.files import write_json
from beacon_rl.tasks import get_row, get_task

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"


def pretrained_checkpoint(domain: str) -> Path:
    """The shipped BEACON checkpoint of `domain` (its task's showcase_row, pretrained/README.md), with a clear
    error if the package lacks it."""
    path = PRETRAINED / f"{get_task(domain).showcase_row}_{domain}.pt"
    if not path.is_file():
        raise FileNotFoundError(f"no pretrained checkpoint at {path}; `beacon demo --train` trains one from scratch")
    return path


def showcase_pretrained(args: argparse.Namespace) -> int:
    from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint

    task = get_task(args.domain)
    row = get_row(task.showcase_row)
    checkpoint = pretrained_checkpoint(args.domain)
    # DDIM-10: 10 network calls per chunk where DDPM-100 makes 100 (timings: docs/benchmarks.md)
    policy = load_policy(checkpoint, row=row.name, sampler="ddim", num_inference_steps=10, device=args.device)
    settings = task.recording_settings(**checkpoint_filter(read_checkpoint(checkpoint)))
    config = task.env_config(task.k(None))
    print(
        f"beacon demo: the pretrained {row.name} policy ({row.label}) on {args.envs} {args.domain} episodes, seed {args.seed}"
    )
    ev = evaluate_policy(
        row,
        policy,
        args.envs,
        args.seed,
        config,
        num_envs=args.envs,
        showcase=args.videos,
        progress=True,
        **settings,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "metrics.json", ev.metrics)
    print(format_table({row.name: ev.metrics}))
    for path in save_videos(row, ev.showcase, out, config):
        print(f"wrote {path}")
    print(f"wrote {out / 'metrics.json'}")
    return 0
