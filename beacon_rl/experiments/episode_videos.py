"""Frames of recorded evaluation episodes with the belief drawn, saved as GIFs or PNG strips.

Frames are drawn from the episode TensorDict (the recorded keys at each step t), with the same
renderers env.render uses, so any stored episode can be drawn after the fact:
- stalk: stalk_render.render_stalk with the particle cloud, the initial estimate and the truth;
- door: door_render.render_door beside a panel of the latch and handle histograms.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from tensordict import TensorDictBase


def stalk_frames(episode: TensorDictBase, config, size: int = 256) -> list[np.ndarray]:
    """One RGB frame per step of a stalk episode recorded with its particle set."""
    from beacon_rl.envs.stalk_render import render_stalk

    g = episode.get("gripper").double()
    pose = torch.stack((g[:, 0], g[:, 1], torch.atan2(g[:, 3], g[:, 2])), -1)
    keys = episode.keys(True)
    has_particles = ("particles", "states") in keys
    frames = []
    for t in range(episode.shape[0]):
        frames.append(
            render_stalk(
                pose=pose[t],
                truth_state=episode.get(("truth", "state"))[t],
                contact=int(episode.get("contact")[t, 0]),
                geometry=config.gripper,
                estimate=episode.get(("prior", "estimate"))[t],
                particles=episode.get(("particles", "states"))[t] if has_particles else None,
                weights=episode.get(("particles", "weights"))[t] if has_particles else None,
                size=size,
            )
        )
    return frames


def belief_panel(belief: torch.Tensor, n_bins: int, width: int, height: int) -> np.ndarray:
    """Bar charts of the latch (top) and handle (bottom) histograms [2 n_bins], CW bins left of CCW ones."""
    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    half, bar_w = height // 2, width / n_bins
    for part, label in enumerate(("latch", "handle")):
        top = part * half
        draw.text((4, top + 2), label, fill=(0, 0, 0))
        draw.line([(width / 2, top + 14), (width / 2, top + half - 2)], fill=(180, 180, 180))
        for k, p in enumerate(belief[part * n_bins : (part + 1) * n_bins].tolist()):
            h = (half - 18) * p
            x0 = k * bar_w + 1
            draw.rectangle([x0, top + half - 2 - h, x0 + bar_w - 2, top + half - 2], fill=(40, 90, 200))
    return np.asarray(image)


def door_frames(episode: TensorDictBase, config, n_bins: int = 12, size: int = 256) -> list[np.ndarray]:
    """One RGB frame per step of a door episode: the scene and, right of it, the belief."""
    from beacon_rl.envs.door_render import render_door
    from beacon_rl.envs.latched_door import past_threshold

    proprio = episode.get("proprio")
    door_angle = config.door_pull_step * episode.get("o_D").reshape(-1).float().cumsum(0)
    latch, handle = episode.get("latch_angle").reshape(-1), episode.get("handle_angle").reshape(-1)
    latch_threshold = episode.get(("truth", "thresholds"))[:, 0]
    unlocked = past_threshold(latch, latch_threshold)
    frames = []
    for t in range(episode.shape[0]):
        scene = render_door(
            config=config,
            ee=proprio[t, :2].tolist(),
            gripper_closed=bool(proprio[t, 3] > 0.5),
            held=int(episode.get("grasp")[t, 0]),
            latch_angle=float(latch[t]),
            handle_angle=float(handle[t]),
            door_angle=float(door_angle[t]),
            latch_unlocked=bool(unlocked[t]),
            size=size,
        )
        frames.append(np.concatenate((scene, belief_panel(episode.get("belief")[t], n_bins, size, size)), 1))
    return frames


def save_gif(frames: list[np.ndarray], path, fps: int = 10) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    return path


def save_strip(frames: list[np.ndarray], path, count: int = 6) -> Path:
    """`count` frames evenly spaced over the episode (first and last included), side by side, as a PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    picks = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    Image.fromarray(np.concatenate([frames[i] for i in picks], 1)).save(path)
    return path
