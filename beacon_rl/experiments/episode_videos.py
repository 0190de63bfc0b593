"""Frames of recorded evaluation episodes with the belief drawn and a status bar, saved as GIFs.

Frames are drawn from the episode TensorDict (the recorded keys at each step t), with the same
renderers env.render uses, so any stored episode can be drawn after the fact:
- stalk: stalk_render.render_stalk with the particle cloud, the initial estimate and the truth;
- door: door_render.render_door beside a panel of the latch and handle histograms.
Above each frame a bar says the step, the contact (stalk) or what the gripper holds and what
its last attempt did (door), and the belief entropy; its second line names what is drawn. The
GIF ends on the last frame held for HOLD_SECONDS, its second line saying why the episode
ended (success / missed / truncated / door opened) with the final metrics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from tensordict import TensorDictBase

ENTROPY = ("belief_info", "entropy")
CONTACTS = {-1: "none", 0: "left finger", 1: "palm", 2: "right finger"}
HELD = {0: "nothing", 1: "the latch", 2: "the handle"}
LEGENDS = {
    "stalk": "green: stalk, blue dashes: estimate, orange: particles",
    "door": "left: latch (green once unlocked), handle, gripper; right: the belief",
}
FRAME_SIZE = 512  # px: the scene's side, readable where a README shows it at its width
FONT_PX = 18
HOLD_SECONDS = 1.5
PALETTE = 64  # GIF colours
_OK, _FAIL, _TEXT = (20, 120, 40), (180, 30, 30), (20, 20, 20)


def _font(size: int = FONT_PX) -> ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=size)


def status_line(episode: TensorDictBase, domain: str, t: int) -> str:
    """What a viewer needs at step t: the step, the contact (stalk) or the grasp and last attempt (door), the entropy."""
    entropy = f"belief entropy {float(episode.get(ENTROPY)[t].reshape(())):.2f} nats"
    if domain == "stalk":
        return f"step {t} | contact: {CONTACTS[int(episode.get('contact')[t].reshape(()))]} | {entropy}"
    attempt = ""
    for key, outcome, name in (("attempt_H", "o_H", "handle turn"), ("attempt_D", "o_D", "pull")):
        if bool(episode.get(key)[t].reshape(())):
            attempt = f", {name} {'worked' if bool(episode.get(outcome)[t].reshape(())) else 'failed'}"
    return f"step {t} | holds {HELD[int(episode.get('grasp')[t].reshape(()))]}{attempt} | {entropy}"


def outcome_line(episode: TensorDictBase, domain: str) -> tuple[str, bool]:
    """Why the episode ended, with its final metrics, and whether that is a success."""
    final, steps = episode.get("next")[-1], episode.shape[0]
    metrics = final.get("metrics")
    success = bool(metrics.get("success").reshape(()))
    if not bool(final.get("done").reshape(())):
        return f"not finished after {steps} steps", False
    if domain == "door":
        if bool(final.get("terminated").reshape(())):
            return f"door opened after {steps} steps, {int(metrics.get('n_grasp').reshape(()))} grasps", success
        return f"truncated at {steps} steps: the door is still closed", False
    if not bool(final.get("terminated").reshape(())):
        return f"truncated at {steps} steps: never deployed", False
    dist, align = float(metrics.get("dist_cm").reshape(())), float(metrics.get("align_deg").reshape(()))
    errors = f"dist {dist:.1f} cm, align {align:.1f}\N{DEGREE SIGN}"
    if success:
        return f"success after {steps} steps: {errors}", True
    missed = "missed" if bool(metrics.get("inserted").reshape(())) else "off the stalk"  # the sensor ray's end
    return f"{missed} after {steps} steps: {errors}", False


def with_status(frame: np.ndarray, status: str, note: str, colour=_TEXT) -> np.ndarray:
    """`frame` below a white bar of two text lines: `status`, then `note` in `colour`."""
    line = FONT_PX + 6
    image = Image.new("RGB", (frame.shape[1], frame.shape[0] + 2 * line + 6), (255, 255, 255))
    image.paste(Image.fromarray(frame), (0, 2 * line + 6))
    draw, font = ImageDraw.Draw(image), _font()
    draw.text((8, 4), status, fill=_TEXT, font=font)
    draw.text((8, 4 + line), note, fill=colour, font=font)
    return np.asarray(image)


def annotated_frames(frames: list[np.ndarray], episode: TensorDictBase, domain: str) -> list[np.ndarray]:
    """Each frame with its status bar, then the last one again with the outcome (held by save_gif)."""
    out = [with_status(f, status_line(episode, domain, t), LEGENDS[domain]) for t, f in enumerate(frames)]
    outcome, success = outcome_line(episode, domain)
    last = len(frames) - 1
    return [*out, with_status(frames[last], status_line(episode, domain, last), outcome, _OK if success else _FAIL)]


def stalk_frames(episode: TensorDictBase, config, size: int = FRAME_SIZE) -> list[np.ndarray]:
    """One RGB frame per step of a stalk episode recorded with its particle set."""
    from beacon_rl.envs.stalk_render import render_stalk

    g = episode.get("gripper").double()
    pose = torch.stack((g[:, 0], g[:, 1], torch.atan2(g[:, 3], g[:, 2])), -1)
    # one view for the whole episode (the gripper's path and the stalk, 4 cm margin): a still background
    # lets the GIF store only what changes between frames
    points = torch.cat((pose[:, :2], episode.get(("truth", "state"))[:1, :2].double()))
    low, high = points.amin(0), points.amax(0)
    view_centre, view_half = ((low + high) / 2).tolist(), max(18.0, float((high - low).max()) / 2 + 4.0)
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
                view_half_size=view_half,
                view_centre=view_centre,
            )
        )
    return frames


def belief_panel(belief: torch.Tensor, n_bins: int, width: int, height: int) -> np.ndarray:
    """Bar charts of the latch (top) and handle (bottom) histograms [2 n_bins], CW bins left of CCW ones."""
    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw, font = ImageDraw.Draw(image), _font()
    half, bar_w, label = height // 2, width / n_bins, FONT_PX + 6
    for part, name in enumerate(("latch", "handle")):
        top = part * half
        draw.text((4, top + 2), f"{name} threshold: CW | CCW", fill=(0, 0, 0), font=font)
        draw.line([(width / 2, top + label), (width / 2, top + half - 2)], fill=(180, 180, 180))
        for k, p in enumerate(belief[part * n_bins : (part + 1) * n_bins].tolist()):
            h = (half - label - 4) * p
            x0 = k * bar_w + 1
            draw.rectangle([x0, top + half - 2 - h, x0 + bar_w - 2, top + half - 2], fill=(40, 90, 200))
    return np.asarray(image)


def door_frames(episode: TensorDictBase, config, n_bins: int = 12, size: int = FRAME_SIZE) -> list[np.ndarray]:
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
    draw = stalk_frames if domain == "stalk" else door_frames
    return save_gif(annotated_frames(draw(episode, config, size=size), episode, domain), path, fps)
