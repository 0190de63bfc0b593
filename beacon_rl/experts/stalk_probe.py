"""A scripted tactile probe of the stalk: blind, batched, for showing the particle belief at work.

Each env runs the same blind probing script in the gripper frame: approach until contact
(or 6 cm past the estimate), back off to the start line, slide sideways while turning a little (so the next
approach comes from another direction), approach again; the slides alternate sides and
widen. `beacon demo --probe` runs it with the particle filter listening (experiments/filter_probe.py).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from beacon_rl.envs.geometry import stalk_angle
from beacon_rl.envs.stalk_align import StalkAlignConfig

APPROACH, BACK_OFF, SLIDE = 0, 1, 2
MAX_APPROACH = 16  # steps of max_translation before giving up on an approach


class ProbeScript:
    """Batched blind probe: a per-env phase machine over [B] tensors (no per-env Python).

    Approach lines start 10 cm (the env's standoff) from the estimate, at lateral offsets 0, +2, -2, +4, -4, ... cm (in the turning gripper
    frame), so probe p slides 2 (p + 1) cm, alternating sides, turning `turn_per_step` each
    slide step so that successive approaches come from different directions.
    """

    def __init__(self, batch: int, config: StalkAlignConfig, turn_per_step: float = 0.05):
        self.step_size, self.turn = config.max_translation, turn_per_step
        self.phase = torch.full((batch,), APPROACH)
        self.count = torch.zeros(batch, dtype=torch.long)
        self.approached = torch.zeros(batch, dtype=torch.long)  # steps of the last approach, undone by the back-off
        self.probes = torch.zeros(batch, dtype=torch.long)

    def __call__(self, contact: torch.Tensor) -> torch.Tensor:
        touched = contact.reshape(-1) >= 0
        slide_steps = 2 * (self.probes + 1)
        limit = torch.where(self.phase == BACK_OFF, self.approached, slide_steps)
        done = torch.where(self.phase == APPROACH, touched | (self.count >= MAX_APPROACH), self.count >= limit)
        self.approached = torch.where(done & (self.phase == APPROACH), self.count, self.approached)
        self.probes = self.probes + (done & (self.phase == SLIDE)).long()
        self.phase = torch.where(done, (self.phase + 1) % 3, self.phase)
        self.count = torch.where(done, 0, self.count + 1)
        side = torch.where(self.probes % 2 == 0, 1.0, -1.0)
        forward = torch.where(self.phase == APPROACH, 1.0, torch.where(self.phase == BACK_OFF, -1.0, 0.0))
        sliding = (self.phase == SLIDE).float()
        action = torch.zeros(self.phase.shape[0], 4)
        action[:, 0] = forward * self.step_size
        action[:, 1] = sliding * side * self.step_size
        action[:, 2] = -sliding * side * self.turn
        return action


def belief_errors(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-env error of the belief mean: centre distance (cm) and axis angle (degrees, mod 180)."""
    mean, truth = td.get("belief")[..., :6], td.get(("truth", "state"))
    centre = (mean[..., :2] - truth[..., :2]).norm(dim=-1)
    dphi = stalk_angle(mean) - stalk_angle(truth)
    angle = torch.rad2deg(torch.atan2(torch.sin(2 * dphi), torch.cos(2 * dphi)).abs() / 2)
    return centre, angle
