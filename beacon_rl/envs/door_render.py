"""Front-view drawing of one latched door (PIL): door panel, latch, handle and gripper.

World frame: cm, x right, y up, angles in degrees CCW; the image shows the square
[-workspace, workspace]^2. The door panel narrows as it swings open; the latch is drawn
green once it is unlocked (a debugging aid: the robot never sees the colour).
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from beacon_rl.envs.latched_door import HANDLE, LATCH, LatchedDoorConfig

_WALL, _DOOR, _EDGE = (225, 225, 218), (150, 105, 65), (70, 45, 25)
_LATCH_LOCKED, _LATCH_OPEN, _HANDLE = (190, 50, 40), (40, 160, 60), (200, 170, 60)
_GRIPPER, _GRIPPER_HOLDING = (60, 90, 200), (20, 30, 120)


def render_door(
    *,
    config: LatchedDoorConfig,
    ee: list[float],
    gripper_closed: bool,
    held: int,
    latch_angle: float,
    handle_angle: float,
    door_angle: float,
    latch_unlocked: bool,
    size: int = 256,
) -> np.ndarray:
    """RGB uint8 array [size, size, 3] of the door state given in world units."""
    w = config.workspace
    scale = size / (2 * w)

    def px(x: float, y: float) -> tuple[float, float]:
        return ((x + w) * scale, (w - y) * scale)

    def bar(centre, length, angle_deg, width, fill):
        a = math.radians(angle_deg)
        cx, cy = centre
        end = (cx + length * math.cos(a), cy + length * math.sin(a))
        draw.line([px(cx, cy), px(*end)], fill=fill, width=max(1, int(width * scale)))

    image = Image.new("RGB", (size, size), _WALL)
    draw = ImageDraw.Draw(image)

    # door panel hinged at x = -15, its free edge moves toward the hinge as it opens
    hinge, free_edge = -15.0, 15.0
    open_fraction = math.cos(math.radians(min(door_angle, 89.0)))
    right = hinge + (free_edge - hinge) * open_fraction
    draw.rectangle([px(hinge, 18.0), px(right, -18.0)], fill=_DOOR, outline=_EDGE, width=2)

    lx, ly = config.latch_pos
    hx, hy = config.handle_pos
    r = 1.6 * scale
    # latch: a round rosette with a turn bar at the latch angle (0 = pointing up)
    plx, ply = px(lx, ly)
    draw.ellipse([plx - r, ply - r, plx + r, ply + r], fill=_EDGE)
    bar((lx, ly), 2.5, 90.0 + latch_angle, 0.8, _LATCH_OPEN if latch_unlocked else _LATCH_LOCKED)
    # handle: a lever pointing left from its pivot at rest
    phx, phy = px(hx, hy)
    draw.ellipse([phx - r, phy - r, phx + r, phy + r], fill=_EDGE)
    bar((hx, hy), 6.0, 180.0 + handle_angle, 1.0, _HANDLE)

    # gripper: two jaws around the end effector, rotated by the held part's angle
    wrist = latch_angle if held == LATCH else handle_angle if held == HANDLE else 0.0
    gap = 0.9 if gripper_closed else 2.2
    colour = _GRIPPER_HOLDING if held else _GRIPPER
    a = math.radians(wrist)
    normal = (-math.sin(a), math.cos(a))
    for side in (-1.0, 1.0):
        jaw = (ee[0] + side * gap * normal[0], ee[1] + side * gap * normal[1])
        bar((jaw[0] - 1.5 * math.cos(a), jaw[1] - 1.5 * math.sin(a)), 3.0, wrist, 0.7, colour)
    pex, pey = px(*ee)
    draw.ellipse([pex - 2, pey - 2, pex + 2, pey + 2], fill=colour)
    return np.asarray(image, dtype=np.uint8)
