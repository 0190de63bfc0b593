"""A scripted tactile probe of the stalk: blind, batched, for showing the particle belief at work.

Each env runs the same blind probing script in the gripper frame: approach until contact
(or 6 cm past the estimate), back off to the start line, slide sideways while turning a little (so the next
approach comes from another direction), approach again; the slides alternate sides and
widen. `beacon demo --probe` runs it with the particle filter listening (experiments/filter_probe.py).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded

from beacon_rl.envs.geometry import stalk_angle
from beacon_rl.envs.stalk_align import StalkAlignConfig
from beacon_rl.experts.policy_state import PolicyState

APPROACH, BACK_OFF, SLIDE = 0, 1, 2
MAX_APPROACH = 16  # steps of max_translation before giving up on an approach


class ProbeScript(PolicyState, TensorDictModuleBase):
    """Batched blind probe: a per-env phase machine over [B] tensors (no per-env Python), writing "action" [B, 4].

    Approach lines start 10 cm (the env's standoff) from the estimate, at lateral offsets 0, +2, -2, +4, -4, ... cm (in the turning gripper
    frame), so probe p slides 2 (p + 1) cm, alternating sides, turning `turn_per_step` each
    slide step so that successive approaches come from different directions. The state (phase,
    steps in it, steps of the last approach, probes done) lives in the TensorDict under
    ("expert", ...); all zeros is an episode's start (approaching, nothing done), from which the
    rows where "is_init" is set restart.
    """

    state_spec = {name: Unbounded(shape=(), dtype=torch.long) for name in ("phase", "count", "approached", "probes")}

    def __init__(self, config: StalkAlignConfig, turn_per_step: float = 0.05):
        super().__init__()
        self.step_size, self.turn = config.max_translation, turn_per_step
        self.in_keys = ["contact", "is_init", *self.state_keys]
        self.out_keys = ["action", *self.next_state_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        touched = tensordict.get("contact").reshape(-1) >= 0
        is_init = tensordict.get("is_init").reshape(-1)
        state = self.read_state(tensordict, is_init)
        phase, count, approached, probes = (torch.where(is_init, 0, state[k]) for k in self.state_spec)
        slide_steps = 2 * (probes + 1)
        limit = torch.where(phase == BACK_OFF, approached, slide_steps)
        done = torch.where(phase == APPROACH, touched | (count >= MAX_APPROACH), count >= limit)
        approached = torch.where(done & (phase == APPROACH), count, approached)
        probes = probes + (done & (phase == SLIDE)).long()
        phase = torch.where(done, (phase + 1) % 3, phase)
        count = torch.where(done, 0, count + 1)
        self.write_state(tensordict, {"phase": phase, "count": count, "approached": approached, "probes": probes})
        side = torch.where(probes % 2 == 0, 1.0, -1.0)
        forward = torch.where(phase == APPROACH, 1.0, torch.where(phase == BACK_OFF, -1.0, 0.0))
        sliding = (phase == SLIDE).float()
        action = torch.zeros(phase.shape[0], 4, device=phase.device)
        action[:, 0] = forward * self.step_size
        action[:, 1] = sliding * side * self.step_size
        action[:, 2] = -sliding * side * self.turn
        tensordict.set("action", action)
        return tensordict


def belief_errors(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-env error of the belief mean: centre distance (cm) and axis angle (degrees, mod 180)."""
    mean, truth = td.get("belief")[..., :6], td.get(("truth", "state"))
    centre = (mean[..., :2] - truth[..., :2]).norm(dim=-1)
    dphi = stalk_angle(mean) - stalk_angle(truth)
    angle = torch.rad2deg(torch.atan2(torch.sin(2 * dphi), torch.cos(2 * dphi)).abs() / 2)
    return centre, angle
