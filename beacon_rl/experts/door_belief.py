"""A scripted door demonstrator that reads the categorical belief, as the paper's operator read the GUI.

Per env it commits to a turning direction for the latch and one for the handle (a seeded
coin at a tie, e.g. the uniform belief at reset) and keeps it until the belief makes the
other direction more likely. It turns the latch in its direction `margin` degrees past the
belief mass there (the outer edge of the farthest bin with mass), moves to the handle,
turns it the same way past the handle belief, then pulls until the door opens.

Margins, so that a policy that drifts a little meets states the demonstrations show: it
turns `margin` degrees past the cover angle and pulls as soon as the held handle is past
the cover angle. (A gripper closed on nothing is reopened, a wrong part released.) Like a
human operator, it does not follow one fixed plan: in a seeded `handle_first` share of the
episodes it first tries the handle (one attempt, in its seeded direction) before the latch,
so proprioception alone does not tell which part comes next.

Failures are evidence, and the belief already weighs them: a failed handle turn lowers
the latch direction's mass (eps-weighted, slips happen), a failed pull the handle
direction's. One failure makes the other direction more likely, so the expert switches;
a slip shows up as a second failure on the other side, which restores the tie, and the
expert then retries where it is. Everything is a batched torch expression over [B]; the
only per-env state is the two committed directions and the pending handle try, carried in the
TensorDict under ("expert", "latch_dir" | "handle_dir" | "try_handle") (policy_state.py) and redrawn
where "is_init" is set.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded

from beacon_rl.envs.latched_door import HANDLE, LATCH, NONE, LatchedDoorConfig
from beacon_rl.experts.policy_state import PolicyState

_TIE = 1e-4  # probabilities this close count as equal (the uniform belief, up to rounding)
_MASS = 1e-3  # a bin with less probability than this is ignored when choosing how far to turn


class BeliefDoorExpert(PolicyState, TensorDictModuleBase):
    """Batched belief-following door demonstrator writing "action" [B, 5] = (dx, dy, dpsi, grip, pull).

    Reads "proprio", "grasp", "latch_angle", "handle_angle", "attempt_H", "belief" (CategoricalBelief
    with `n_bins` bins over the config's threshold range), "is_init" (InitTracker) and its state
    (+1 CCW / -1 CW per part, 1 while the handle try before the latch is pending; see
    `make_tensordict_primer`). `margin`: degrees turned past the belief's cover; `handle_first`: the
    probability of one handle try before the latch (a seeded coin per episode).
    """

    state_spec = {
        "latch_dir": Unbounded(shape=()),
        "handle_dir": Unbounded(shape=()),
        "try_handle": Unbounded(shape=()),
    }

    def __init__(
        self,
        config: LatchedDoorConfig | None = None,
        n_bins: int = 12,
        seed: int = 0,
        margin: float = 5.0,
        handle_first: float = 0.5,
    ):
        super().__init__()
        if isinstance(n_bins, bool) or not isinstance(n_bins, int) or n_bins < 2 or n_bins % 2:
            raise ValueError(f"n_bins must be an even integer >= 2, got {n_bins!r}")
        self.config = config or LatchedDoorConfig()
        if not 0.0 <= margin <= self.config.part_limit - self.config.threshold_max:
            raise ValueError(f"margin must be in [0, part_limit - threshold_max], got {margin}")
        if not 0.0 <= handle_first <= 1.0:
            raise ValueError(f"handle_first is a probability, got {handle_first}")
        self.margin, self.handle_first = float(margin), float(handle_first)
        in_keys = ["proprio", "grasp", "latch_angle", "handle_angle", "attempt_H", "belief", "is_init"]
        self.in_keys = [*in_keys, *self.state_keys]
        self.out_keys = ["action", *self.next_state_keys]
        self.half = n_bins // 2
        c = self.config
        # outer edge (largest magnitude) of each bin of one direction, nearest bin first
        self.register_buffer("outer_edges", torch.linspace(c.threshold_min, c.threshold_max, self.half + 1)[1:])
        self.register_buffer("latch_xy", torch.tensor(c.latch_pos))
        self.register_buffer("handle_xy", torch.tensor(c.handle_pos))
        self.generator = torch.Generator().manual_seed(seed)

    # ---------------------------------------------------------------- belief reading
    def _commit(self, current: torch.Tensor, p_ccw: torch.Tensor) -> torch.Tensor:
        """Keep each env's direction unless the other one is more likely (beyond a tie)."""
        return torch.where(p_ccw > 0.5 + _TIE, 1.0, torch.where(p_ccw < 0.5 - _TIE, -1.0, current))

    def cover(self, part_belief: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
        """[B] magnitude to turn a part in `direction` so every bin with mass there is passed."""
        h = self.half
        # bins are ordered by signed value: CW far..near, then CCW near..far
        side = torch.where(direction[:, None] > 0, part_belief[:, h:], part_belief[:, :h].flip(-1))
        edges = torch.where(side > _MASS, self.outer_edges, torch.zeros_like(side))
        return edges.amax(-1).where(edges.amax(-1) > 0, torch.full_like(direction, self.config.threshold_max))

    def _state(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The committed (latch, handle) directions [B] and the pending handle try [B] at t: seeded coins
        where an episode starts; a handle attempt clears the try."""
        is_init = tensordict.get("is_init").reshape(-1)
        state = self.read_state(tensordict, is_init)
        coins = self.draw_uniform(tensordict, 3, stream=0).T.to(is_init.device)
        latch_dir = torch.where(is_init, torch.where(coins[0] < 0.5, 1.0, -1.0), state["latch_dir"])
        handle_dir = torch.where(is_init, torch.where(coins[1] < 0.5, 1.0, -1.0), state["handle_dir"])
        try_handle = torch.where(is_init, coins[2] < self.handle_first, state["try_handle"] > 0.5)
        return latch_dir, handle_dir, try_handle & ~tensordict.get("attempt_H").reshape(-1)

    # ---------------------------------------------------------------- the policy
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        c, h = self.config, self.half
        latch_dir, handle_dir, try_handle = self._state(tensordict)
        proprio, held = tensordict.get("proprio"), tensordict.get("grasp")[:, 0]
        ee, closed = proprio[:, :2], proprio[:, 3] > 0.5
        latch, handle = tensordict.get("latch_angle")[:, 0], tensordict.get("handle_angle")[:, 0]
        belief = tensordict.get("belief")
        latch_belief, handle_belief = belief[:, : 2 * h], belief[:, 2 * h :]
        latch_dir = self._commit(latch_dir, latch_belief[:, h:].sum(-1))
        handle_dir = self._commit(handle_dir, handle_belief[:, h:].sum(-1))
        self.write_state(
            tensordict, {"latch_dir": latch_dir, "handle_dir": handle_dir, "try_handle": try_handle.float()}
        )
        latch_target = latch_dir * (self.cover(latch_belief, latch_dir) + self.margin)
        handle_cover = self.cover(handle_belief, handle_dir)

        latch_set = latch * latch_dir >= latch_target * latch_dir - 1e-3
        goal = torch.where(latch_set | try_handle, HANDLE, LATCH)
        goal_xy = torch.where((goal == LATCH)[:, None], self.latch_xy, self.handle_xy)
        holding_goal = held == goal
        free = held == NONE
        # close once on the part (a step lands on it from within max_move), not as soon as it is in reach:
        # closing at first reach puts the demonstrations' grasps at the 2 cm radius itself (measured:
        # median 2.0 cm), where an imitating policy closes on nothing half the time
        near = (goal_xy - ee).norm(dim=-1) <= 0.5 * c.grasp_radius
        grasp_now = free & ~closed & near  # closing now grasps the goal part
        grip = torch.where(holding_goal | grasp_now, 1.0, -1.0)  # otherwise open: release the other part / reopen
        move = (goal_xy - ee).clamp(-c.max_move, c.max_move) * (~holding_goal & ~grasp_now)[:, None]

        # the latch turns by any amount; a handle turn must be an attempt (|dpsi| >= rotation_attempt)
        handle_to_go = handle_cover + self.margin - handle * handle_dir
        handle_turn = handle_dir * handle_to_go.clamp(c.rotation_attempt, c.max_rotation) * (handle_to_go > 1e-3)
        latch_turn = (latch_target - latch).clamp(-c.max_rotation, c.max_rotation)
        dpsi = torch.where(goal == LATCH, latch_turn, handle_turn) * holding_goal
        past_cover = handle * handle_dir >= handle_cover - 1e-3
        pull = (holding_goal & (goal == HANDLE) & ~try_handle & past_cover).float()
        tensordict.set("action", torch.stack((move[:, 0], move[:, 1], dpsi, grip, pull), dim=-1))
        return tensordict
