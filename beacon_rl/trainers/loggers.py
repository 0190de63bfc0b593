"""One way to make a run's logger, for training, evaluation and reproductions: torchrl's get_logger.

Kinds: "csv" (files under the run folder), "wandb" (offline unless the user configured it,
see `wandb_offline`; the runs of one reproduction share a group), "none".
"""

from __future__ import annotations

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


def log_run(logger, config: dict, metrics: dict, media: dict[str, Path] | None = None) -> None:
    """Config, scalar metrics and media files (PNG plots, GIFs) of a run to a logger (None: nothing)."""
    if logger is None:
        return
    logger.log_hparams({k: json.dumps(v) if isinstance(v, (list, tuple, dict)) else v for k, v in config.items()})
    for name, value in metrics.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            logger.log_scalar(f"eval/{name}", float(value))
    for name, path in (media or {}).items():
        path = Path(path)
        if kind_of(logger) == "wandb":
            import wandb

            item = wandb.Video(str(path), format="gif") if path.suffix == ".gif" else wandb.Image(str(path))
            logger.experiment.log({name: item})
        else:  # CSV: the file stays in the run folder, the log records where
            logger.experiment.add_text(name, str(path))


def kind_of(logger) -> str:
    """The LOGGERS kind of a logger made here."""
    from torchrl.record.loggers.wandb import WandbLogger

    return "none" if logger is None else "wandb" if isinstance(logger, WandbLogger) else "csv"


def finish(logger) -> None:
    """Close a wandb run (CSV loggers write as they go)."""
    if kind_of(logger) == "wandb":
        logger.experiment.finish()
