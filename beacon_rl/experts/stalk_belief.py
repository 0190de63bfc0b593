"""The belief-reading stalk demonstrator: probes while the particle belief is wide, inserts once it is tight.

It reads the particle filter's ("particles", "states" | "weights") as the paper's operator
read the GUI. What decides success is the midpoint's position along the stalk axis (dist)
and the angle (align); a palm contact mostly reveals the depth, so a probe here is:
align with the belief mean's side normal, advance until a contact, back off a little and
slide along the axis both ways until each finger's inner side meets an end of the stalk
(the two ends give the midpoint), then retreat and re-align with the updated belief. The
probes' directions follow the belief, so each cycle approaches from a new angle. Once the
belief's std along the axis, across it (depth) and of phi are all under thresholds, or (demonstrator
`belief` only) when its step budget is spent, it commits: the straight insertion on the belief mean.
Demonstrator `belief_untimed` (UNTIMED_COMMIT) has no step budget, so its deploy is a function of the
belief a policy reads. The first slide's side is drawn per episode from the seed (both orders are
valid demonstrations).
The phase machine's per-env state is carried in the TensorDict under ("expert", ...) (policy_state.py).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded

from beacon_rl.envs.geometry import capsule_gripper_distance, gripper_segments, rotate, stalk_angle
from beacon_rl.envs.stalk_align import StalkAlignConfig
from beacon_rl.experts.policy_state import STATE, PolicyState
from beacon_rl.experts.stalk_control import (
    PRE_APPROACH_CLEARANCE,
    contact_label,
    episode_starts,
    facing_frame,
    gripper_pose,
    insertion_action,
    move_towards,
    pose_on_line,
    wrap_angle,
)

STATES_KEY, WEIGHTS_KEY = ("particles", "states"), ("particles", "weights")

# the commit rule of `belief_untimed`: the belief's thresholds alone, the angle's loosened from 4 to 8 deg so that
# short, thick stalks (whose angle the probes barely reveal) still commit; no step budget (docs/design.md)
UNTIMED_COMMIT = {"commit_after": None, "max_std_phi_deg": 8.0}

ALIGN, ADVANCE, BACKOFF, SLIDE, RETREAT, COMMIT = range(6)  # phases
PALM_SLIDE, TIP_LEFT, TILT_POS, TIP_RIGHT, TILT_NEG = range(5)  # probe kinds
ANGLE_PROBES = torch.tensor([TIP_LEFT, TILT_POS, TIP_RIGHT, TILT_NEG])  # cycled while phi is the widest


def belief_moments(states: torch.Tensor, weights: torch.Tensor) -> dict[str, torch.Tensor]:
    """Weighted mean and spreads [B] of particles states [B, N, 6], weights [B, N], in the stalk's own frame.

    centre [B, 2]; phi: circular mean of the axis angle (on the double angle); radius;
    std_along / std_across: std of the midpoint along / across the mean axis; std_phi: of the
    angle deviation from the mean, wrapped to (-pi/2, pi/2]; and per particle [B, N] the
    normalised weight `w` and the angle deviation `dev`.
    """
    w = weights / weights.sum(-1, keepdim=True)
    centre = (w[..., None] * states[..., :2]).sum(-2)
    double = (w[..., None] * states[..., 3:5]).sum(-2)
    phi = 0.5 * torch.atan2(double[:, 1], double[:, 0])
    axis = torch.stack((torch.cos(phi), torch.sin(phi)), dim=-1)
    rel = states[..., :2] - centre[:, None]
    along = (rel * axis[:, None]).sum(-1)
    across = rel[..., 1] * axis[:, None, 0] - rel[..., 0] * axis[:, None, 1]
    dev = 0.5 * wrap_angle(2 * (stalk_angle(states) - phi[:, None]))
    spread = lambda x: (w * x.square()).sum(-1).sqrt()  # noqa: E731
    return {
        "centre": centre,
        "phi": phi,
        "radius": (w * states[..., 5]).sum(-1),
        "length": (w * states[..., 2]).sum(-1),
        "std_along": spread(along),
        "std_across": spread(across),
        "std_phi": spread(dev),
        "w": w,
        "dev": dev,
    }


def mean_clearance(m: dict[str, torch.Tensor], pose: torch.Tensor, config: StalkAlignConfig) -> torch.Tensor:
    """Gap [B] between the gripper at pose [B, 3] and the surface of the belief-mean capsule (moments `m`)."""
    mean_state = torch.stack(
        (
            m["centre"][:, 0],
            m["centre"][:, 1],
            m["length"],
            torch.cos(2 * m["phi"]),
            torch.sin(2 * m["phi"]),
            m["radius"],
        ),
        -1,
    )
    return capsule_gripper_distance(mean_state, gripper_segments(pose, config.gripper)).amin(-1) - m["radius"]


class BeliefStalkExpert(PolicyState, TensorDictModuleBase):
    """Batched probing-then-inserting policy; writes "action" [B, 4].

    Per-env state (`state_spec`: phase, committed flag, slide side, direction, legs and travel,
    retreat steps, own step count, probe kind and count, the aimed particle) is read from and
    written to the TensorDict, and re-initialised on the rows where "is_init" is set. Thresholds: commit when
    std_along < `max_std_along` cm, std_across < `max_std_depth` cm and std_phi <
    `max_std_phi_deg`, chosen well inside the success thresholds (1.5 cm, 15 deg) so that a
    2-3 sigma error still succeeds; `commit_after` steps force a commit on the mean (None: never,
    so a policy that cannot see the step count is not asked to imitate a commit it triggers; UNTIMED_COMMIT).
    """

    def __init__(
        self,
        config: StalkAlignConfig,
        seed: int = 0,
        *,
        max_std_along: float = 0.4,
        max_std_depth: float = 1.0,
        max_std_phi_deg: float = 4.0,
        commit_after: int | None = 300,
        slide_limit: float = 7.0,
        backoff: float = 0.5,
        tip_offset: float = 1.0,
        tilt_deg: float = 45.0,
    ):
        super().__init__()
        if commit_after is not None and commit_after >= config.max_steps:
            raise ValueError(
                f"BeliefStalkExpert commit_after={commit_after} must be below the env's max_steps={config.max_steps}"
            )
        self.config = config
        self.seed = seed
        self.max_std_along, self.max_std_depth = max_std_along, max_std_depth
        self.max_std_phi = math.radians(max_std_phi_deg)
        self.commit_after, self.slide_limit, self.backoff = commit_after, slide_limit, backoff
        self.tip_offset, self.tilt = tip_offset, math.radians(tilt_deg)
        self.in_keys = ["gripper", "contact", "is_init", STATES_KEY, WEIGHTS_KEY, *self.state_keys]
        self.out_keys = ["action", *self.next_state_keys]
        self.generator = torch.Generator().manual_seed(seed)

    # ------------------------------------------------------------- state
    state_spec = {
        **{
            name: Unbounded(shape=(), dtype=torch.long)
            for name in ("phase", "legs", "retreat", "steps", "kind", "count")
        },
        "committed": Unbounded(shape=(), dtype=torch.bool),
        **{name: Unbounded(shape=()) for name in ("side", "dir", "travel")},
        "aim": Unbounded(shape=(6,)),
    }

    def _restart(self, tensordict: TensorDictBase, starts: torch.Tensor) -> dict[str, torch.Tensor]:
        """The state at t, re-initialised on the rows that start: zeros, a drawn slide side and first angle probe."""
        device = starts.device
        state = self.read_state(tensordict, starts)
        # drawn for every row, so the stream does not depend on which rows start
        u = self.draw_uniform(tensordict, 2, stream=0).to(device)
        side = torch.where(u[:, 0] < 0.5, -1.0, 1.0)
        first = (u[:, 1] * len(ANGLE_PROBES)).long().clamp(max=len(ANGLE_PROBES) - 1)
        fresh = {name: torch.zeros_like(value) for name, value in state.items()}
        fresh["side"], fresh["dir"], fresh["count"] = side, side, first
        return {k: torch.where(starts.view(-1, *[1] * (v.dim() - 1)), fresh[k], v) for k, v in state.items()}

    # ----------------------------------------------------------- labelling
    @staticmethod
    def _slide_progress(phase: torch.Tensor, direction: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """[B] cm an action moves along the slide leg's direction in the SLIDE phase (0 elsewhere)."""
        return (phase == SLIDE).to(action.dtype) * action[:, 1] * direction

    def follow_executed(self, tensordict: TensorDictBase, own: torch.Tensor, executed: torch.Tensor) -> None:
        """Make the state for t + 1 (written by forward, assuming its action `own` [B, 4] ran) follow the action
        that ran, `executed`: the slide leg's travel counts the executed move. The rest of the state follows
        the observations (contacts, the pose reached, the belief) or counts steps, whoever acts; rows whose
        executed action is its own keep the state bit for bit."""
        key = ("next", STATE, "travel")
        phase = tensordict.get(("next", STATE, "phase")).reshape(-1)
        direction = tensordict.get(("next", STATE, "dir")).reshape(-1)
        travel = tensordict.get(key).reshape(-1)
        own, executed = own.reshape(-1, 4), executed.reshape(-1, 4)
        followed = (
            travel - self._slide_progress(phase, direction, own) + self._slide_progress(phase, direction, executed)
        )
        same = (own[:, 1] == executed[:, 1]) | (phase != SLIDE)
        tensordict.set(key, torch.where(same, travel, followed).reshape(tensordict.get(key).shape))

    # ----------------------------------------------------------- forward
    def _probe_kind(self, m: dict[str, torch.Tensor], count: torch.Tensor) -> torch.Tensor:
        """Next probe [B]: while phi is the widest relative to its threshold, the next of ANGLE_PROBES
        (finger-tip touches at +-tip_offset along the axis, palm touches tilted by +-tilt); else a palm
        touch with slides (PALM_SLIDE), which finds the ends and so the midpoint."""
        phi_first = m["std_phi"] / self.max_std_phi >= m["std_along"] / self.max_std_along
        return torch.where(phi_first, ANGLE_PROBES.to(count.device)[count % len(ANGLE_PROBES)], PALM_SLIDE)

    def _draw_particle(self, tensordict: TensorDictBase, states: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """One particle [B, 6] per env drawn by weight (for every row, so the random stream is fixed), by
        inverting the weights' cumulative sum at a uniform draw."""
        cdf = (weights.double().clamp_min(0) + 1e-30).cumsum(-1)
        u = self.draw_uniform(tensordict, 1, stream=1).to(cdf) * cdf[:, -1:]
        index = torch.searchsorted(cdf, u).clamp(max=states.shape[1] - 1)
        return states.gather(1, index[..., None].expand(-1, -1, 6))[:, 0]

    def _probe_frame(self, kind, u, axis):
        """(u, axis, lateral, reach) [B] of a probe: the approach frame, rotated for tilted probes; the palm
        centre's offset along the axis; how far ahead of the palm the probing point lies."""
        c = self.config
        tilt = torch.where(kind == TILT_POS, self.tilt, torch.where(kind == TILT_NEG, -self.tilt, 0.0))
        cos, sin = torch.cos(tilt), torch.sin(tilt)
        u, axis = rotate(u, cos, sin), rotate(axis, cos, sin)
        half = c.gripper.palm_width / 2
        lateral = torch.where(kind == TIP_LEFT, self.tip_offset - half, 0.0)
        lateral = torch.where(kind == TIP_RIGHT, half - self.tip_offset, lateral)
        tip = (kind == TIP_LEFT) | (kind == TIP_RIGHT)
        return u, axis, lateral, torch.where(tip, c.gripper.finger_length, 0.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.config
        starts = episode_starts(tensordict)
        s = self._restart(tensordict, starts)
        pose = gripper_pose(tensordict.get("gripper").reshape(-1, 4))
        contact = contact_label(tensordict)
        states = tensordict.get(STATES_KEY).reshape(pose.shape[0], -1, 6).to(pose.dtype)
        m = belief_moments(states, tensordict.get(WEIGHTS_KEY).reshape(pose.shape[0], -1).to(pose.dtype))
        touching = contact >= 0
        finger = (contact == 0) | (contact == 2)

        confident = (
            (m["std_along"] < self.max_std_along)
            & (m["std_across"] < self.max_std_depth)
            & (m["std_phi"] < self.max_std_phi)
        )
        committed = s["committed"] | confident
        if self.commit_after is not None:
            committed = committed | (s["steps"] >= self.commit_after)
        drawn = self._draw_particle(
            tensordict, states, tensordict.get(WEIGHTS_KEY).reshape(states.shape[:2]).to(pose.dtype)
        )
        aim = torch.where(starts[:, None], drawn, s["aim"])
        u, axis = facing_frame(aim[:, :2], stalk_angle(aim), pose)
        heading = torch.stack((torch.cos(pose[:, 2]), torch.sin(pose[:, 2])), -1)
        gap = ((aim[:, :2] - pose[:, :2]) * heading).sum(-1) - aim[:, 5]  # palm to the aimed surface, ahead
        clearance = mean_clearance(m, pose, c)
        clear = ~touching & (clearance > 1.0 + 2 * m["std_across"])

        phase, kind, count = s["phase"], s["kind"], s["count"]
        legs, direction, travel = s["legs"], s["dir"], s["travel"]
        # transitions, from the observation of this step
        nxt = phase.clone()
        kind = torch.where(starts, self._probe_kind(m, count), kind)
        standoff = aim[:, 5] + c.gripper.finger_length + PRE_APPROACH_CLEARANCE + 2 * m["std_across"]
        pu, paxis, lateral, reach = self._probe_frame(kind, u, axis)
        pre = pose_on_line(aim[:, :2], pu, paxis, lateral, standoff)
        reached = ((pre[:, :2] - pose[:, :2]).norm(dim=-1) < 0.3) & (wrap_angle(pre[:, 2] - pose[:, 2]).abs() < 0.05)
        nxt = torch.where((phase == ALIGN) & reached, ADVANCE, nxt)
        nxt = torch.where((phase == ALIGN) & touching, RETREAT, nxt)
        touched = (phase == ADVANCE) & touching
        nxt = torch.where(touched, torch.where(kind == PALM_SLIDE, BACKOFF, RETREAT), nxt)
        overshoot = gap - reach < -(3 * m["std_across"] + 1.0)
        nxt = torch.where((phase == ADVANCE) & ~touching & overshoot, RETREAT, nxt)
        into_slide = phase == BACKOFF
        nxt = torch.where(into_slide, SLIDE, nxt)
        legs = torch.where(into_slide, 0, legs)
        travel = torch.where(into_slide, 0.0, travel)
        direction = torch.where(into_slide, s["side"], direction)
        turn = (phase == SLIDE) & (finger | (travel >= self.slide_limit))
        legs = legs + turn.long()
        direction = torch.where(turn, -direction, direction)
        travel = torch.where(turn, 0.0, travel)
        nxt = torch.where((phase == SLIDE) & (legs >= 2), RETREAT, nxt)
        retreat = torch.where(nxt == RETREAT, s["retreat"] + (phase == RETREAT).long(), 0)
        realign = (phase == RETREAT) & (clear | (retreat >= 10))
        nxt = torch.where(realign, ALIGN, nxt)
        count = count + (realign & (kind != PALM_SLIDE)).long()
        kind = torch.where(realign, self._probe_kind(m, count), kind)
        probing = (nxt == ADVANCE) | (nxt == BACKOFF) | (nxt == SLIDE)
        nxt = torch.where(committed & probing, RETREAT, nxt)
        nxt = torch.where(committed & (nxt == ALIGN), COMMIT, nxt)
        aim = torch.where(realign[:, None], drawn, aim)
        standoff = aim[:, 5] + c.gripper.finger_length + PRE_APPROACH_CLEARANCE + 2 * m["std_across"]
        u, axis = facing_frame(aim[:, :2], stalk_angle(aim), pose)
        pu, paxis, lateral, _ = self._probe_frame(kind, u, axis)
        pre = pose_on_line(aim[:, :2], pu, paxis, lateral, standoff)

        # the action of the new phase
        B = pose.shape[0]
        motion = torch.zeros(B, 3, dtype=pose.dtype, device=pose.device)
        motion = torch.where((nxt == ALIGN)[:, None], move_towards(pose, pre, c), motion)
        motion[:, 0] = torch.where(nxt == ADVANCE, c.max_translation, motion[:, 0])
        motion[:, 0] = torch.where(nxt == BACKOFF, -self.backoff, motion[:, 0])
        motion[:, 0] = torch.where((nxt == SLIDE) & (contact == 1), -0.3, motion[:, 0])
        motion[:, 1] = torch.where(nxt == SLIDE, direction * c.max_translation, motion[:, 1])
        motion[:, 0] = torch.where(nxt == RETREAT, -c.max_translation, motion[:, 0])
        action = torch.cat((motion, torch.zeros_like(motion[:, :1])), -1)
        insert = insertion_action(pose, contact, m["centre"], m["phi"], m["radius"], c)
        action = torch.where((nxt == COMMIT)[:, None], insert, action)
        action[:, 3] = torch.where(s["steps"] >= c.max_steps - 1, 1.0, action[:, 3])  # the last step deploys anyway

        travel = travel + self._slide_progress(nxt, direction, action)
        next_state = {
            "phase": nxt,
            "committed": committed,
            "side": s["side"],
            "dir": direction,
            "legs": legs,
            "travel": travel,
            "retreat": retreat,
            "steps": s["steps"] + 1,
            "kind": kind,
            "count": count,
            "aim": aim,
        }
        self.write_state(tensordict, next_state)
        tensordict.set("action", action.reshape(*tensordict.batch_size, 4))
        return tensordict
