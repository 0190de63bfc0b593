"""What a task is to the rest of the package: one `Task` object per domain, registered by name.

A task carries everything code outside tasks/ asks of a domain: its base env config, its recording
stack, its rows and demonstration sets, its demonstrators, the metrics of its evaluated episodes, how a
recorded episode is drawn, its teleop view and keys, and the event key its re-planning policies read.
Commands and library functions look the task up by its name (`get_task`) instead of branching on it,
so a new task is one `register_task` call (tests/tasks/test_third_task.py registers one in a test).

Rows live in one registry over all tasks (`ROWS`): a task's rows register with it, and `register_row`
adds a row to a registered task later, e.g. one with a belief of its own (`RowSpec.transforms`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from tensordict.utils import NestedKey

from beacon_rl.files import UserError
from beacon_rl.tasks.row_spec import DemoSet, RowSpec

FONT_PX = 18  # px: the text of the episode videos, their status bars and the tasks' panels alike
ENTROPY = ("belief_info", "entropy")  # the belief's entropy, which every task's belief writes (nats)
# ("next", ...) entries every recorded or evaluated step holds
OUTCOME_KEYS = ("reward", "done", "terminated", "truncated", "metrics")


@dataclass(frozen=True)
class Task:
    """One domain. Callables: env_config(k) -> the base env config (k as parse_k gives it);
    recording_stack(num_envs, config, seed, filter_seed, device=, **settings) -> the batched recording stack on
    `device` (None: torch's default), `settings` the recording settings it names with their defaults (the
    stalk filter's particles and belief_filter, which `beacon collect` and `beacon eval` set: --particles,
    --belief-filter);
    demonstrators / scripted_policies: name -> factory(config, seed) -> a policy writing "action";
    metrics(episodes, config) -> the metrics of evaluated episodes; frames(episode, config, size) -> one RGB
    frame per step, status_line(episode, t) and outcome_line(episode) -> (text, success) for the videos;
    teleop_view(env, show_truth) -> the keyboard GUI's view (experts/teleop.py), teleop_keys its bindings."""

    name: str
    env_config: Callable
    recording_stack: Callable
    own_rows: tuple[RowSpec, ...] = ()  # registered with it (rows() gives all of its registered rows)
    demo_sets: Mapping[str, DemoSet] = field(default_factory=dict)
    demonstrators: dict = field(default_factory=dict)
    scripted_policies: dict = field(default_factory=dict)
    metrics: Callable | None = None
    metric_names: tuple = ()  # the keys metrics() returns, in order
    final_keys: tuple = ()  # ("next", ...) keys an evaluation keeps besides the recorded ones, for metrics()
    extra_keys: tuple = ()  # recorded besides the rows' inputs: what the demonstrators and the analyses read
    extra_next_keys: tuple = ()  # ("next", ...) entries recorded besides the outcomes
    action_noise: float = 0.0  # the DART sigma of its demonstrations by default
    event_key: NestedKey | None = None  # the key a policy that re-plans on events reads; None: it writes none
    parse_k: Callable | None = None  # k (the initial-estimate noise scale) as env_config takes it; None: no k
    default_k: str | None = None  # the k a recording without one records
    settings: Mapping = field(default_factory=dict)  # name -> default of the recording settings it takes
    check_settings: Callable = lambda settings: None  # raises UserError on a bad one, before anything runs
    frames: Callable | None = None
    status_line: Callable | None = None
    outcome_line: Callable | None = None
    legend: str = ""  # what the frames draw, under each video frame's status
    summary: Callable | None = None  # summary(metrics) -> the columns results tables print after the success rate
    results_table: Callable | None = None  # results_table(results.json's content) -> results.md's table lines
    # `beacon reproduce`: stage-name suffix -> the test k of each protocol every row is evaluated under ("": the
    # main one, results.json's "rows"), and the (row, row) pairs compared on the same episodes ("paired")
    test_protocols: Mapping = field(default_factory=lambda: {"": None})
    paired_rows: tuple = ()
    dagger_rows: tuple = ()  # the rows `beacon reproduce` also runs DAgger on (a preset with dagger rounds)
    teleop_view: Callable | None = None
    teleop_keys: tuple = ()
    showcase_row: str | None = None  # the row whose shipped policy `beacon demo` shows

    def k(self, k):
        """The k env_config takes ("0:1" -> (0.0, 1.0)); a task without one takes none."""
        if self.parse_k is None:
            if k is not None:
                raise UserError(
                    f"k (the initial-estimate noise scale) is a stalk setting; the {self.name} takes none, got {k!r}"
                )
            return None
        return self.parse_k(k)

    def recorded_k(self, k) -> str | None:
        """The k a dataset's manifest records."""
        return None if self.parse_k is None else (k or self.default_k)

    def recording_settings(self, **given) -> dict:
        """The recording settings of this task, checked: the given ones it takes (None: its default), in the
        order of `settings`; the others are dropped."""
        settings = {n: default if given.get(n) is None else given[n] for n, default in self.settings.items()}
        self.check_settings(settings)
        return settings

    def unused_settings(self, **given) -> list[str]:
        """The names of given (not None) recording settings this task takes none of."""
        return [name for name, value in given.items() if value is not None and name not in self.settings]

    def rows(self) -> tuple[RowSpec, ...]:
        """Its registered rows, in registration order (its own, then those register_row added)."""
        return tuple(r for r in ROWS.values() if r.domain == self.name)

    def record_keys(self) -> tuple:
        """Keys at t that each recorded step holds (besides "action" and the ("next", ...) outcomes)."""
        keys = []
        for row in self.rows():
            keys += [*row.train_keys, *(row.eval_keys or ()), *row.window_keys]
        return tuple(dict.fromkeys([*keys, *self.extra_keys]))

    def record_next_keys(self) -> tuple:
        """("next", ...) entries each recorded step holds: the outcomes and the task's extra ones."""
        return (*OUTCOME_KEYS, *self.extra_next_keys)

    def make_recording_env(self, num_envs: int, config, seed, filter_seed=0, device=None, **settings):
        """The batched recording stack on `device` (None: torch's default), ending with the belief transforms of
        the rows that bring their own (RowSpec.transforms); `settings`: recording_settings."""
        settings = self.recording_settings(**settings)
        env = self.recording_stack(num_envs, config, seed, filter_seed, device=device, **settings)
        for row in self.rows():
            for transform in row.transforms(config) if row.transforms is not None else ():
                env.append_transform(transform)
        return env

    def make_demonstrator(self, name: str, config, seed: int = 0):
        """Demonstrator `name` for an env built from `config`, seeded where it draws anything."""
        return _make(self.demonstrators, "demonstrator", self.name, name, config, seed)

    def make_scripted_policy(self, name: str, config, seed: int = 0):
        """Scripted policy `name` (no demonstrations: baselines and probes) for an env built from `config`."""
        return _make(self.scripted_policies, "scripted policy", self.name, name, config, seed)


