"""What a named row of the paper's tables is: its inputs, its demonstrations, the paper's figures.

A row says which recorded keys form the policy's observation at training, which keys form
it at evaluation (they differ only for `privileged_on_init_estimate`), which demonstration
set trains it, and the paper's figures that results tables print beside ours. Demonstrations
record every key any row of a domain needs, so all rows of a domain train from the same folders.
A row may bring a belief of its own (`transforms`): the domain's recording stack then ends with them,
in recordings and evaluations alike, so a new belief is one row (tasks.register_row).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field


@dataclass(frozen=True)
class RowSpec:
    name: str
    domain: str
    train_keys: tuple
    demos: str  # the demonstration set: see the task's DEMO_SETS
    label: str  # how the paper's table names the row
    paper: dict = field(default_factory=dict)
    eval_keys: tuple | None = None  # None: the train keys
    window_keys: tuple = ()  # per-step keys the policy reads besides "observation" (particle clouds)
    condition: str = "observation_window"  # the policy's condition encoder (CONDITION_ENCODERS)
    condition_kwargs: dict = field(default_factory=dict)  # the encoder's settings
    trained_as: str | None = None  # a row whose trained policy this row evaluates instead of training its own
    policy_defaults: dict = field(default_factory=dict)  # the row's policy settings over the config's defaults
    transforms: Callable | None = None  # transforms(config) -> the row's own belief transforms (env transforms)

    @property
    def observation_keys_at_eval(self) -> tuple:
        return self.eval_keys if self.eval_keys is not None else self.train_keys


@dataclass(frozen=True)
class DemoSet:
    """A demonstration set: who records it, the stalk's k it is recorded at (None for the door), and the
    recording settings it takes over the task's defaults (Task.settings, e.g. the stalk filter's
    belief_filter): a checkpoint keeps them from the data's manifest, and its evaluations run them."""

    domain: str
    demonstrator: str
    k: str | None
    settings: Mapping = field(default_factory=dict)
