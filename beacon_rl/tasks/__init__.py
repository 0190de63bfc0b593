"""The two tasks of the paper, one module each (stalk, door), and the registry over both.

Everything that says what a domain is lives in its module: rows, demonstration sets, the
recording stack and the keys a recorded step holds. This registry dispatches on the domain
name; eval_stack.py adds the row's observation and the policy's windows on top.
"""

from __future__ import annotations

from types import ModuleType

from beacon_rl.files import UserError
from beacon_rl.tasks import door, stalk
from beacon_rl.tasks.row_spec import DemoSet, RowSpec

TASKS: dict[str, ModuleType] = {"stalk": stalk, "door": door}
DOMAINS = tuple(TASKS)
ROWS: dict[str, RowSpec] = {row.name: row for task in TASKS.values() for row in task.ROWS}
STALK_ROWS = tuple(r.name for r in stalk.ROWS)
DOOR_ROWS = tuple(r.name for r in door.ROWS)
DOMAIN_ROWS = {"stalk": STALK_ROWS, "door": DOOR_ROWS}
DEMO_SETS: dict[str, DemoSet] = {name: s for task in TASKS.values() for name, s in task.DEMO_SETS.items()}
# ("next", ...) entries every recorded or evaluated step holds
OUTCOME_KEYS = ("reward", "done", "terminated", "truncated", "metrics")


def task(domain: str) -> ModuleType:
    if domain not in TASKS:
        raise UserError(f"unknown domain {domain!r}; choose one of {', '.join(DOMAINS)}")
    return TASKS[domain]


def get_row(name: str) -> RowSpec:
    if name not in ROWS:
        raise UserError(f"unknown row {name!r}; known rows: {', '.join(ROWS)}")
    return ROWS[name]


def record_keys(domain: str) -> tuple:
    """Keys at t that each recorded step holds (besides "action" and the ("next", ...) outcomes)."""
    keys = []
    for row in task(domain).ROWS:
        keys += [*row.train_keys, *(row.eval_keys or ()), *row.window_keys]
    return tuple(dict.fromkeys([*keys, *task(domain).EXTRA_KEYS]))


def record_next_keys(domain: str) -> tuple:
    """("next", ...) entries each recorded step holds: reward, done flags, metrics (+ contact count)."""
    return (*OUTCOME_KEYS, *task(domain).EXTRA_NEXT_KEYS)


def parse_k(k: str | float | None, domain: str):
    """The stalk's k as the env config takes it ("1.0" -> 1.0, "0:1" -> (0.0, 1.0)); None for the door."""
    if task(domain) is door:
        if k is not None:
            raise UserError(f"k (the initial-estimate noise scale) is a stalk setting; the door takes none, got {k!r}")
        return None
    return stalk.parse_k(k)


def env_config(domain: str, k=None):
    """The base env config of a recording (the stalk's with its k)."""
    return stalk.env_config(k) if task(domain) is stalk else door.env_config()


def make_recording_env(
    domain: str,
    num_envs: int,
    config,
    seed: int,
    filter_seed: int = 0,
    particles: int = 1000,
    belief_filter: str = stalk.DEFAULT_FILTER,
    device=None,
):
    """The batched recording stack of `domain` on `device` (None: torch's default); `particles` (N), `filter_seed`
    and `belief_filter` (the settings' name, stalk.BELIEF_FILTERS) are the stalk filter's."""
    if task(domain) is door:
        return door.make_recording_env(num_envs, config, seed, device=device)
    return stalk.make_recording_env(num_envs, config, seed, filter_seed, particles, belief_filter, device)


__all__ = [
    "DEMO_SETS",
    "DOMAINS",
    "DOMAIN_ROWS",
    "DOOR_ROWS",
    "OUTCOME_KEYS",
    "ROWS",
    "STALK_ROWS",
    "DemoSet",
    "RowSpec",
    "env_config",
    "get_row",
    "make_recording_env",
    "parse_k",
    "record_keys",
    "record_next_keys",
    "task",
]
