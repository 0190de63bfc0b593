"""`beacon dagger`: DAgger (Ross et al., 2011) with the scripted demonstrators.

A behaviour-cloned policy fails in states its demonstrations never show (a door threshold missed and
never retried). The demonstrators are programs, so they can be asked what they would do there:
round r (1..R) rolls out the current policy on `episodes_per_round` fresh episodes, executing at each
step the demonstrator's action with probability beta_r = beta * beta_decay^(r - 1), else the learner's
(experts/labelling.py); the demonstrator labels every visited step; the labelled episodes are appended
to the aggregated dataset (with `max_labels_per_episode` M, each episode's first M steps only), and the policy is fine-tuned on all of it for `steps_per_round` steps from
the previous round's weights (fine-tuning, not retraining: on two CPU cores a retrain per round would
cost the whole BC budget R times).

Round 0 is the behaviour cloning: a given checkpoint (trained on `data`), or one trained here by
train_row. The defaults follow Ross et al.: beta_1 = 1 would only repeat the demonstrations, which
round 0 already holds, so the first DAgger round mixes at beta 0.5 and each later one halves it
(their beta_i = p^(i - 1) with p = 0.5, counted from the demonstrations).

The run folder OUT holds dagger.json (settings, one entry per finished round), data/ (the aggregated
dataset: the demonstrations as round 0, then each round's steps with their round and source, the
executed action beside the label: data/dataset_store.py), round_0/ (the BC run, when trained here)
and round_r/ (round r's fine-tune, a `beacon train` run folder). Every stage is resumable: a round's
episodes are in data/ once written (its manifest counts the rounds), its training resumes from
round_r/latest.pt bit for bit (train_row), and a finished round is in dagger.json. The rollouts are
seeded per round on a stream of their own (seeding.DAGGER_STREAM), never the test, validation or
demonstration episodes, and keyed per episode like an evaluation, so a rerun labels the same steps.

`max_labels_per_episode` M (off by default) keeps each labelled episode's first M steps, consecutive ones (the
training windows, observation history and action chunk, read consecutive steps), to bound what one looping
episode weighs against the demonstrations. On door PTHO (docs/results.md) M = 100 lost 43 and 14 points to no cap: the
steps it cuts are the long episodes' recoveries.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from beacon_rl.data.dataset_store import (
    DEMONSTRATION,
    MANIFEST,
    RELABELLED,
    load_dataset,
    read_manifest,
    write_dataset,
)
from beacon_rl.experiments.evaluate import checkpoint_filter, eval_env_factory, run_first_episodes
from beacon_rl.experiments.training import POLICY_FIELDS, train_row
from beacon_rl.experiments.training import selection_rule as training_selection_rule
from beacon_rl.experts.action_noise import EXECUTED_ACTION, EXPERT_ACTION, as_labelled
from beacon_rl.experts.labelling import DEMONSTRATED, DemonstratorLabels
from beacon_rl.files import UserError, to_json, write_json
from beacon_rl.seeding import DAGGER_STREAM, derive_seed
from beacon_rl.tasks import RowSpec, get_task
from beacon_rl.tasks.eval_stack import eval_policy
from beacon_rl.trainers.checkpoint import check_checkpoint_matches, load_policy, read_checkpoint

FORMAT = "beacon_rl.dagger"  # the "format" field of OUT/dagger.json
LOG, DATA = "dagger.json", "data"
# trainer settings a fine-tune keeps from the checkpoint it starts from (the rest: its own steps and periods)
KEPT_TRAINER_FIELDS = ("batch_size", "lr", "weight_decay", "betas", "grad_clip", "ema_power", "ema_max_decay")
KEPT_TRAINER_FIELDS += ("val_fraction", "log_every")


@dataclass(frozen=True)
class DaggerConfig:
    """R rounds of `episodes_per_round` labelled episodes (B = `envs` per batch) and a fine-tune of
    `steps_per_round` steps; the demonstrator's action runs with probability beta * beta_decay^(r - 1)."""

    rounds: int = 3
    episodes_per_round: int = 50
    beta: float = 0.5
    beta_decay: float = 0.5
    steps_per_round: int = 1000
    seed: int = 0
    envs: int = 50
    max_steps: int | None = None  # cap the labelled episodes at this many steps (None: the env's)
    max_labels_per_episode: int | None = None  # keep each labelled episode's first M steps (None: all of them)

    def __post_init__(self):
        for name in ("rounds", "episodes_per_round", "steps_per_round", "envs", "max_steps", "max_labels_per_episode"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise UserError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        for name in ("beta", "beta_decay"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise UserError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(self, name)}")

    def beta_at(self, round_: int) -> float:
        """beta of round r = 1..R."""
        return self.beta * self.beta_decay ** (round_ - 1)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def labelled_episodes(
    row: RowSpec,
    checkpoint: Path,
    demonstrator: str,
    beta: float,
    episodes: int,
    seed: int,
    config,
    num_envs: int = 50,
    progress: bool = True,
    desc: str = "dagger",
    device=None,
    **settings,
) -> list:
    """`episodes` first episodes of the row's eval stack driven by the policy of `checkpoint` mixed with the
    demonstrator at `beta` (DemonstratorLabels), each step holding the recorded keys, the label under
    "action", the executed action under "executed_action" and DEMONSTRATED; episode i seeded by (seed, i).
    `settings`: the task's recording settings (the stalk filter's); the policy, envs and labeller run on
    `device` (None: cpu)."""
    task = get_task(row.domain)
    policy = load_policy(checkpoint, row=row.name, device=device)
    make_env = eval_env_factory(row, policy, config, **settings)
    learner = eval_policy(policy, row)
    device = next(policy.parameters()).device

    def make_policy(batch_seed: int):
        return DemonstratorLabels(learner, task.make_demonstrator(demonstrator, config, batch_seed).to(device), beta)

    run = run_first_episodes(
        make_env, make_policy, episodes, min(num_envs, episodes), seed,
        keys=(*task.record_keys(), EXPERT_ACTION, DEMONSTRATED), next_keys=task.record_next_keys(),
        desc=desc, progress=progress,
    )  # fmt: skip
    return [as_labelled(episode) for episode in run]


def as_round(episode, round_: int, dtypes: dict):
    """A labelled episode as dataset steps of `round_`: "source" per step (DEMONSTRATION where the
    demonstrator's action ran, else RELABELLED) and every key in the dataset's dtype (`dtypes`; the eval
    stack hands the policy the contact label as a float)."""
    demonstrated = episode.pop(DEMONSTRATED).reshape(-1)
    for key, dtype in dtypes.items():
        if key in episode.keys(True, True):
            episode.set(key, episode.get(key).to(dtype))
    episode.set("round", torch.full_like(demonstrated, round_, dtype=torch.int64))
    episode.set("source", torch.where(demonstrated, DEMONSTRATION, RELABELLED).to(torch.int64))
    return episode


def _episodes_of(steps) -> list:
    """The [T_i] episodes of a dataset's steps, in order, without the numbering write_dataset adds."""
    lengths = torch.unique_consecutive(steps.get("episode"), return_counts=True)[1].tolist()
    return list(steps.exclude("episode", "step").split(lengths, 0))


def start_aggregate(data: Path, folder: Path) -> dict:
    """Copy the demonstrations `data` into the aggregated dataset `folder` as round 0, each step's executed
    action beside its label (the label itself where the demonstrations ran it as is)."""
    steps, manifest = load_dataset(data)
    steps = steps.to_tensordict()
    if EXECUTED_ACTION not in steps.keys():
        steps.set(EXECUTED_ACTION, steps.get("action").clone())
    kept = {k: v for k, v in manifest.items() if k not in ("format", "format_version", "keys", "checksum", "rounds")}
    info = {**kept, "dagger": {"demonstrations": str(data), "demonstrations_checksum": manifest["checksum"]}}
    return write_dataset(folder, _episodes_of(steps), info)


def _stored_rounds(folder: Path) -> set[int]:
    return {entry["round"] for entry in read_manifest(folder)["rounds"]} if (folder / MANIFEST).exists() else set()


def fine_tune_overrides(state: dict, steps: int, seed: int, given: dict) -> dict:
    """The settings of a fine-tune from checkpoint `state`: its policy config (the weights fix it), its
    optimization settings (KEPT_TRAINER_FIELDS) under the caller's `given` ones, `steps` and `seed`."""
    policy = {k: v for k, v in state["policy_config"].items() if k in POLICY_FIELDS}
    trainer = {k: v for k, v in state["trainer_config"].items() if k in KEPT_TRAINER_FIELDS}
    trainer.update({k: v for k, v in given.items() if k in KEPT_TRAINER_FIELDS})
    settings = {**policy, **trainer, "steps": steps, "seed": seed}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}  # as the configs hold them


