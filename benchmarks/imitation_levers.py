"""The imitation levers of issue 13 on a small budget, one at a time from today's baseline (docs/imitation_levers.md).

Stages (each cached under OUT, so the script can be rerun stage by stage):
  demos NAME     record a BEACON demonstration set (belief demonstrator, k in [0, 1]) with a lever:
                 plain | noise0.1 | noise0.3 | untimed (commit_after=None)
  train NAME DEMOS ROW   train a row (beacon, beacon_world, beacon_t = beacon + the step count) on a set,
                 keeping a snapshot of every candidate step for the selection lever
  eval NAME ROW [CHECKPOINT]   evaluate a checkpoint (default latest.pt) at k = 1 on the test seed
  select NAME ROW   closed-loop success of each snapshot on the validation seed (training.validation_seed)
Sizes: BUDGETS below, chosen by the env var LEVER_BUDGET (default small). Run with OMP_NUM_THREADS=1.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

import torch

from beacon_rl.data.dataset_store import MANIFEST
from beacon_rl.data.row_dataset import load_row_dataset
from beacon_rl.experiments.collect import collect
from beacon_rl.experiments.evaluate import evaluate_policy
from beacon_rl.experiments.training import build_configs, validation_seed
from beacon_rl.experts import DEMONSTRATORS
from beacon_rl.heap import keep_freed_memory
from beacon_rl.tasks import ROWS, env_config, stalk
from beacon_rl.tasks.row_spec import RowSpec
from beacon_rl.trainers.checkpoint import load_policy
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer

# budgets (LEVER_BUDGET): small = the quick preset's network; medium = the default U-Net (32, 64, 128)
BUDGETS = {
    "small": (40, {"steps": 1500, "batch_size": 64, "down_dims": (16, 32)}),
    "medium": (100, {"steps": 2000, "batch_size": 128}),
}
DEMOS, TRAINING = BUDGETS[os.environ.get("LEVER_BUDGET", "small")]
TRAINING = {**TRAINING, "sampler": "ddim", "seed": 0}
PARTICLES, EPISODES, ENVS, TEST_SEED = 200, 40, 20, 0
SNAPSHOTS = tuple(TRAINING["steps"] * i // 3 for i in (1, 2, 3))
NOISE = {"plain": 0.0, "noise0.1": 0.1, "noise0.3": 0.3, "untimed": 0.0, "privileged": 0.0}


def _untimed(config, seed):
    from beacon_rl.experts.stalk_belief import BeliefStalkExpert

    return BeliefStalkExpert(config, seed=seed, commit_after=None)


DEMONSTRATORS["stalk", "belief_untimed"] = _untimed
G = stalk
LEVER_ROWS = {
    **{name: ROWS[name] for name in ("beacon", "beacon_world", "privileged")},
    "privileged_world": dataclasses.replace(
        ROWS["privileged"], name="privileged_world", train_keys=(G.GRIPPER, G.CONTACT, G.TRUTH)
    ),  # fmt: skip
    # the dataset's "step" is the recorded step count (tests/test_action_noise.py), so sets recorded before
    # step_count was stored train on it
    "beacon_t": dataclasses.replace(
        ROWS["beacon"],
        name="beacon_t",
        train_keys=(*ROWS["beacon"].train_keys, "step"),
        eval_keys=(*ROWS["beacon"].train_keys, G.STEP_COUNT),
    ),
}


def demos(out: Path, name: str) -> None:
    folder = out / "demos" / name
    if (folder / MANIFEST).exists():
        return
    who = {"untimed": "belief_untimed", "privileged": "privileged"}.get(name, "belief")
    k = "1.0" if name == "privileged" else "0:1"
    t0 = time.perf_counter()
    m = collect("stalk", who, DEMOS, 0, folder, k=k, envs=20, particles=PARTICLES, action_noise=NOISE[name])
    print(json.dumps({"demos": name, **m["expert"], "discarded": m["discarded"], "steps": m["steps"],
                      "seconds": round(time.perf_counter() - t0)}))  # fmt: skip


def train(out: Path, name: str, demo_set: str, row: RowSpec) -> None:
    run = out / "runs" / name
    if (run / "latest.pt").exists():
        return
    t0 = time.perf_counter()
    dataset = load_row_dataset(out / "demos" / demo_set, row)
    policy_config, trainer_config = build_configs(row, dataset, TRAINING)
    trainer = DiffusionTrainer(dataset, policy_config, trainer_config, run)
    for step in SNAPSHOTS:
        trainer.fit(stop_at=step, progress=False)
        shutil.copy(run / "latest.pt", run / f"step{step}.pt")
    print(json.dumps({"train": name, "row": row.name, "demos": demo_set, "best_val_loss": trainer.best_val_loss,
                      "seconds": round(time.perf_counter() - t0)}))  # fmt: skip


def evaluate(out: Path, name: str, row: RowSpec, checkpoint: str = "latest.pt", seed: int = TEST_SEED, k="1.0"):
    t0 = time.perf_counter()
    policy = load_policy(out / "runs" / name / checkpoint)
    ev = evaluate_policy(row, policy, EPISODES, seed, env_config("stalk", float(k)), num_envs=ENVS,
                         particles=PARTICLES, progress=False)  # fmt: skip
    m = {key: ev.metrics[key] for key in ("success_rate", "success_ci95", "insertion_rate", "steps_mean",
                                           "contacts_mean", "align_deg_mean")}  # fmt: skip
    record = {"eval": name, "checkpoint": checkpoint, "seed": seed, "k": k, **m,
              "seconds": round(time.perf_counter() - t0)}  # fmt: skip
    print(json.dumps(record))
    with open(out / "results.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


if __name__ == "__main__":
    torch.set_num_threads(1)
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)
    out, stage, *rest = Path(sys.argv[1]), sys.argv[2], *sys.argv[3:]
    if stage == "demos":
        demos(out, rest[0])
    elif stage == "train":
        train(out, rest[0], rest[1], LEVER_ROWS[rest[2]])
    elif stage == "eval":
        evaluate(out, rest[0], LEVER_ROWS[rest[1]], *rest[2:])
    elif stage == "select":
        for step in SNAPSHOTS:
            evaluate(out, rest[0], LEVER_ROWS[rest[1]], f"step{step}.pt", validation_seed(TEST_SEED))
    else:
        raise SystemExit(__doc__)