def _make(registry: dict, kind: str, task: str, name: str, config, seed: int):
    if name not in registry:
        raise UserError(f"no {kind} {name!r} for domain {task!r}; known: {', '.join(sorted(registry)) or 'none'}")
    return registry[name](config, seed)


TASKS: dict[str, Task] = {}
ROWS: dict[str, RowSpec] = {}
DEMO_SETS: dict[str, DemoSet] = {}


def register_task(task: Task) -> Task:
    """Make `task`, its rows and demonstration sets known by name (to get_task, get_row and the commands)."""
    if task.name in TASKS:
        raise ValueError(f"a task named {task.name!r} is already registered")
    clashes = sorted({r.name for r in task.own_rows} & set(ROWS)) + sorted(set(task.demo_sets) & set(DEMO_SETS))
    if clashes:
        raise ValueError(f"task {task.name!r}: rows or demonstration sets already registered: {clashes}")
    for name, demo_set in task.demo_sets.items():
        unknown = sorted(set(demo_set.settings) - set(task.settings))
        if unknown:
            raise ValueError(f"demonstration set {name!r}: task {task.name!r} takes no recording settings {unknown}")
        task.recording_settings(**demo_set.settings)  # a bad value fails here
    TASKS[task.name] = task
    DEMO_SETS.update(task.demo_sets)
    for row in task.own_rows:
        register_row(row)
    return task


def unregister_task(name: str) -> None:
    """Forget task `name` with its rows and demonstration sets."""
    task = TASKS.pop(name)
    for row in [r for r in ROWS.values() if r.domain == name]:
        del ROWS[row.name]
    for demo_set in task.demo_sets:
        del DEMO_SETS[demo_set]


def register_row(row: RowSpec) -> RowSpec:
    """Add a row to its registered task (row.domain); its demonstrations are the task's (a set of DEMO_SETS)."""
    if row.domain not in TASKS:
        raise ValueError(f"row {row.name!r}: no task {row.domain!r} is registered")
    if row.name in ROWS:
        raise ValueError(f"a row named {row.name!r} is already registered")
    if row.demos not in DEMO_SETS:
        raise ValueError(f"row {row.name!r}: unknown demonstration set {row.demos!r}")
    ROWS[row.name] = row
    return row


def unregister_row(name: str) -> None:
    del ROWS[name]


def task_names() -> tuple[str, ...]:
    return tuple(TASKS)


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise UserError(f"unknown domain {name!r}; choose one of {', '.join(TASKS)}")
    return TASKS[name]


def task_rows(name: str) -> tuple[str, ...]:
    """The names of the rows of task `name`, in registration order."""
    return tuple(r.name for r in get_task(name).rows())


def get_row(name: str) -> RowSpec:
    if name not in ROWS:
        raise UserError(f"unknown row {name!r}; known rows: {', '.join(ROWS)}")
    return ROWS[name]
