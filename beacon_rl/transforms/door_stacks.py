"""Table 2's five input sets as named transform stacks, each writing one float "observation".

Feature groups (key, size with the defaults n_bins = 12, window = 4):
  P  "proprio"                 4   end-effector x, y (cm), wrist angle (deg), gripper closed
  T  "tactile"                 6   o_H, o_D, attempt_H, attempt_D, holds latch, holds handle
  H  "attempt_history"  6 window   last attempts and outcomes with latch/handle angles
  B  "belief"           2 n_bins   latch then handle histogram (CategoricalBelief)
  O  ("truth","thresholds")    2   the hidden signed thresholds (deg): the oracle

Rows and their observation sizes (defaults): P 4, PTH 34, PTHB 58 (BEACON), PTHBO 60, PTHO 36.
Swapping rows changes only this transform list, never the env or the policy code.
"""

from __future__ import annotations

from torchrl.envs import CatTensors, Compose, TransformedEnv

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.transforms.categorical_belief import CategoricalBelief
from beacon_rl.transforms.door_features import EVENT_SIZE, DoorAttemptHistory, DoorTactile

DOOR_ROWS = ("P", "PTH", "PTHB", "PTHBO", "PTHO")
_KEYS = {"P": "proprio", "T": "tactile", "H": "attempt_history", "B": "belief", "O": ("truth", "thresholds")}


def _check_row(row: str) -> None:
    if row not in DOOR_ROWS:
        raise ValueError(f"unknown door row {row!r}; the Table 2 rows are {', '.join(DOOR_ROWS)}")


def door_row_observation_size(row: str, n_bins: int = 12, window: int = 4) -> int:
    """Length of the row's "observation" vector."""
    _check_row(row)
    sizes = {"P": 4, "T": 6, "H": EVENT_SIZE * window, "B": 2 * n_bins, "O": 2}
    return sum(sizes[group] for group in row)


def door_row_transforms(row: str, epsilon: float = 0.1, n_bins: int = 12, window: int = 4) -> Compose:
    """The feature transforms of one Table 2 row followed by their concatenation into "observation".

    `epsilon` is the belief's slip probability: pass the env config's epsilon.
    """
    _check_row(row)
    features = []
    if "T" in row:
        features.append(DoorTactile())
    if "H" in row:
        features.append(DoorAttemptHistory(window))
    if "B" in row:
        features.append(CategoricalBelief(n_bins, epsilon))
    concat = CatTensors([_KEYS[group] for group in row], out_key="observation", del_keys=False, sort=False)
    return Compose(*features, concat)


def make_door_row_env(
    row: str, num_envs: int = 1, config: LatchedDoorConfig | None = None, seed: int | None = None, **row_kwargs
) -> TransformedEnv:
    """A batched latched door with one row's observation stack on top."""
    config = config or LatchedDoorConfig()
    env = LatchedDoorEnv(num_envs, config, seed=seed)
    return TransformedEnv(env, door_row_transforms(row, epsilon=config.epsilon, **row_kwargs))
