"""`beacon demo` (stalk): a scripted tactile probe on a batch of stalks, with the particle belief.

Each env runs the same blind probing script in the gripper frame: approach until contact
(or 6 cm past the estimate), back off to the start line, slide sideways while turning a little (so the next
approach comes from another direction), approach again; the slides alternate sides and
widen. The particle filter (ParticleBelief + GaussianSummary) listens. Printed every
few steps: mean belief entropy, mean error of the belief mean against the truth (centre in
cm, angle in degrees) and contacts so far; written: a PNG of env 0 at a few steps.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import step_mdp

from beacon_rl.envs import StalkAlignConfig, StalkAlignEnv
from beacon_rl.envs.geometry import stalk_angle
from beacon_rl.transforms import GaussianSummary, ParticleBelief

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


def _report(step: int, td: TensorDictBase) -> tuple[float, float]:
    centre, angle = belief_errors(td)
    entropy = td.get(("belief_info", "entropy")).mean().item()
    contacts = td.get("contacts").float().mean().item()
    print(
        f"step {step:4d}  entropy {entropy:7.3f}  centre error mean {centre.mean().item():5.2f} / median "
        f"{centre.median().item():5.2f} cm  angle error median {angle.median().item():5.1f} deg  contacts/env {contacts:4.1f}"
    )
    return entropy, centre.mean().item(), centre.median().item()


def run(args: argparse.Namespace) -> int:
    torch.manual_seed(args.seed)
    steps, frame_steps = 240, (0, 30, 90, 240)
    config = StalkAlignConfig(max_steps=steps + 1)
    base = StalkAlignEnv(config, batch_size=[args.envs], seed=args.seed)
    env = TransformedEnv(base, Compose(ParticleBelief(1000, gripper=config.gripper, seed=args.seed), GaussianSummary()))
    probe = ProbeScript(args.envs, config)
    td = env.reset()
    print(f"stalk demo: B={args.envs} envs, N=1000 particles, k={config.k}, {steps} steps of a scripted probe")
    start = _report(0, td)
    frames = [base.render(0, td)]
    for t in range(1, steps + 1):
        td.set("action", probe(td.get("contact")))
        td = step_mdp(env.step(td))
        if t % 20 == 0:
            end = _report(t, td)
        if t in frame_steps:
            frames.append(base.render(0, td))
    print(f"start: mean entropy {start[0]:.3f}, centre error mean {start[1]:.2f} cm, median {start[2]:.2f} cm")
    print(f"end:   mean entropy {end[0]:.3f}, centre error mean {end[1]:.2f} cm, median {end[2]:.2f} cm")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "stalk_demo.png")
    _save_strip(frames, frame_steps, path)
    print(f"wrote {path}")
    return 0


def _save_strip(frames: list[np.ndarray], labels: tuple[int, ...], path: str) -> None:
    from PIL import Image, ImageDraw

    strip = Image.fromarray(np.concatenate(frames, axis=1))
    draw = ImageDraw.Draw(strip)
    width = frames[0].shape[1]
    for i, step in enumerate(labels):
        draw.text((i * width + 8, 8), f"env 0, step {step}", fill=(0, 0, 0))
    strip.save(path)
