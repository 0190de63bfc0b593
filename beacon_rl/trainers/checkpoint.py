"""Training checkpoints (latest.pt, best.pt): everything needed to resume exactly or to evaluate.

A checkpoint holds the weights, the EMA weights, optimizer and lr-scheduler state, RNG state,
the step, the fitted normalizers, the full policy and trainer configs (as dicts), the dataset
manifest and the row name. Files are written to a temporary name and renamed, so an interrupted
save never leaves a half-written checkpoint in place of a good one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from beacon_rl.files import UserError, replacing
from beacon_rl.modules.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig

FORMAT = "beacon_rl.diffusion_checkpoint"
FORMAT_VERSION = 1
# what every checkpoint holds, exported ones (export_policy) included; resuming reads more (DiffusionTrainer.resume)
_FIELDS = {"row": str, "step": int, "policy_config": dict, "trainer_config": dict, "manifest": dict, "ema": dict}


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Atomically write `state` (see `DiffusionTrainer.checkpoint_state`) to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # through a Python file, so a full disk raises OSError(ENOSPC) (torch.save on a path raises a bare RuntimeError)
    with replacing(path) as tmp, open(tmp, "wb") as f:
        torch.save({"format": FORMAT, "format_version": FORMAT_VERSION, **state}, f)
    return path


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint dict (tensors on CPU), with a clear error for a missing or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for truncated / foreign files
        raise UserError(f"{path} is not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise UserError(f"{path} is not a beacon_rl diffusion checkpoint")
    if state.get("format_version") != FORMAT_VERSION:
        raise UserError(
            f"{path} has checkpoint format version {state.get('format_version')}, this code reads {FORMAT_VERSION}"
        )
    wrong = [
        f"{field} ({kind.__name__})"
        for field, kind in _FIELDS.items()
        if not isinstance(state.get(field), kind) or isinstance(state.get(field), bool)
    ]
    if not wrong and not isinstance(state["ema"].get("model"), dict):
        wrong = ["ema.model (dict)"]
    if wrong:
        raise UserError(f"{path} lacks or mistypes the checkpoint field(s) {', '.join(wrong)}")
    return state


def config_mismatches(stored: dict[str, Any], current: dict[str, Any], ignore: tuple[str, ...] = ()) -> list[str]:
    """Human-readable 'field: stored -> current' lines for every differing field."""
    keys = sorted((set(stored) | set(current)) - set(ignore))
    return [f"{k}: {stored.get(k)!r} -> {current.get(k)!r}" for k in keys if stored.get(k) != current.get(k)]


def check_checkpoint_matches(
    state: dict[str, Any],
    path: str | os.PathLike,
    *,
    row: str | None = None,
    policy_config: DiffusionPolicyConfig | None = None,
    trainer_config: dict[str, Any] | None = None,
    trainer_ignore: tuple[str, ...] = (),
    manifest: dict | None = None,
) -> None:
    """Raise UserError naming what differs between a checkpoint and the run about to use it."""
    if row is not None and state["row"] != row:
        raise UserError(f"checkpoint {path} was trained for row {state['row']!r}, not {row!r}")
    if policy_config is not None:
        diff = config_mismatches(state["policy_config"], policy_config.to_dict())
        if diff:
            raise UserError(f"checkpoint {path} has a different policy config: {'; '.join(diff)}")
    if trainer_config is not None:
        diff = config_mismatches(state["trainer_config"], trainer_config, trainer_ignore)
        if diff:
            raise UserError(f"checkpoint {path} has a different trainer config: {'; '.join(diff)}")
    if manifest is not None and state["manifest"] != manifest:
        diff = config_mismatches(state["manifest"], manifest)
        raise UserError(f"checkpoint {path} was trained on a different dataset: {'; '.join(diff)}")


def load_policy(
    path: str | os.PathLike,
    *,
    row: str | None = None,
    sampler: str | None = None,
    num_inference_steps: int | None = None,
    action_horizon: int | None = None,
    replan_on_events: bool | None = None,
    device=None,
) -> DiffusionPolicy:
    """The EMA policy of a checkpoint, in eval mode, ready for rollouts on `device` (default cpu; the file is
    read onto the CPU whatever device it was trained on).

    `sampler` / `num_inference_steps` override the stored sampling choice (e.g. DDIM-10 for a
    policy trained and stored with DDPM), `action_horizon` (T_a) / `replan_on_events` the stored
    chunk execution; `row`, when given, must match the checkpoint's row.
    """
    state = read_checkpoint(path)
    check_checkpoint_matches(state, path, row=row)
    config_dict = dict(state["policy_config"])
    if sampler is not None:
        config_dict["sampler"] = sampler
    if num_inference_steps is not None:
        config_dict["num_inference_steps"] = num_inference_steps
    if action_horizon is not None:
        config_dict["action_horizon"] = action_horizon
    if replan_on_events is not None:
        config_dict["replan_on_events"] = replan_on_events
    policy = DiffusionPolicy(DiffusionPolicyConfig.from_dict(config_dict))
    policy.load_state_dict(state["ema"]["model"])
    return policy.to("cpu" if device is None else device).eval().requires_grad_(False)


def export_policy(src: str | os.PathLike, dst: str | os.PathLike, provenance: dict | None = None) -> Path:
    """A slim evaluation-only copy of a checkpoint: EMA weights (with the fitted normalizers), the
    configs, row, step and dataset manifest; no optimizer or RNG state, so it cannot be resumed.
    `provenance` (where a shipped file came from: `beacon export`) is stored as is. `load_policy` reads
    it like any checkpoint; the same source and provenance give the same bytes."""
    state = read_checkpoint(src)
    slim = {key: state[key] for key in ("policy_config", "trainer_config", "manifest", "row", "step")}
    slim["ema"] = {"model": state["ema"]["model"]}
    slim["exported_from"] = str(src)
    if provenance is not None:
        slim["provenance"] = provenance
    return save_checkpoint(dst, slim)
