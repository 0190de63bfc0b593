"""A scripted belief-reading probe of the latched door, batched, for showing the histogram belief at work.

The probe turns the latch to 95 degrees in the direction its latch belief favours, then
turns the handle the way the handle belief favours while pulling; a failed handle turn
flips the latch belief (o_H = 0), a failed pull at full turn flips the handle belief
(o_D = 0), and the probe follows. `beacon demo --probe --domain door` runs it
(experiments/filter_probe.py).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from beacon_rl.envs.latched_door import HANDLE, LATCH, NONE, LatchedDoorConfig

FULL_TURN = 95.0  # past every threshold (<= 90) and inside the part limit
COMMIT = 0.1  # the handle turns back once its current side has less than this probability


class DoorProbe:
    """Stateless batched probe: its next action follows from the observation and the belief."""

    def __init__(self, config: LatchedDoorConfig, n_bins: int):
        self.config, self.half = config, n_bins // 2
        self.latch_xy = torch.tensor(config.latch_pos)
        self.handle_xy = torch.tensor(config.handle_pos)

    def directions(self, belief: torch.Tensor, handle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signs (+1 CCW / -1 CW) to turn the latch and the handle, [B] each.

        The latch goes the more probable way. The handle keeps the way it is already turned
        until that side drops below COMMIT: failed pulls at small angles only rule out the
        small thresholds of that side, which would otherwise flip a greedy choice half way.
        """
        h = self.half
        p_ccw_latch = belief[:, h : 2 * h].sum(-1)
        p_ccw_handle = belief[:, 3 * h :].sum(-1)
        sign = lambda p: torch.where(p >= 0.5 - 1e-4, 1.0, -1.0)  # noqa: E731  (a tie, up to rounding, turns CCW)
        side = torch.sign(handle)
        p_side = torch.where(side > 0, p_ccw_handle, 1.0 - p_ccw_handle)
        handle_dir = torch.where((side != 0) & (p_side > COMMIT), side, sign(p_ccw_handle))
        return sign(p_ccw_latch), handle_dir

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        c = self.config
        ee, closed = td["proprio"][:, :2], td["proprio"][:, 3] > 0.5
        held = td["grasp"][:, 0]
        latch, handle = td["latch_angle"][:, 0], td["handle_angle"][:, 0]
        dir_latch, dir_handle = self.directions(td["belief"], handle)
        latch_target, handle_target = FULL_TURN * dir_latch, FULL_TURN * dir_handle

        latch_set = (latch - latch_target).abs() < 0.5
        goal = torch.where(latch_set, HANDLE, LATCH)
        goal_xy = torch.where((goal == LATCH)[:, None], self.latch_xy, self.handle_xy)
        at_goal = (goal_xy - ee).norm(dim=-1) <= 0.5 * c.grasp_radius
        holding_goal = held == goal

        move = (goal_xy - ee).clamp(-c.max_move, c.max_move) * (~holding_goal)[:, None]
        closed_on_nothing = closed & (held == NONE)
        grip = torch.where(holding_goal | (at_goal & ~closed_on_nothing), 1.0, -1.0)
        turn_to = torch.where(goal == LATCH, latch_target - latch, handle_target - handle)
        dpsi = (turn_to * holding_goal).clamp(-c.max_rotation, c.max_rotation)
        pull = ((held == HANDLE) & (handle * dir_handle >= c.threshold_min)).float()
        td.set("action", torch.cat((move, dpsi[:, None], grip[:, None], pull[:, None]), dim=-1))
        return td
