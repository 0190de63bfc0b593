"""The tasks: the two of the paper, one module each (stalk, door), registered by name (task.py).

Everything that says what a domain is lives in its module, in its `TASK`: rows, demonstration sets, the
recording stack, the keys a recorded step holds, its demonstrators, metrics and videos. The functions here
ask the registered task by name; eval_stack.py adds the row's observation and the policy's windows on top.
"""

from __future__ import annotations

from torchrl.envs import TransformedEnv

from beacon_rl.tasks import door, stalk
from beacon_rl.tasks.row_spec import DemoSet, RowSpec
from beacon_rl.tasks.task import (
    DEMO_SETS,
    OUTCOME_KEYS,
    ROWS,
    Task,
    get_row,
    get_task,
    register_row,
    register_task,
    task_names,
    task_rows,
    unregister_row,
    unregister_task,
)

register_task(stalk.TASK)
register_task(door.TASK)
STALK_ROWS = tuple(r.name for r in stalk.ROWS)
DOOR_ROWS = tuple(r.name for r in door.ROWS)


def record_keys(domain: str) -> tuple:
    """Keys at t that each recorded step of `domain` holds (besides "action" and the ("next", ...) outcomes)."""
    return get_task(domain).record_keys()


def record_next_keys(domain: str) -> tuple:
    """("next", ...) entries each recorded step holds: reward, done flags, metrics (+ contact count)."""
    return get_task(domain).record_next_keys()


def parse_k(k: str | float | None, domain: str):
    """The task's k as its env config takes it (stalk: "1.0" -> 1.0, "0:1" -> (0.0, 1.0)); None for a task without."""
    return get_task(domain).k(k)


def env_config(domain: str, k=None):
    """The base env config of a recording (the stalk's with its k)."""
    return get_task(domain).env_config(k)


def make_recording_env(
    domain: str,
    num_envs: int,
    config,
    seed: int,
    filter_seed: int = 0,
    particles: int = 1000,
    belief_filter: str = stalk.DEFAULT_FILTER,
    device=None,
) -> TransformedEnv:
    """The batched recording stack of `domain` on `device` (Task.make_recording_env; None: torch's default);
    `particles` (N), `filter_seed` and `belief_filter` (the settings' name, stalk.BELIEF_FILTERS) are the stalk
    filter's (a task takes the recording settings it names)."""
    return get_task(domain).make_recording_env(
        num_envs, config, seed, filter_seed, device, particles=particles, belief_filter=belief_filter
    )


def row_settings(row: RowSpec) -> dict:
    """The recording settings of the row's demonstrations: its demonstration set's over its task's defaults
    (the stalk: particles and belief_filter; the default eval env of a row without a checkpoint)."""
    return get_task(row.domain).recording_settings(**DEMO_SETS[row.demos].settings)


def make_demonstrator(domain: str, name: str, config, seed: int = 0):
    """The task's demonstrator `name` for an env built from `config`, seeded where it draws anything."""
    return get_task(domain).make_demonstrator(name, config, seed)


def make_scripted_policy(domain: str, name: str, config, seed: int = 0):
    """The task's scripted policy `name` (a baseline or a probe) for an env built from `config`."""
    return get_task(domain).make_scripted_policy(name, config, seed)


__all__ = [
    "DEMO_SETS",
    "DOOR_ROWS",
    "OUTCOME_KEYS",
    "ROWS",
    "STALK_ROWS",
    "DemoSet",
    "RowSpec",
    "Task",
    "env_config",
    "get_row",
    "get_task",
    "make_demonstrator",
    "make_recording_env",
    "make_scripted_policy",
    "parse_k",
    "record_keys",
    "record_next_keys",
    "register_row",
    "register_task",
    "row_settings",
    "task_names",
    "task_rows",
    "unregister_row",
    "unregister_task",
]
