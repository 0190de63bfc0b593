"""The latched door task (Table 2): its rows, demonstration set and env stack.

Recording stack: LatchedDoorEnv + InitTracker + DoorTactile + DoorAttemptHistory +
CategoricalBelief + DoorEvents ("replan_event", which a policy that re-plans on events reads). Feature groups (key, size with the defaults n_bins = 12, window = 4):
  P  "proprio"                 4   end-effector x, y (cm), wrist angle (deg), gripper closed
  T  "tactile"                 6   o_H, o_D, attempt_H, attempt_D, holds latch, holds handle
  H  "attempt_history"  6 window   last attempts and outcomes with latch/handle angles
  B  "belief"           2 n_bins   latch then handle histogram (CategoricalBelief)
  O  ("truth","thresholds")    2   the hidden signed thresholds (deg): the oracle
  S  "latch_angle"             1   task progress: the angle the latch was set to (deg)
A row is named by its groups: P 4, PTH 34, PTHB 58 (BEACON), PTHBO 60, PTHO 36 numbers.

S is observable task progress, not hidden state: the latch holds the angle the robot set, so
a camera (or the robot's own record of its last latch turn) sees it. It tells "go to the
latch" from "go to the handle" before any handle attempt, which no other group does; the
handle needs no such entry, since it springs back to 0 when released and its tries are in H.
P stays the paper's proprioception-only baseline: S is a group of its own, e.g. "PTHBS".
"""

from __future__ import annotations

from torchrl.envs import Compose, InitTracker, TransformedEnv

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.tasks.row_spec import DemoSet, RowSpec
from beacon_rl.transforms.categorical_belief import CategoricalBelief
from beacon_rl.transforms.door_features import EVENT_SIZE, DoorAttemptHistory, DoorEvents, DoorTactile

FEATURE_KEYS = {
    "P": "proprio",
    "T": "tactile",
    "H": "attempt_history",
    "B": "belief",
    "O": ("truth", "thresholds"),
    "S": "latch_angle",
}

# the oracle rows (O) learn from a demonstrator that reads the thresholds, the others from the belief reader
DEMO_SETS = {"door_belief": DemoSet("door", "belief", None), "door_oracle": DemoSet("door", "oracle", None)}

_PAPER = {
    "P": ("DP (baseline)", {"SR": 30, "T_exec": 341, "dtheta_H": 0.1, "dtheta_L": 0.9, "N_grasp": 7.3}),
    "PTH": ("+ tactile, history", {"SR": 55, "T_exec": 254, "dtheta_H": 0.1, "dtheta_L": 0.1, "N_grasp": 3.5}),
    "PTHB": ("+ belief (BEACON)", {"SR": 85, "T_exec": 225, "dtheta_H": 0.1, "dtheta_L": 0.0, "N_grasp": 3.3}),
    "PTHBO": ("+ oracle", {"SR": 80, "T_exec": 191, "dtheta_H": 0.0, "dtheta_L": 0.2, "N_grasp": 2.3}),
    "PTHO": ("- belief (oracle)", {"SR": 80, "T_exec": 222, "dtheta_H": 0.0, "dtheta_L": 0.1, "N_grasp": 2.9}),
}


def make_row(name: str, label: str = "", paper: dict | None = None) -> RowSpec:
    """The row whose inputs are the groups its name spells (e.g. "PTHBS"); rows with O learn from the oracle."""
    unknown = sorted(set(name) - set(FEATURE_KEYS))
    if unknown:
        raise ValueError(f"door row {name!r}: unknown feature groups {unknown}; known: {''.join(FEATURE_KEYS)}")
    demos = "door_oracle" if "O" in name else "door_belief"
    return RowSpec(name, "door", tuple(FEATURE_KEYS[g] for g in name), demos, label, paper or {})


ROWS = tuple(make_row(name, label, paper) for name, (label, paper) in _PAPER.items())

REPLAN_EVENT_KEY = "replan_event"
EXTRA_KEYS = ("grasp", "latch_angle", "handle_angle", ("belief_info", "entropy"))
EXTRA_NEXT_KEYS = ()


def observation_size(row: str, n_bins: int = 12, window: int = 4) -> int:
    """Length of the row's "observation" vector."""
    sizes = {"P": 4, "T": 6, "H": EVENT_SIZE * window, "B": 2 * n_bins, "O": 2, "S": 1}
    return sum(sizes[group] for group in row)


def env_config() -> LatchedDoorConfig:
    return LatchedDoorConfig()


def belief_transforms(epsilon: float, n_bins: int = 12, window: int = 4) -> list:
    """The T, H and B feature groups (P and O come from the env itself)."""
    return [DoorTactile(), DoorAttemptHistory(window), CategoricalBelief(n_bins, epsilon)]


def make_recording_env(num_envs: int, config: LatchedDoorConfig, seed: int, n_bins: int = 12, window: int = 4):
    """The batched recording stack (see the module docstring)."""
    base = LatchedDoorEnv(config, num_envs=num_envs, seed=seed)
    transforms = [InitTracker(), *belief_transforms(config.epsilon, n_bins, window), DoorEvents(REPLAN_EVENT_KEY)]
    return TransformedEnv(base, Compose(*transforms))