def run_dagger(
    row: RowSpec,
    data: Path,
    out: Path,
    config: DaggerConfig,
    checkpoint: Path | None = None,
    training: dict | None = None,
    demonstrator: str | None = None,
    progress: bool = True,
    device=None,
) -> dict:
    """Run (or resume) the DAgger rounds of the module docstring in `out`; returns the log (dagger.json).

    Round 0 is `checkpoint` (trained on `data` for `row`), or without one a train_row run of `data` with the
    settings `training` (config fields) in out/round_0; the fine-tunes take its optimization settings. `demonstrator` (default: the one that recorded `data`) labels the steps;
    the rollouts run at the demonstrations' k and recording settings (the stalk filter's, as the manifest
    records them); rollouts and training run on `device` (None: cpu). Every check runs before any work."""
    manifest = read_manifest(data)
    if manifest.get("domain") != row.domain:
        raise UserError(f"row {row.name!r} belongs to the {row.domain} domain, {data} holds {manifest.get('domain')}")
    task = get_task(row.domain)
    demonstrator = demonstrator or manifest.get("demonstrator")
    env = task.env_config(task.k(manifest.get("k")))
    if config.max_steps is not None:
        env = dataclasses.replace(env, max_steps=config.max_steps)
    recorded = task.recording_settings(**checkpoint_filter({"manifest": manifest}))
    try:  # an unknown or human demonstrator, or settings it refuses, fail here
        task.make_demonstrator(demonstrator, env)
    except UserError:
        raise
    except ValueError as err:
        raise UserError(f"demonstrator {demonstrator!r} cannot label these episodes: {err}") from err
    if checkpoint is not None:
        check_checkpoint_matches(read_checkpoint(checkpoint), checkpoint, row=row.name, manifest=manifest)
    settings = {
        "format": FORMAT,
        "row": row.name,
        "data": str(data),
        "data_checksum": manifest["checksum"],
        "demonstrator": demonstrator,
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "training": dict(training or {}),
        **{k: v for k, v in config.to_dict().items() if k != "rounds"},
    }
    settings = json.loads(to_json(settings))  # as dagger.json holds them (tuples as lists)
    log_path = out / LOG
    log = read_log(log_path, settings) if log_path.exists() else {**settings, "rounds": []}
    log["rounds_requested"] = config.rounds
    out.mkdir(parents=True, exist_ok=True)
    write_json(log_path, log)

    if checkpoint is None:
        t0 = time.perf_counter()
        checkpoint = train_row(row, data, out / "round_0", dict(training or {}), progress=progress, device=device)
        log.setdefault("bc_minutes", (time.perf_counter() - t0) / 60)
        write_json(log_path, log)
    folder = out / DATA
    if not (folder / MANIFEST).exists():
        start_aggregate(data, folder)
    dtypes = {k: v.dtype for k, v in load_dataset(folder, verify=False)[0].items(True, True)}
    done = {entry["round"] for entry in log["rounds"]}
    for r in range(1, config.rounds + 1):
        run_dir = out / f"round_{r}"
        if r in done:
            checkpoint = run_dir / "latest.pt"
            continue
        beta, t0 = config.beta_at(r), time.perf_counter()
        rollout = None
        if r not in _stored_rounds(folder):
            episodes = labelled_episodes(
                row, checkpoint, demonstrator, beta, config.episodes_per_round,
                derive_seed(config.seed, r, DAGGER_STREAM), env, config.envs, progress,
                desc=f"dagger round {r}/{config.rounds} (beta {beta:.3g})", device=device, **recorded,
            )  # fmt: skip
            rollout = float(torch.cat([ep.get(("next", "metrics", "success"))[-1] for ep in episodes]).float().mean())
            aggregate = read_manifest(folder)["dagger"]
            kept = [as_round(ep, r, dtypes)[: config.max_labels_per_episode] for ep in episodes]
            entry = {"round": r, "beta": beta, "policy": str(checkpoint), "demonstrator": demonstrator}
            entry["max_labels_per_episode"] = config.max_labels_per_episode
            entry["dropped_steps"] = sum(len(ep) for ep in episodes) - sum(len(ep) for ep in kept)
            info = {"dagger": {**aggregate, "rounds": [*aggregate.get("rounds", []), entry]}}
            write_dataset(folder, kept, info, append=True)
        t1 = time.perf_counter()
        state = read_checkpoint(checkpoint)
        overrides = fine_tune_overrides(state, config.steps_per_round, config.seed, dict(training or {}))
        latest = train_row(row, folder, run_dir, overrides, progress=progress, warm_start=checkpoint, device=device)
        counts = next(c for c in read_manifest(folder)["rounds"] if c["round"] == r)
        log["rounds"].append(
            {
                "round": r,
                "beta": beta,
                "episodes": counts["episodes"],
                "labels": counts["relabelled_steps"],
                "demonstrated_steps": counts["demonstration_steps"],
                "rollout_success_rate": rollout,  # with the demonstrator mixed in at beta (None: resumed)
                "rollout_minutes": (t1 - t0) / 60,
                "train_minutes": (time.perf_counter() - t1) / 60,
                "checkpoint": str(latest),
            }
        )
        write_json(log_path, log)
        tqdm.write(
            f"dagger round {r}/{config.rounds}: beta {beta:.3g}, {counts['relabelled_steps']} labels, "
            f"{counts['demonstration_steps']} demonstrated steps, rollout success "
            f"{'-' if rollout is None else f'{rollout:.0%}'}"
        )
        checkpoint = latest
    log["final"] = str(checkpoint)
    write_json(log_path, log)
    return log


