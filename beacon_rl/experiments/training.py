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

Rollouts during training (`TrainingRollouts`, `beacon train --eval-every`): every N steps the EMA policy
runs seeded episodes of a stream of its own (rollout_seed: never the test nor the validation episodes,
the same episodes at every evaluation), and their success rate, the task's metrics and one episode's GIF
go to the run's logger at that step, as diffusion_policy logs its rollouts every N epochs. They run
under a forked torch RNG, so a run trains the same weights with or without them.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from beacon_rl.data.row_dataset import load_row_dataset
from beacon_rl.experiments.evaluate import checkpoint_filter, evaluate_policy, save_videos
from beacon_rl.files import UserError, write_json
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.seeding import TRAINING_ROLLOUT_STREAM, VALIDATION_STREAM, derive_seed
from beacon_rl.tasks import DEMO_SETS, RowSpec, env_config
from beacon_rl.trainers.checkpoint import export_policy, load_policy
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig
from beacon_rl.trainers.loggers import log_media, log_metrics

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


def rollout_seed(seed: int) -> int:
    """The evaluation seed of the rollouts logged while training with user seed `seed`: a stream of its own,
    so they are neither the test episodes (evaluate_policy(..., seed)) nor the validation ones."""
    return derive_seed(seed, 0, TRAINING_ROLLOUT_STREAM)


