"""The teleop key maps of both domains (each task carries its own: tasks/), as pygame key names (no pygame import, so `--help` can list them).

A binding's `action` is in units of the env's largest step: the stalk's
(dx_local, dy_local, dtheta, deploy) scaled by (max_translation, max_translation,
max_rotation, 1) and the door's (dx, dy, dpsi, -, pull) by (max_move, max_move,
max_rotation, -, 1). The door's grip entry is not a step size: every door action carries
the gripper's current state (closed +1, open -1) and the grasp key flips it.
Holding shift scales the motion of a stalk or door step by FINE_STEP.
"""

from __future__ import annotations

from dataclasses import dataclass

FINE_STEP = 0.25
TOGGLE_GRIP = "toggle_grip"


@dataclass(frozen=True)
class KeyBinding:
    keys: tuple[str, ...]  # pygame key names, as pygame.key.key_code takes them
    label: str
    action: tuple[float, ...] | str  # unit action, or a door command such as TOGGLE_GRIP


STALK_KEYS = (
    KeyBinding(("up", "w"), "forward (gripper frame)", (1.0, 0.0, 0.0, 0.0)),
    KeyBinding(("down", "s"), "back", (-1.0, 0.0, 0.0, 0.0)),
    KeyBinding(("left", "a"), "left (gripper frame)", (0.0, 1.0, 0.0, 0.0)),
    KeyBinding(("right", "d"), "right (gripper frame)", (0.0, -1.0, 0.0, 0.0)),
    KeyBinding(("q",), "rotate counter-clockwise", (0.0, 0.0, 1.0, 0.0)),
    KeyBinding(("e",), "rotate clockwise", (0.0, 0.0, -1.0, 0.0)),
    KeyBinding(("space",), "deploy sensor: ends, saves", (0.0, 0.0, 0.0, 1.0)),
)

DOOR_KEYS = (
    KeyBinding(("up", "w"), "move up", (0.0, 1.0, 0.0, 0.0, 0.0)),
    KeyBinding(("down", "s"), "move down", (0.0, -1.0, 0.0, 0.0, 0.0)),
    KeyBinding(("left", "a"), "move left", (-1.0, 0.0, 0.0, 0.0, 0.0)),
    KeyBinding(("right", "d"), "move right", (1.0, 0.0, 0.0, 0.0, 0.0)),
    KeyBinding(("q",), "turn held part CCW", (0.0, 0.0, 1.0, 0.0, 0.0)),
    KeyBinding(("e",), "turn held part CW", (0.0, 0.0, -1.0, 0.0, 0.0)),
    KeyBinding(("g",), "grasp / release", TOGGLE_GRIP),
    KeyBinding(("space",), "pull handle (open: saves)", (0.0, 0.0, 0.0, 0.0, 1.0)),
)

DISCARD_KEYS = ("backspace",)
QUIT_KEYS = ("escape",)


def key_table(bindings) -> list[tuple[str, str]]:
    """(keys, what they do) per binding of a domain (its task's teleop_keys), the session commands last."""
    rows = [(" / ".join(k.upper() for k in b.keys), b.label) for b in bindings]
    rows.append(("SHIFT + key", f"{FINE_STEP:g} of a step (fine)"))
    rows.append((" / ".join(k.upper() for k in DISCARD_KEYS), "discard episode, new one"))
    rows.append((" / ".join(k.upper() for k in QUIT_KEYS), "quit (running one is lost)"))
    return rows


def key_help(bindings) -> list[str]:
    """key_table as aligned text lines."""
    return [f"{keys:<12} {label}" for keys, label in key_table(bindings)]
