"""The named rows of the paper's Table 1 (stalk) and Table 2 (door).

A row says which recorded keys form the policy's observation at training, which keys form
it at evaluation (they differ only for `privileged_on_init_estimate`), which demonstration
set trains it, and the paper's figures that results tables print beside ours. Demonstrations
record every key any row needs, so all rows of a domain train from the same folders.
"""

from __future__ import annotations

from dataclasses import dataclass, field

GRIPPER, CONTACT = "gripper", "contact"
ESTIMATE, TRUTH, GAUSSIAN = ("prior", "estimate"), ("truth", "state"), "belief"
PARTICLES = (("particles", "states"), ("particles", "weights"))
DOOR_GROUPS = {"P": "proprio", "T": "tactile", "H": "attempt_history", "B": "belief", "O": ("truth", "thresholds")}


@dataclass(frozen=True)
class RowSpec:
    name: str
    domain: str
    train_keys: tuple
    demos: str  # the demonstration set: see DEMO_SETS
    label: str  # how the paper's table names the row
    paper: dict = field(default_factory=dict)
    eval_keys: tuple | None = None  # None: the train keys
    window_keys: tuple = ()  # per-step keys the policy reads besides "observation" (particle clouds)
    condition: str = "observation_window"  # the policy's condition encoder (CONDITION_ENCODERS)
    trained_as: str | None = None  # a row whose trained policy this row evaluates instead of training its own

    @property
    def observation_keys_at_eval(self) -> tuple:
        return self.eval_keys if self.eval_keys is not None else self.train_keys


# demonstration set -> (domain, demonstrator, k used when collecting)
DEMO_SETS = {
    "stalk_belief_mixed": ("stalk", "belief", "0:1"),
    "stalk_belief_k1": ("stalk", "belief", "1.0"),
    "stalk_privileged": ("stalk", "privileged", "1.0"),  # k only moves the start pose: match the k = 1 evaluation
    "door_belief": ("door", "belief", None),
}

_STALK = (
    RowSpec(
        "init_estimate",
        "stalk",
        (GRIPPER, CONTACT, ESTIMATE),
        "stalk_belief_mixed",
        "Init Est. -> Init Est. (6D)",
        {"SR": 20, "Ins": 50, "Steps": 278, "Dist": 4.3, "Align": 31.3},
    ),
    RowSpec(
        "belief_k1",
        "stalk",
        (GRIPPER, CONTACT, GAUSSIAN),
        "stalk_belief_k1",
        "Belief k=1.0 -> Belief (27D)",
        {"SR": 50, "Ins": 70, "Steps": 231, "Dist": 2.0, "Align": 18.0},
    ),
    RowSpec(
        "beacon",
        "stalk",
        (GRIPPER, CONTACT, GAUSSIAN),
        "stalk_belief_mixed",
        "Belief k in [0,1] (BEACON) -> Belief (27D)",
        {"SR": 80, "Ins": 100, "Steps": 139, "Dist": 1.4, "Align": 11.9},
    ),
    RowSpec(
        "belief_transformer",
        "stalk",
        (GRIPPER, CONTACT),
        "stalk_belief_mixed",
        "Belief (transformer) -> Belief (128D)",
        {"SR": 80, "Ins": 90, "Steps": 137, "Dist": 2.3, "Align": 17.5},
        window_keys=PARTICLES,
        condition="particle_set",
    ),
    RowSpec(
        "privileged",
        "stalk",
        (GRIPPER, CONTACT, TRUTH),
        "stalk_privileged",
        "Privileged -> Privileged (6D)",
        {"SR": 100, "Ins": 100, "Steps": 73, "Dist": 1.2, "Align": 4.1},
    ),
    RowSpec(
        "privileged_on_init_estimate",
        "stalk",
        (GRIPPER, CONTACT, TRUTH),
        "stalk_privileged",
        "Privileged -> Init Est. (6D)",
        {"SR": 30, "Ins": 80, "Steps": 146, "Dist": 2.9, "Align": 26.7},
        eval_keys=(GRIPPER, CONTACT, ESTIMATE),
        trained_as="privileged",
    ),
)

_DOOR_PAPER = {
    "P": ("DP (baseline)", {"SR": 30, "T_exec": 341, "dtheta_H": 0.1, "dtheta_L": 0.9, "N_grasp": 7.3}),
    "PTH": ("+ tactile, history", {"SR": 55, "T_exec": 254, "dtheta_H": 0.1, "dtheta_L": 0.1, "N_grasp": 3.5}),
    "PTHB": ("+ belief (BEACON)", {"SR": 85, "T_exec": 225, "dtheta_H": 0.1, "dtheta_L": 0.0, "N_grasp": 3.3}),
    "PTHBO": ("+ oracle", {"SR": 80, "T_exec": 191, "dtheta_H": 0.0, "dtheta_L": 0.2, "N_grasp": 2.3}),
    "PTHO": ("- belief (oracle)", {"SR": 80, "T_exec": 222, "dtheta_H": 0.0, "dtheta_L": 0.1, "N_grasp": 2.9}),
}
_DOOR = tuple(
    RowSpec(name, "door", tuple(DOOR_GROUPS[g] for g in name), "door_belief", label, paper)
    for name, (label, paper) in _DOOR_PAPER.items()
)

ROWS = {row.name: row for row in (*_STALK, *_DOOR)}
STALK_ROWS = tuple(r.name for r in _STALK)
DOOR_ROWS = tuple(r.name for r in _DOOR)


def get_row(name: str) -> RowSpec:
    if name not in ROWS:
        raise ValueError(f"unknown row {name!r}; known rows: {', '.join(ROWS)}")
    return ROWS[name]
