"""One config path for every training: `beacon train`, `beacon reproduce` and the tests.

A policy's and a trainer's settings are their dataclasses' defaults (DiffusionPolicyConfig,
TrainerConfig), then the row's (its condition encoder and encoder settings), then the
caller's overrides: a preset is a set of overrides, and so are the `beacon train` flags.
The warm-up, validation and checkpoint periods follow a short run's length unless set.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from beacon_rl.data.row_dataset import load_row_dataset
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.tasks import RowSpec
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig

POLICY_FIELDS = tuple(
    f.name for f in dataclasses.fields(DiffusionPolicyConfig) if f.name not in ("obs_dim", "action_dim")
)
TRAINER_FIELDS = tuple(f.name for f in dataclasses.fields(TrainerConfig))
# period -> the fraction of `steps` it may take at most (a 100-step run validates every 100 steps)
_PERIODS = {"warmup_steps": 0.1, "val_every": 1.0, "checkpoint_every": 1.0}


def build_configs(row: RowSpec, dataset, overrides: dict | None = None) -> tuple[DiffusionPolicyConfig, TrainerConfig]:
    """The policy and trainer configs of `row` trained on `dataset`; `overrides` maps config field
    names to values."""
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(POLICY_FIELDS) - set(TRAINER_FIELDS))
    if unknown:
        raise ValueError(f"unknown training setting(s) {unknown}; known: {', '.join(POLICY_FIELDS + TRAINER_FIELDS)}")
    policy = {"condition": row.condition, "condition_kwargs": dict(row.condition_kwargs)}
    policy.update({k: v for k, v in overrides.items() if k in POLICY_FIELDS})
    trainer = {k: v for k, v in overrides.items() if k in TRAINER_FIELDS}
    steps = trainer.get("steps", TrainerConfig.steps)
    for name, fraction in _PERIODS.items():
        trainer.setdefault(name, max(1, min(getattr(TrainerConfig, name), int(steps * fraction))))
    sample = dataset[dataset.episode_index.new_zeros(1)]
    dims = {"obs_dim": sample["observation"].shape[-1], "action_dim": sample["action"].shape[-1]}
    policy_config = DiffusionPolicyConfig(**dims, **policy)
    return policy_config, TrainerConfig(**trainer)


def train_row(row: RowSpec, data: Path, out: Path, overrides: dict, logger=None, progress: bool = True) -> Path:
    """Train (or resume from out/latest.pt) the row's policy on the dataset folder `data`; returns best.pt."""
    horizons = {k: overrides[k] for k in ("obs_horizon", "pred_horizon") if k in overrides}
    dataset = load_row_dataset(data, row, **horizons)
    policy_config, trainer_config = build_configs(row, dataset, overrides)
    trainer = DiffusionTrainer(dataset, policy_config, trainer_config, out, logger)
    if (out / "latest.pt").exists():
        trainer.resume(out / "latest.pt")
    trainer.fit(progress=progress)
    return out / "best.pt"
