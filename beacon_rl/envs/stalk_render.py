"""RGB frames of the stalk alignment scene with PIL (fast enough for videos; timings: docs/benchmarks.md).

Drawn back to front: particles (capsule outlines, alpha by weight), the estimate (dashed
outline), the true stalk (filled), the gripper (touching segment in red), the sensor ray.
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image, ImageDraw

from beacon_rl.envs.geometry import GripperGeometry, capsule_axis, gripper_segments, stalk_angle

BACKGROUND = (250, 250, 245)
STALK = (60, 140, 60)
ESTIMATE = (40, 90, 200)
PARTICLE = (200, 120, 20)
GRIPPER = (40, 40, 40)
TOUCH = (220, 30, 30)
SENSOR = (120, 120, 120)


def capsule_outlines(states: torch.Tensor, points_per_cap: int = 12) -> torch.Tensor:
    """Closed outline polygons [..., 2 * points_per_cap, 2] of capsules states [..., 6]."""
    a0, a1 = capsule_axis(states)
    phi = stalk_angle(states)[..., None]
    r = states[..., 5:6].clamp_min(0.0)
    half = torch.linspace(-torch.pi / 2, torch.pi / 2, points_per_cap, dtype=states.dtype, device=states.device)
    ang1 = phi + half  # cap around a1 (front end)
    ang0 = phi + torch.pi + half  # cap around a0
    cap1 = a1[..., None, :] + r[..., None] * torch.stack((torch.cos(ang1), torch.sin(ang1)), -1)
    cap0 = a0[..., None, :] + r[..., None] * torch.stack((torch.cos(ang0), torch.sin(ang0)), -1)
    return torch.cat((cap1, cap0), dim=-2)


def render_stalk(
    pose: torch.Tensor,
    truth_state: torch.Tensor,
    contact: int = -1,
    geometry: GripperGeometry | None = None,
    estimate: torch.Tensor | None = None,
    particles: torch.Tensor | None = None,
    weights: torch.Tensor | None = None,
    size: int = 400,
    view_half_size: float = 18.0,
    view_centre: tuple[float, float] | None = None,
) -> np.ndarray:
    """RGB uint8 [size, size, 3] of one scene; world units cm, y up.

    pose [3] = (x, y, theta); truth_state / estimate [6]; particles [N, 6] with weights [N]
    (alpha proportional to weight / max weight). The view is a square of half-width
    `view_half_size` cm around `view_centre` (default: midway between gripper and stalk).
    """
    geometry = geometry or GripperGeometry()
    pose = torch.as_tensor(pose, dtype=torch.float64).cpu()
    truth_state = torch.as_tensor(truth_state, dtype=torch.float64).cpu()
    if view_centre is None:
        view_centre = tuple(((pose[:2] + truth_state[:2]) / 2).tolist())
    cx, cy = view_centre
    scale = size / (2 * view_half_size)

    def px(xy: torch.Tensor) -> list[tuple[float, float]]:
        pts = xy.reshape(-1, 2)
        u = (pts[:, 0] - cx) * scale + size / 2
        v = size / 2 - (pts[:, 1] - cy) * scale
        return list(zip(u.tolist(), v.tolist()))

    image = Image.new("RGB", (size, size), BACKGROUND)
    draw = ImageDraw.Draw(image, "RGBA")  # RGBA drawing mode blends translucent colours
    if particles is not None:
        states = torch.as_tensor(particles, dtype=torch.float64).cpu()
        w = (
            torch.ones(states.shape[0], dtype=torch.float64)
            if weights is None
            else torch.as_tensor(weights).double().cpu()
        )
        alpha = (255 * w / w.max().clamp_min(1e-300)).clamp(0, 255).round().long()
        keep = alpha >= 4  # invisible particles are skipped
        outlines = capsule_outlines(states[keep], 8)
        for poly, a in zip(outlines, alpha[keep].tolist()):
            draw.polygon(px(poly), outline=(*PARTICLE, int(a)))
    draw.polygon(px(capsule_outlines(truth_state)), fill=(*STALK, 200), outline=STALK)
    if estimate is not None:
        outline = px(capsule_outlines(torch.as_tensor(estimate, dtype=torch.float64).cpu()))
        for i in range(0, len(outline), 2):  # dashed: every other edge
            draw.line([outline[i], outline[(i + 1) % len(outline)]], fill=ESTIMATE, width=2)
    segments = gripper_segments(pose, geometry)
    u = torch.stack((torch.cos(pose[2]), torch.sin(pose[2])))
    draw.line(px(torch.stack((pose[:2], pose[:2] + geometry.sensor_reach * u))), fill=(*SENSOR, 160), width=1)
    for k in range(3):
        draw.line(px(segments[k]), fill=TOUCH if k == contact else GRIPPER, width=4)
    return np.asarray(image)
