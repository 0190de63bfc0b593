"""Frames of recorded evaluation episodes with the belief drawn and a status bar, saved as GIFs.

Frames are drawn from the episode TensorDict (the recorded keys at each step t) by the episode's task
(Task.frames: the same renderers env.render uses), so any stored episode can be drawn after the fact:
- stalk: stalk_render.render_stalk with the particle cloud, the initial estimate and the truth;
- door: door_render.render_door beside a panel of the latch and handle histograms.
Above each frame a bar says the step, the contact (stalk) or what the gripper holds and what
its last attempt did (door), and the belief entropy (Task.status_line); its second line names what is
drawn (Task.legend). The GIF ends on the last frame held for HOLD_SECONDS, its second line saying why the
episode ended (success / missed / truncated / door opened) with the final metrics (Task.outcome_line).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont
from tensordict import TensorDictBase

from beacon_rl.tasks import get_task
from beacon_rl.tasks.task import FONT_PX

FRAME_SIZE = 512  # px: the scene's side, readable where a README shows it at its width
HOLD_SECONDS = 1.5
PALETTE = 64  # GIF colours
_OK, _FAIL, _TEXT = (20, 120, 40), (180, 30, 30), (20, 20, 20)


def status_line(episode: TensorDictBase, domain: str, t: int) -> str:
    """What a viewer needs at step t (the task's status line: the step, the contact or grasp, the entropy)."""
    return get_task(domain).status_line(episode, t)


def outcome_line(episode: TensorDictBase, domain: str) -> tuple[str, bool]:
    """Why the episode ended, with its final metrics (the task's outcome line), and whether that is a success."""
    if not bool(episode.get("next")[-1].get("done").reshape(())):
        return f"not finished after {episode.shape[0]} steps", False
    return get_task(domain).outcome_line(episode)


def with_status(frame: np.ndarray, status: str, note: str, colour=_TEXT) -> np.ndarray:
    """`frame` below a white bar of two text lines: `status`, then `note` in `colour`."""
    line = FONT_PX + 6
    image = Image.new("RGB", (frame.shape[1], frame.shape[0] + 2 * line + 6), (255, 255, 255))
    image.paste(Image.fromarray(frame), (0, 2 * line + 6))
    draw, font = ImageDraw.Draw(image), ImageFont.load_default(size=FONT_PX)
    draw.text((8, 4), status, fill=_TEXT, font=font)
    draw.text((8, 4 + line), note, fill=colour, font=font)
    return np.asarray(image)


def annotated_frames(frames: list[np.ndarray], episode: TensorDictBase, domain: str) -> list[np.ndarray]:
    """Each frame with its status bar, then the last one again with the outcome (held by save_gif)."""
    legend = get_task(domain).legend
    out = [with_status(f, status_line(episode, domain, t), legend) for t, f in enumerate(frames)]
    outcome, success = outcome_line(episode, domain)
    last = len(frames) - 1
    return [*out, with_status(frames[last], status_line(episode, domain, last), outcome, _OK if success else _FAIL)]


def save_gif(frames: list[np.ndarray], path, fps: int = 10, hold: float = HOLD_SECONDS) -> Path:
    """An endlessly looping GIF at `fps`, its last frame shown for `hold` seconds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    # one palette of PALETTE colours from a few frames, no dithering: flat areas stay flat and compress
    picks = np.linspace(0, len(frames) - 1, min(8, len(frames))).round().astype(int)
    palette = Image.fromarray(np.concatenate([frames[i] for i in picks])).quantize(PALETTE, dither=Image.Dither.NONE)
    images = [image.quantize(palette=palette, dither=Image.Dither.NONE) for image in images]
    durations = [round(1000 / fps)] * (len(images) - 1) + [round(1000 * hold)]  # ms, GIF keeps centiseconds
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0)
    return path


def save_episode_gif(episode: TensorDictBase, domain: str, config, path, size: int = FRAME_SIZE, fps: int = 10):
    """The GIF of one recorded episode of `domain`: frames with status bars, ending on the held outcome."""
    frames = get_task(domain).frames(episode, config, size)
    return save_gif(annotated_frames(frames, episode, domain), path, fps)
