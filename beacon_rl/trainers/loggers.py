"""One way to make a run's logger, for training, evaluation and reproductions: torchrl's get_logger.

Kinds: "csv" (files under the run folder), "wandb" (offline unless the user configured it,
see `wandb_offline`; the runs of one reproduction share a group), "none".
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Mapping
from pathlib import Path

from torchrl.record.loggers import get_logger

LOGGERS = ("csv", "wandb", "none")


def wandb_offline(environ: Mapping[str, str]) -> bool:
    """wandb runs offline unless the user asked for online: WANDB_MODE=online, or an API key without
    an offline WANDB_MODE."""
    mode = environ.get("WANDB_MODE", "")
    if mode in ("offline", "dryrun", "disabled"):
        return True
    return not (mode == "online" or bool(environ.get("WANDB_API_KEY")))


def make_logger(kind: str, log_dir, exp_name: str, group: str | None = None):
    """A torchrl logger writing under log_dir (None for "none")."""
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {LOGGERS}, got {kind!r}")
    if kind == "none":
        return None
    wandb_kwargs = {
        "offline": wandb_offline(os.environ),
        "project": "beacon_rl",
        "log_env_packages": False,
        **({"group": group} if group else {}),
    }
    return get_logger(kind, str(log_dir), exp_name, wandb_kwargs=wandb_kwargs)


def flat_config(config: dict, prefix: str = "") -> dict:
    """`config` as one level of loggable values: nested dicts as dotted keys, lists and tuples as JSON."""
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat.update(flat_config(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = json.dumps(value) if isinstance(value, (list, tuple)) else value
    return flat


def log_metrics(logger, metrics: dict, prefix: str, step: int | None = None) -> None:
    """The scalar (int, float) entries of `metrics` as `prefix/name` at `step`; lists and intervals are skipped."""
    for name, value in metrics.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            logger.log_scalar(f"{prefix}/{name}", float(value), step=step)


def log_media(logger, media: dict[str, Path], step: int | None = None) -> None:
    """Media files (PNG plots, GIFs): to wandb as videos and images (captioned with `step`); a CSV log
    records each file's path, the file staying in the run folder."""
    for name, path in media.items():
        path = Path(path)
        if kind_of(logger) == "wandb":
            import wandb

            caption = None if step is None else f"step {step}"
            kind = functools.partial(wandb.Video, format="gif") if path.suffix == ".gif" else wandb.Image
            logger.experiment.log({name: kind(str(path), caption=caption)})
        else:
            logger.experiment.add_text(name, str(path), global_step=step)


def log_run(logger, config: dict, metrics: dict, media: dict[str, Path] | None = None) -> None:
    """Config, scalar metrics and media files of a finished evaluation to a logger (None: nothing)."""
    if logger is None:
        return
    logger.log_hparams(flat_config(config))
    log_metrics(logger, metrics, "eval")
    log_media(logger, media or {})


def kind_of(logger) -> str:
    """The LOGGERS kind of a logger made here."""
    from torchrl.record.loggers.wandb import WandbLogger

    return "none" if logger is None else "wandb" if isinstance(logger, WandbLogger) else "csv"


def finish(logger) -> None:
    """Close a wandb run (CSV loggers write as they go)."""
    if kind_of(logger) == "wandb":
        logger.experiment.finish()
