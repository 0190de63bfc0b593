"""Table 2 rows as transform stacks: specs, documented sizes, layout, the attempt history."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from beacon_rl.envs.latched_door import LatchedDoorConfig
from beacon_rl.tasks import DOOR_ROWS, door, get_row
from beacon_rl.tasks.eval_stack import make_row_env
from beacon_rl.transforms.door_features import DoorAttemptHistory

DOCUMENTED = {"P": 4, "PTH": 35, "PTHB": 59, "PTHBO": 61, "PTHO": 37}
CONFIG = LatchedDoorConfig()


def make_door_row_env(row, batch=1, seed=0):
    return make_row_env(get_row(row), batch, CONFIG, seed)


@pytest.mark.parametrize("row", DOOR_ROWS)
@pytest.mark.parametrize("batch", [1, 4])
def test_row_passes_specs_with_documented_size(row, batch):
    env = make_door_row_env(row, batch, seed=0)
    check_env_specs(env, seed=0)
    td = env.rollout(3)
    assert td["next", "observation"].shape == (batch, 3, DOCUMENTED[row]) == (batch, 3, door.observation_size(row))
    assert td["next", "observation"].dtype == torch.float32


def test_sizes_follow_bins_and_window():
    assert door.observation_size("PTHB", n_bins=8, window=2) == 4 + 6 + (12 + 1) + 16
    td = door.make_recording_env(2, CONFIG, 0, n_bins=8, window=2).reset()
    assert td["belief"].shape == (2, 16) and td["attempt_history"].shape == (2, 12)


def test_observation_layout_is_the_row_order():
    env = make_door_row_env("PTHBO", 3, seed=0)
    td = env.rollout(4)["next"]
    obs = td["observation"]
    torch.testing.assert_close(obs[..., :4], td["proprio"])
    torch.testing.assert_close(obs[..., 4:10], td["tactile"])
    torch.testing.assert_close(obs[..., 10:34], td["attempt_history"])
    torch.testing.assert_close(obs[..., 34:35], td["latch_angle"])
    torch.testing.assert_close(obs[..., 35:59], td["belief"])
    torch.testing.assert_close(obs[..., 59:], td["truth", "thresholds"])
    p_only = make_door_row_env("P", 3, seed=0).reset()
    assert torch.equal(p_only["observation"], p_only["proprio"])


def _step(env, td, dx=0.0, dy=0.0, dpsi=0.0, grip=-1.0, pull=0.0):
    B = env.batch_size[0]
    action = torch.tensor([dx, dy, dpsi, grip, pull]).expand(B, 5).clone()
    return env.step(td.set("action", action))["next"]


def test_tactile_and_history_record_attempts_only():
    env = door.make_recording_env(2, CONFIG, 0, window=2)
    td = env.reset()
    base = env.base_env
    base.ee = torch.tensor(CONFIG.handle_pos).expand(2, 2).clone()  # start at the handle
    base.latch_angle = base.thresholds[:, 0].sign() * torch.tensor([95.0, 0.0])  # env 0 unlocked
    td = _step(env, td, grip=1.0)  # grasp: no attempt, nothing recorded
    assert td["tactile"][:, 4:].tolist() == [[0.0, 1.0], [0.0, 1.0]]
    assert (td["attempt_history"] == 0).all()
    td = _step(env, td, dpsi=5.0, grip=1.0, pull=1.0)  # handle turn + pull
    latch = base.latch_angle
    first = torch.stack(
        [torch.tensor([1.0, 1.0, 1.0, 0.0, latch[0], 5.0]), torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])]
    )
    torch.testing.assert_close(td["attempt_history"][:, :6], first)
    torch.testing.assert_close(td["tactile"][:, :4], first[:, [1, 3, 0, 2]])
    td = _step(env, td, grip=1.0)  # no attempt: the window does not move
    torch.testing.assert_close(td["attempt_history"][:, :6], first)
    assert (td["tactile"][:, :4] == 0).all()
    td = _step(env, td, grip=1.0, pull=1.0)  # a pull only: shifts the window
    torch.testing.assert_close(td["attempt_history"][:, 6:], first)
    assert td["attempt_history"][:, 2].tolist() == [1.0, 1.0] and td["attempt_history"][:, 0].tolist() == [0.0, 0.0]
    td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    assert (td["attempt_history"][0] == 0).all() and (td["attempt_history"][1] != 0).any()


def test_bad_row_and_window_are_clear_errors():
    with pytest.raises(ValueError, match="PTHB"):
        make_door_row_env("PB")
    with pytest.raises(ValueError, match="window"):
        DoorAttemptHistory(0)


def test_replan_event_marks_grasp_changes_and_attempts():
    env = door.make_recording_env(2, CONFIG, 0)
    td = env.reset()
    assert not td["replan_event"].any()
    env.base_env.ee = torch.tensor([CONFIG.handle_pos, (-12.0, 0.0)])  # env 0 at the handle, env 1 far away
    events = []
    for action in ({"grip": 1.0}, {"grip": 1.0}, {"dpsi": 5.0, "grip": 1.0}, {"grip": 1.0, "pull": 1.0}, {}):
        td = _step(env, td, **action)
        events.append(td["replan_event"][:, 0].tolist())
    # grasp (env 1 closes on nothing: no change), hold, handle turn, pull, release
    assert events == [[True, False], [False, False], [True, False], [True, False], [True, False]]


def test_history_ends_with_the_set_latch_angle_and_p_stays_proprioception():
    assert door.make_row("PTH").train_keys == ("proprio", "tactile", "attempt_history", "latch_angle")
    assert door.make_row("PTHO").demos == "door_oracle" and get_row("P").train_keys == ("proprio",)
    assert get_row("PTHB").demos == "door_belief"
    with pytest.raises(ValueError, match="unknown feature groups"):
        door.make_row("PTHX")
