"""One config path for every training: `beacon train`, `beacon reproduce` and the tests.

A policy's and a trainer's settings are their dataclasses' defaults (DiffusionPolicyConfig,
TrainerConfig), then the row's (its condition encoder, encoder settings and policy defaults), then the
caller's overrides: a preset is a set of overrides, and so are the `beacon train` flags.
The warm-up, validation and checkpoint periods follow a short run's length unless set.

Model selection (`RolloutSelection`): the diffusion loss says little about closed-loop success
(a lower-loss checkpoint can fail more often), so train_row keeps, among checkpoints at evenly
spaced steps, the one with the highest success on seeded validation episodes (ties: the later
one), as diffusion_policy keeps its top-k by rollout score. The validation episodes are drawn from
a seed of their own stream (validation_seed), never the test episodes of the same user seed.
Without a selection train_row returns the last checkpoint; best.pt (lowest diffusion loss) is
never what it hands on.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from beacon_rl.data.row_dataset import load_row_dataset
from beacon_rl.experiments.evaluate import checkpoint_filter, evaluate_policy
from beacon_rl.files import UserError, write_json
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.seeding import VALIDATION_STREAM, derive_seed
from beacon_rl.tasks import RowSpec, env_config
from beacon_rl.trainers.checkpoint import export_policy, load_policy
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig

POLICY_FIELDS = tuple(
    f.name for f in dataclasses.fields(DiffusionPolicyConfig) if f.name not in ("obs_dim", "action_dim")
)
TRAINER_FIELDS = tuple(f.name for f in dataclasses.fields(TrainerConfig))
# period -> the fraction of `steps` it may take at most (a 100-step run validates every 100 steps)
_PERIODS = {"warmup_steps": 0.1, "val_every": 1.0, "checkpoint_every": 1.0}
SELECTED, SELECTION_LOG = "selected.pt", "selection.json"


def validation_seed(seed: int) -> int:
    """The evaluation seed of the validation episodes of user seed `seed`: a stream of its own, so its
    episodes are not the test episodes (evaluate_policy(..., seed)) nor the demonstrations."""
    return derive_seed(seed, 0, VALIDATION_STREAM)


@dataclass(frozen=True)
class RolloutSelection:
    """Choose the checkpoint by closed-loop success: `candidates` checkpoints at steps * i / candidates,
    each run on `episodes` validation episodes of the base env `config` (None: the domain's, k = 1.0)."""

    episodes: int
    seed: int
    candidates: int = 3
    config: Any = None
    num_envs: int = 50

    def __post_init__(self):
        if self.episodes < 1 or self.candidates < 1:
            raise ValueError(f"selection episodes and candidates must be >= 1, got {self.episodes}, {self.candidates}")

    def steps(self, total: int) -> list[int]:
        return sorted({max(1, round(total * i / self.candidates)) for i in range(1, self.candidates + 1)})


def build_configs(row: RowSpec, dataset, overrides: dict | None = None) -> tuple[DiffusionPolicyConfig, TrainerConfig]:
    """The policy and trainer configs of `row` trained on `dataset`; `overrides` maps config field
    names to values."""
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(POLICY_FIELDS) - set(TRAINER_FIELDS))
    if unknown:
        raise ValueError(f"unknown training setting(s) {unknown}; known: {', '.join(POLICY_FIELDS + TRAINER_FIELDS)}")
    policy = {**row.policy_defaults, "condition": row.condition, "condition_kwargs": dict(row.condition_kwargs)}
    policy.update({k: v for k, v in overrides.items() if k in POLICY_FIELDS})
    trainer = {k: v for k, v in overrides.items() if k in TRAINER_FIELDS}
    steps = trainer.get("steps", TrainerConfig.steps)
    for name, fraction in _PERIODS.items():
        trainer.setdefault(name, max(1, min(getattr(TrainerConfig, name), int(steps * fraction))))
    if trainer["warmup_steps"] > steps:  # the lr would never reach its peak nor decay
        raise UserError(f"warmup_steps {trainer['warmup_steps']} is longer than the run (steps {steps})")
    sample = dataset[dataset.episode_index.new_zeros(1)]
    dims = {"obs_dim": sample["observation"].shape[-1], "action_dim": sample["action"].shape[-1]}
    policy_config = DiffusionPolicyConfig(**dims, **policy)
    return policy_config, TrainerConfig(**trainer)


def train_row(
    row: RowSpec,
    data: Path,
    out: Path,
    overrides: dict,
    logger=None,
    progress: bool = True,
    selection: RolloutSelection | None = None,
    stop_at: int | None = None,
    on_start: Callable[[DiffusionTrainer], None] | None = None,
    on_end: Callable[[dict], None] | None = None,
    warm_start: Path | None = None,
) -> Path:
    """Train (or resume from out/latest.pt) the row's policy on the dataset folder `data`; returns the
    checkpoint to evaluate: out/selected.pt under a `selection` (log: out/selection.json), else latest.pt.

    Without a selection, `stop_at` stops after that step (keeping the schedule of `steps`) and
    on_end(summary) gets the trainer's summary. on_start(trainer) runs after the resume and the `stop_at`
    check, before anything is written (`beacon train` opens its logger and writes its config there).
    `warm_start`: a checkpoint whose EMA weights a new run starts from (a fine-tune; a resumed run has them)."""
    if selection is not None and stop_at is not None:
        raise ValueError("stop_at stops a run without a selection; a selection stops at its candidates' steps")
    horizons = {k: overrides[k] for k in ("obs_horizon", "pred_horizon") if k in overrides}
    dataset = load_row_dataset(data, row, **horizons)
    policy_config, trainer_config = build_configs(row, dataset, overrides)
    trainer = DiffusionTrainer(dataset, policy_config, trainer_config, out, logger)
    if (out / "latest.pt").exists():
        trainer.resume(out / "latest.pt")
    elif warm_start is not None:
        trainer.warm_start(warm_start)
    trainer.end_step(stop_at)  # a stop_at before the resumed step fails here, before any write
    if on_start is not None:
        on_start(trainer)
    if selection is None:
        summary = trainer.fit(stop_at=stop_at, progress=progress)
        if on_end is not None:
            on_end(summary)
        return out / "latest.pt"
    log = json.loads((out / SELECTION_LOG).read_text()) if (out / SELECTION_LOG).exists() else {"candidates": []}
    done = {c["step"] for c in log["candidates"]}
    config = env_config(row.domain) if selection.config is None else selection.config
    for step in selection.steps(trainer_config.steps):
        if step in done or step < trainer.step:  # evaluated before an interruption, or trained past
            continue
        trainer.fit(stop_at=step, progress=progress)
        policy = load_policy(out / "latest.pt", row=row.name)
        ev = evaluate_policy(
            row, policy, selection.episodes, validation_seed(selection.seed), config,
            num_envs=min(selection.num_envs, selection.episodes), progress=progress,
            **checkpoint_filter({"manifest": dataset.manifest}),
        )  # fmt: skip
        rate = ev.metrics["success_rate"]
        if not log["candidates"] or rate >= max(c["success_rate"] for c in log["candidates"]):
            export_policy(out / "latest.pt", out / SELECTED)
            log["selected_step"] = step
        log["candidates"].append({"step": step, "success_rate": rate, "episodes": selection.episodes})
        write_json(out / SELECTION_LOG, log)
    return out / SELECTED