def selection_rule(checkpoint: Path, state: dict) -> str:
    """How a checkpoint was chosen, in words (a shipped file's provenance): a DAgger run's last round
    (round_R/latest.pt beside OUT/dagger.json) by its rounds, labels and the checkpoint it started from, with
    its validation success where a reproduction took it (OUT/validation.json); any other by training's rule."""
    log_path = checkpoint.parent.parent / LOG
    if not (checkpoint.parent.name.startswith("round_") and checkpoint.name == "latest.pt" and log_path.is_file()):
        return training_selection_rule(checkpoint, state)
    log = json.loads(log_path.read_text())
    if log.get("final") != str(checkpoint) or not log["rounds"]:
        raise UserError(f"{checkpoint} is not the last round of the DAgger run in {log_path.parent}")
    start = Path(log["checkpoint"]) if log["checkpoint"] else checkpoint.parent.parent / "round_0" / "latest.pt"
    started = training_selection_rule(start, read_checkpoint(start)) if start.is_file() else str(start)
    labels = sum(r["labels"] for r in log["rounds"])
    rule = (
        f"the last of {len(log['rounds'])} DAgger rounds ({log['episodes_per_round']} episodes and "
        f"{log['steps_per_round']} fine-tune steps each, {labels} labels) from: {started}"
    )
    validation = log_path.parent / "validation.json"
    if validation.is_file():
        v = json.loads(validation.read_text())
        rule += f"; {v['success_rate']:.0%} success on {v['episodes']} validation episodes"
    return rule


def read_log(path: Path, settings: dict) -> dict:
    """A run's dagger.json, refused (UserError naming the field) when its settings are not `settings`."""
    log = json.loads(path.read_text())
    differ = [f"{k}: {log.get(k)!r} -> {v!r}" for k, v in settings.items() if log.get(k) != v]
    if differ:
        raise UserError(f"{path} was run with other settings ({'; '.join(differ)}); choose another --out")
    return log
