"""The latched door task (Table 2): its rows, demonstration set and env stack.

Recording stack: LatchedDoorEnv + InitTracker + DoorTactile + DoorAttemptHistory +
CategoricalBelief + DoorEvents (REPLAN_EVENT_KEY, which a policy that re-plans on events reads). Feature groups (keys, size with the defaults n_bins = 12, window = 4):
  P  "proprio"                        4   end-effector x, y (cm), wrist angle (deg), gripper closed
  T  "tactile"                        6   o_H, o_D, attempt_H, attempt_D, holds latch, holds handle
  H  "attempt_history"     6 window + 1   last attempts and outcomes with latch/handle angles,
     "latch_angle"                         then the angle the latch was last set to (deg)
  B  "belief"                  2 n_bins   latch then handle histogram (CategoricalBelief)
  O  ("truth","thresholds")           2   the hidden signed thresholds (deg): the oracle
A row is named by its groups: P 4, PTH 35, PTHB 59 (BEACON), PTHBO 61, PTHO 37 numbers.

The history holds the latch's set angle besides the attempts: the latch keeps the angle the robot
turned it to, so it is the robot's own record of the interaction, not hidden state. Without it,
"go to the latch" and "go to the handle" look the same to every row until the first handle attempt
(the attempts record the latch angle only when the handle is tried); the handle needs no such entry,
since it springs back to 0 when released. P stays the paper's proprioception-only baseline.
Door rows re-plan on events (a grasp change, an attempt outcome: DoorEvents), so a chunk never
carries an attempt on past the outcome that the belief has already taken in (docs/door_levers.md).
"""

from __future__ import annotations

from torchrl.envs import Compose, InitTracker, TransformedEnv

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.tasks.row_spec import DemoSet, RowSpec
from beacon_rl.transforms.categorical_belief import CategoricalBelief
from beacon_rl.transforms.contact_events import REPLAN_EVENT_KEY  # a task attribute: tasks.eval_stack reads it
from beacon_rl.transforms.door_features import EVENT_SIZE, DoorAttemptHistory, DoorEvents, DoorTactile

# the keys of each feature group, in the order they enter the observation
GROUP_KEYS = {
    "P": ("proprio",),
    "T": ("tactile",),
    "H": ("attempt_history", "latch_angle"),
    "B": ("belief",),
    "O": (("truth", "thresholds"),),
}
# the door rows' policy settings over DiffusionPolicyConfig's defaults
POLICY_DEFAULTS = {"replan_on_events": True}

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
    """The row whose inputs are the groups its name spells (e.g. "PTHB"); rows with O learn from the oracle."""
    unknown = sorted(set(name) - set(GROUP_KEYS))
    if unknown:
        raise ValueError(f"door row {name!r}: unknown feature groups {unknown}; known: {''.join(GROUP_KEYS)}")
    demos = "door_oracle" if "O" in name else "door_belief"
    keys = tuple(key for group in name for key in GROUP_KEYS[group])
    return RowSpec(name, "door", keys, demos, label, paper or {}, policy_defaults=POLICY_DEFAULTS)


ROWS = tuple(make_row(name, label, paper) for name, (label, paper) in _PAPER.items())

EXTRA_KEYS = ("grasp", "latch_angle", "handle_angle", ("belief_info", "entropy"))
EXTRA_NEXT_KEYS = ()
# the DART sigma of the demonstrations by default (docs/door_levers.md: 0.1 helped every PTHB row measured)
ACTION_NOISE = 0.1


def observation_size(row: str, n_bins: int = 12, window: int = 4) -> int:
    """Length of the row's "observation" vector."""
    sizes = {"P": 4, "T": 6, "H": EVENT_SIZE * window + 1, "B": 2 * n_bins, "O": 2}
    return sum(sizes[group] for group in row)


def env_config() -> LatchedDoorConfig:
    return LatchedDoorConfig()


def belief_transforms(epsilon: float, n_bins: int = 12, window: int = 4) -> list:
    """The T, H and B feature groups (P and O come from the env itself)."""
    return [DoorTactile(), DoorAttemptHistory(window), CategoricalBelief(n_bins, epsilon)]


def make_recording_env(
    num_envs: int, config: LatchedDoorConfig, seed: int, n_bins: int = 12, window: int = 4, device=None
):
    """The batched recording stack (see the module docstring) on `device` (None: torch's default)."""
    base = LatchedDoorEnv(config, num_envs=num_envs, seed=seed, device=device)
    transforms = [InitTracker(), *belief_transforms(config.epsilon, n_bins, window), DoorEvents(REPLAN_EVENT_KEY)]
    return TransformedEnv(base, Compose(*transforms))
