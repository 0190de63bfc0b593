"""A Markovian belief-reading stalk demonstrator: the ablation of the demonstrator's hidden state.

Like `stalk_belief.BeliefStalkExpert` it reads the particle filter's ("particles", "states" |
"weights"), probes while the belief is wide and inserts once it is tight, but it is Markovian:
each action is a function of the gripper pose, the contact label and the particle belief
alone, with no phase, counter or random draw of its own. The phase machine gives equal
policy inputs different labels (its phase is hidden from the policy); this one does not, so
the two demonstrators measure how much that hidden state costs the imitating policy
(`beacon reproduce --stalk-demonstrator belief_markov`).

What decides success is the midpoint's position along the stalk axis (dist) and the angle
(align). Each probe goes straight along the belief mean's side normal:
- while the depth is unknown (std across the axis over its threshold): a palm touch at the
  mean midpoint, where whatever segment touches first tells the depth;
- then, while the midpoint along the axis is the widest (relative to its threshold): a finger
  tip at the believed position of one end's outermost point; a touch there or a miss below
  the expected surface both cut that end's uncertainty, so repeated probes bisect it;
- while the angle is the widest: a finger tip inside the stalk near one end, so touches at
  both ends give the angle from their depths.
Of the two candidate points (one per end) it keeps the one nearer the gripper unless the
other's outcome, the depth where each particle predicts the touch (`first_touch`), is much
less certain, or this one's is already known: the gripper's own position is the hysteresis
that keeps a stateless prober from flipping sides on every small belief change. Between
probes the gripper backs off to a hover depth above the believed surface and moves there to
the next probe line. It commits, with the privileged insertion on the belief mean, once the
std along the axis, across it and of phi are under thresholds, or once along and across are
and both angle probes are answered (short, thick stalks, whose angle touch barely reveals).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from beacon_rl.envs.stalk_align import StalkAlignConfig
from beacon_rl.experts.stalk_belief import STATES_KEY, WEIGHTS_KEY, belief_moments, mean_clearance
from beacon_rl.experts.stalk_control import (
    ALIGNED_ANGLE,
    ALIGNED_LATERAL,
    PRE_APPROACH_CLEARANCE,
    contact_label,
    facing_frame,
    gripper_pose,
    insertion_action,
    move_towards,
    pose_on_line,
    wrap_angle,
)

MISS_DEPTH = 3.0  # cm past the mean midpoint: a probe that reaches no surface before it counts as a miss
TOUCH_SAMPLES = 9


def end_extents(along: torch.Tensor, states: torch.Tensor, m: dict[str, torch.Tensor]) -> torch.Tensor:
    """Weighted mean [2, B] of how far the particles' capsules reach along +axis and along -axis of a frame whose
    axis is +-the mean axis (`along` [B, N]: the particles' midpoint offsets along it): where the two ends'
    outermost points are believed to be, each as a distance from the mean midpoint."""
    reach = 0.5 * states[..., 2] * torch.cos(m["dev"]) + states[..., 5]
    return (m["w"] * torch.stack((along + reach, reach - along))).sum(-1)


def weighted_std(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Std [...] over the last dim of x [..., N] under the normalised weights w [..., N] (broadcast)."""
    mean = (w * x).sum(-1, keepdim=True)
    return (w * (x - mean).square()).sum(-1).sqrt()


def first_touch(along, across, states, dev, tip: torch.Tensor) -> torch.Tensor:
    """Where [2, B, N] a finger tip at lateral `tip` [2, B], moving along u, first meets each particle's capsule:
    the u coordinate from the mean midpoint, capped at MISS_DEPTH cm past it (a miss).

    Particle midpoints (along, across) [B, N] in the facing frame, angle deviations dev [B, N]; u is the axis
    turned by -90 deg, so the particle's axis direction there is (cos dev, -sin dev). The capsule is the union
    of disks along its axis, sampled at TOUCH_SAMPLES points.
    """
    s = torch.linspace(-1.0, 1.0, TOUCH_SAMPLES, dtype=along.dtype, device=along.device)
    half = 0.5 * states[..., 2, None] * s  # [B, N, S]
    p = along[..., None] + half * torch.cos(dev)[..., None]
    q = across[..., None] - half * torch.sin(dev)[..., None]
    r = states[..., 5, None]
    offset = tip[..., None, None] - p  # [2, B, N, S]
    hit = q - (r.square() - offset.square()).clamp_min(0.0).sqrt()
    hit = torch.where(offset.abs() <= r, hit, torch.full_like(hit, MISS_DEPTH))
    return hit.amin(-1).clamp_max(MISS_DEPTH)


class MarkovianBeliefStalkExpert(TensorDictModuleBase):
    """Batched, stateless probing-then-inserting policy; writes "action" [B, 4].

    Thresholds: commit when std_along < `max_std_along` cm, std_across < `max_std_depth` cm
    and std_phi < `max_std_phi_deg`, chosen well inside the success thresholds (1.5 cm, 15 deg)
    so that a 2 sigma error still succeeds. `inset`: how far inside the believed end an angle
    touch lands; `hover`: the finger tips' clearance above the believed surface (plus two stds
    of the touch depth, capped at `max_margin_std`) while moving between probes; `overshoot`:
    how far past the believed surface (plus two stds) a probe goes before it counts as a miss;
    `switch_ratio` and `known_std` (cm): when a probe hands over to the other end's point.
    """

    def __init__(
        self,
        config: StalkAlignConfig,
        *,
        max_std_along: float = 0.4,
        max_std_depth: float = 1.0,
        max_std_phi_deg: float = 9.0,
        inset: float = 0.5,
        hover: float = PRE_APPROACH_CLEARANCE,
        overshoot: float = 0.5,
        switch_ratio: float = 1.5,
        known_std: float = 0.3,
        max_margin_std: float = 1.5,
    ):
        super().__init__()
        self.config = config
        self.max_std_along, self.max_std_depth = max_std_along, max_std_depth
        self.max_std_phi = math.radians(max_std_phi_deg)
        self.inset, self.hover, self.overshoot = inset, hover, overshoot
        self.switch_ratio, self.known_std, self.max_margin_std = switch_ratio, known_std, max_margin_std
        self.in_keys = ["gripper", "contact", STATES_KEY, WEIGHTS_KEY]
        self.out_keys = ["action"]

    def probe_line(self, states: torch.Tensor, m: dict[str, torch.Tensor], pose: torch.Tensor):
        """The next probe: (u, axis) of the facing frame, the palm centre's lateral offset [B] from the mean midpoint,
        how far ahead of the palm the probing point lies [B], the std [B] of the touch depth there (capped at
        `max_margin_std`), and whether both angle probes are answered [B] (see the module docstring)."""
        c = self.config
        half = c.gripper.palm_width / 2
        u, axis = facing_frame(m["centre"], m["phi"], pose)
        rel = states[..., :2] - m["centre"][:, None]
        along, across = (rel * axis[:, None]).sum(-1), (rel * u[:, None]).sum(-1)
        ends = end_extents(along, states, m)  # [2, B]: the +axis and the -axis end
        sign = torch.tensor([1.0, -1.0], dtype=pose.dtype, device=pose.device)[:, None]
        # end probes: a finger tip at the end's mean position, the palm over the stalk
        end_tip = sign * ends
        end_palm = end_tip - sign * half
        # inside probes: a finger tip inside the end, the palm beyond it
        inside_tip = sign * (ends - self.inset).clamp_min(2 * self.inset)
        inside_palm = inside_tip + sign * half
        end_std, inside_std = (
            weighted_std(first_touch(along, across, states, m["dev"], tip), m["w"]) for tip in (end_tip, inside_tip)
        )

        lateral = ((pose[:, :2] - m["centre"]) * axis).sum(-1)
        along_first = m["std_along"] / self.max_std_along >= m["std_phi"] / self.max_std_phi
        palm = torch.where(along_first, end_palm, inside_palm)
        spread = torch.where(along_first, end_std, inside_std)
        near = (palm - lateral).abs().argmin(0, keepdim=True)
        far = 1 - near
        # a point already known (repeated touches there tell nothing new) hands over to the other one
        switch = (spread.gather(0, far) > self.switch_ratio * spread.gather(0, near)) | (
            spread.gather(0, near) < self.known_std
        )
        pick = torch.where(switch, far, near)
        palm, tip_std = palm.gather(0, pick)[0], spread.gather(0, pick)[0]
        # while the depth is unknown, a palm touch at the midpoint (whatever touches first tells the depth)
        depth_first = m["std_across"] > self.max_std_depth
        palm = torch.where(depth_first, 0.0, palm)
        reach = torch.where(depth_first, 0.0, c.gripper.finger_length)
        tip_std = torch.where(depth_first, m["std_across"], tip_std)
        exhausted = (inside_std < self.known_std).all(0)  # both angle probes answered: touch tells no more
        return u, axis, palm, reach, tip_std.clamp_max(self.max_margin_std), exhausted

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.config
        if STATES_KEY not in tensordict.keys(include_nested=True):
            raise ValueError(
                "MarkovianBeliefStalkExpert reads the particle belief ('particles', 'states' | 'weights'): "
                "add ParticleBelief() to the env's transforms"
            )
        pose = gripper_pose(tensordict.get("gripper").reshape(-1, 4))
        contact = contact_label(tensordict)
        B = pose.shape[0]
        states = tensordict.get(STATES_KEY).reshape(B, -1, 6).to(pose.dtype)
        m = belief_moments(states, tensordict.get(WEIGHTS_KEY).reshape(B, -1).to(pose.dtype))
        touching = contact >= 0

        u, axis, palm_at, reach, depth_std, exhausted = self.probe_line(states, m, pose)
        hover_depth = m["radius"] + c.gripper.finger_length + self.hover + 2 * depth_std
        hover = pose_on_line(m["centre"], u, axis, palm_at, hover_depth)
        stop_depth = m["radius"] + reach - self.overshoot - 2 * depth_std  # palm depth at which a probe has missed
        rel = pose[:, :2] - m["centre"]
        lateral, depth = (rel * axis).sum(-1), -(rel * u).sum(-1)
        heading = wrap_angle(hover[:, 2] - pose[:, 2]).abs()
        on_line = (heading < 2 * ALIGNED_ANGLE) & ((lateral - palm_at).abs() < ALIGNED_LATERAL)

        retreat = torch.zeros(B, 3, dtype=pose.dtype, device=pose.device)
        retreat[:, 0] = -c.max_translation
        advance = move_towards(pose, pose_on_line(m["centre"], u, axis, palm_at, stop_depth), c)
        motion = torch.where((~on_line & (depth >= hover_depth - 0.2))[:, None], move_towards(pose, hover, c), retreat)
        motion = torch.where((on_line & (depth > stop_depth) & ~touching)[:, None], advance, motion)
        probe = torch.cat((motion, torch.zeros_like(motion[:, :1])), -1)

        confident = (
            (m["std_along"] < self.max_std_along)
            & (m["std_across"] < self.max_std_depth)
            & ((m["std_phi"] < self.max_std_phi) | exhausted)
        )
        clearance = mean_clearance(m, pose, c)
        insert_line = (heading < ALIGNED_ANGLE) & (lateral.abs() < ALIGNED_LATERAL)
        insert = insertion_action(pose, contact, m["centre"], m["phi"], m["radius"], c)
        back_out = torch.cat((retreat, torch.zeros_like(retreat[:, :1])), -1)
        insert = torch.where((insert_line | (clearance > 1.0))[:, None], insert, back_out)
        action = torch.where(confident[:, None], insert, probe)
        tensordict.set("action", action.reshape(*tensordict.batch_size, 4))
        return tensordict