@dataclass(frozen=True)
class TrainingRollouts:
    """Closed-loop evaluation every `every` steps on `episodes` episodes of the base env `config` (None: the
    domain's, k = 1.0), `videos` of them (extra episodes, every key recorded) saved as GIFs under out/videos/."""

    every: int
    episodes: int
    config: Any = None
    num_envs: int = 50
    videos: int = 1

    def __post_init__(self):
        if self.every < 1 or self.episodes < 1:
            raise ValueError(f"rollouts need every and episodes >= 1, got {self.every}, {self.episodes}")

    def steps(self, after: int, end: int) -> list[int]:
        """The steps past `after` (a resumed run's step), up to `end`, that evaluate."""
        return list(range((after // self.every + 1) * self.every, end + 1, self.every))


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


def check_recorded_settings(row: RowSpec, manifest: dict, data) -> None:
    """Refuse demonstrations recorded with other settings than the row's demonstration set names
    (DemoSet.settings, e.g. the paper's filter): its checkpoints keep the data's, and its evaluations run them."""
    recorded = {**manifest, **checkpoint_filter({"manifest": manifest})}  # the stalk filter's legacy defaults
    demo_set = DEMO_SETS.get(row.demos)  # None: a row of no registered set (a test's synthetic row)
    for name, wanted in (demo_set.settings if demo_set else {}).items():
        if recorded.get(name) != wanted:
            raise UserError(
                f"row {row.name!r} trains on demonstrations recorded with {name} {wanted!r} (set {row.demos!r}); "
                f"{data} was recorded with {recorded.get(name)!r}: record it with "
                f"`beacon collect --{name.replace('_', '-')} {wanted}`"
            )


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
    device=None,
    rollouts: TrainingRollouts | None = None,
    warm_start: Path | None = None,
) -> Path:
    """Train (or resume from out/latest.pt) the row's policy on the dataset folder `data`; returns the
    checkpoint to evaluate: out/selected.pt under a `selection` (log: out/selection.json), else latest.pt.

    Without a selection, `stop_at` stops after that step (keeping the schedule of `steps`) and
    on_end(summary) gets the trainer's summary. on_start(trainer) runs after the resume and the `stop_at`
    check, before anything is written (`beacon train` opens its logger and writes its config there).
    `rollouts` evaluate the policy every N steps and log what they show to trainer.logger. `device`: where
    training, the rollouts and the selection's validation episodes run (None: cpu). `warm_start`: a
    checkpoint whose EMA weights a new run starts from (a fine-tune; a resumed run has them)."""
    if selection is not None and stop_at is not None:
        raise ValueError("stop_at stops a run without a selection; a selection stops at its candidates' steps")
    horizons = {k: overrides[k] for k in ("obs_horizon", "pred_horizon") if k in overrides}
    dataset = load_row_dataset(data, row, **horizons)
    check_recorded_settings(row, dataset.manifest, data)
    policy_config, trainer_config = build_configs(row, dataset, overrides)
    trainer = DiffusionTrainer(dataset, policy_config, trainer_config, out, logger, device=device)
    if (out / "latest.pt").exists():
        trainer.resume(out / "latest.pt")
    elif warm_start is not None:
        trainer.warm_start(warm_start)
    end = trainer.end_step(stop_at)  # a stop_at before the resumed step fails here, before any write
    if on_start is not None:
        on_start(trainer)
    candidates = selection.steps(trainer_config.steps) if selection is not None else []
    logged = rollouts.steps(trainer.step, end) if rollouts is not None else []
    log = {"candidates": []}
    if selection is not None and (out / SELECTION_LOG).exists():
        log = json.loads((out / SELECTION_LOG).read_text())
    done = {c["step"] for c in log["candidates"]}
    summary = None
    for step in sorted({*candidates, *logged}):
        # a candidate evaluated before an interruption, or trained past, is not evaluated again
        select = step in candidates and step not in done and step >= trainer.step
        if not select and step not in logged:
            continue
        summary = trainer.fit(stop_at=step, progress=progress)
        if step in logged:
            log_rollouts(trainer, row, rollouts, progress)
        if select:
            select_candidate(trainer, row, selection, log, progress)
    if selection is not None:
        return out / SELECTED
    if summary is None or trainer.step < end:
        summary = trainer.fit(stop_at=stop_at, progress=progress)
    if on_end is not None:
        on_end(summary)
    return out / "latest.pt"


def evaluate_latest(trainer: DiffusionTrainer, row: RowSpec, episodes: int, seed: int, config, num_envs: int, **kw):
    """The evaluation of the checkpoint just saved (out/latest.pt), on the trainer's device, on `episodes`
    episodes of `seed` of the base env `config` (None: the domain's), with the stalk filter its demonstrations
    were recorded with; `kw` goes to evaluate_policy (showcase, progress)."""
    policy = load_policy(trainer.out_dir / "latest.pt", row=row.name, device=trainer.device)
    return evaluate_policy(
        row, policy, episodes, seed, config, num_envs=min(num_envs, episodes),
        **checkpoint_filter({"manifest": trainer.dataset.manifest}), **kw,
    )  # fmt: skip


def log_rollouts(trainer: DiffusionTrainer, row: RowSpec, rollouts: TrainingRollouts, progress: bool) -> dict:
    """Evaluate the checkpoint just saved and log its metrics and GIFs at its step; the torch RNG is forked,
    so training goes on as if nothing ran."""
    step, seed = trainer.step, rollout_seed(trainer.config.seed)
    config = env_config(row.domain) if rollouts.config is None else rollouts.config
    with torch.random.fork_rng(devices=[]):
        ev = evaluate_latest(
            trainer,
            row,
            rollouts.episodes,
            seed,
            config,
            rollouts.num_envs,
            showcase=rollouts.videos,
            progress=progress,
        )
        videos = save_videos(row, ev.showcase, trainer.out_dir / "videos" / f"step{step}", config, progress=progress)
    rate = ev.metrics["success_rate"]
    print(f"step {step}: rollouts {rate:.0%} success over {rollouts.episodes} episodes", file=sys.stderr)
    if trainer.logger is not None:
        log_metrics(trainer.logger, ev.metrics, "rollout", step)
        log_media(trainer.logger, {f"rollout_video{i}": path for i, path in enumerate(videos)}, step)
    return ev.metrics


def select_candidate(trainer: DiffusionTrainer, row: RowSpec, selection: RolloutSelection, log: dict, progress: bool):
    """Evaluate the checkpoint just saved on the validation episodes; keep it as selected.pt when it succeeds
    at least as often as every earlier candidate; `log` (out/selection.json) records it."""
    seed = validation_seed(selection.seed)
    ev = evaluate_latest(
        trainer, row, selection.episodes, seed, selection.config, selection.num_envs, progress=progress
    )
    rate = ev.metrics["success_rate"]
    if not log["candidates"] or rate >= max(c["success_rate"] for c in log["candidates"]):
        export_policy(trainer.out_dir / "latest.pt", trainer.out_dir / SELECTED)
        log["selected_step"] = trainer.step
    log["candidates"].append({"step": trainer.step, "success_rate": rate, "episodes": selection.episodes})
    write_json(trainer.out_dir / SELECTION_LOG, log)


def selection_rule(checkpoint: Path, state: dict) -> str:
    """How a run folder's checkpoint (`state`: its read_checkpoint) was chosen, in words (a shipped file's
    provenance): selected.pt by its selection.json, best.pt by the lowest validation loss, latest.pt as the
    last step trained."""
    steps = state["trainer_config"]["steps"]
    if checkpoint.name == SELECTED:
        log_path = checkpoint.parent / SELECTION_LOG
        if not log_path.is_file():
            raise UserError(f"no {SELECTION_LOG} beside {checkpoint}: cannot tell how it was selected")
        log = json.loads(log_path.read_text())
        rates = ", ".join(f"{c['success_rate']:.0%} at step {c['step']}" for c in log["candidates"])
        episodes = log["candidates"][-1]["episodes"]
        return f"highest success on {episodes} validation episodes of a {steps}-step run ({rates})"
    if checkpoint.name == "best.pt":
        return f"lowest validation diffusion loss of a {steps}-step run"
    if checkpoint.name == "latest.pt":
        return f"the last step trained of a {steps}-step run"
    raise UserError(f"{checkpoint}: cannot tell how it was chosen; export a run's {SELECTED}, best.pt or latest.pt")
