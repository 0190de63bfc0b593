"""Keyboard teleoperation GUI (paper, Dataset Collection): a human records demonstrations.

The operator sees the gripper, the belief (particle capsules, alpha by weight, and a
heatmap of the stalk centre; for the door the latch and handle histograms) and drives the
recording stack of `beacon collect` (Task.make_recording_env) with the keys of
teleop_keys.py. A session takes the task object (tasks/: its view, keys, recording stack and keys). Each step records the same keys as `beacon collect`. An episode the
operator ends (stalk: deploy; door: the door opens) shows its outcome in the status bar and,
as in `beacon collect`, is kept only if it succeeded (a deploy that misses the stalk is not a
demonstration) unless `keep_failed`. A kept episode is appended to the dataset at once with
write_dataset(append=True), so a crash or Ctrl-C loses only the running episode. The manifest
counts each kind: "successful" and "failed" stored episodes, and "discarded" ones (failed
without keep_failed, discarded by the operator, or truncated at max_steps), never written.

`TeleopSession` holds the logic without a window: handle_key -> action or Command, step,
draw onto any pygame Surface, and run over any iterable of pygame events (the event queue
in real use, a list in tests).
"""

from __future__ import annotations

import enum
import math
import os
from pathlib import Path

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import matplotlib
import pygame
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from beacon_rl.data.dataset_store import MANIFEST, check_dataset_output, read_manifest, write_dataset
from beacon_rl.envs.door_render import render_door
from beacon_rl.envs.geometry import gripper_segments
from beacon_rl.envs.latched_door import past_threshold
from beacon_rl.envs.stalk_render import capsule_outlines
from beacon_rl.experts.teleop_keys import DISCARD_KEYS, FINE_STEP, QUIT_KEYS, TOGGLE_GRIP, key_table
from beacon_rl.files import UserError
from beacon_rl.seeding import DEMO_FILTER_STREAM, ENV_SEED_STREAM, derive_seed
from beacon_rl.transforms.categorical_belief import CategoricalBelief

SCENE = 560  # square scene, px
PANEL = 300  # side panel width, px
STATUS = 48  # status bar height, px
WINDOW_SIZE = (SCENE + PANEL, SCENE + STATUS)

BACKGROUND, PANEL_BG, TEXT, DIM = (250, 250, 245), (235, 235, 228), (20, 20, 20), (110, 110, 110)
GRID, STALK, ESTIMATE, PARTICLE = (228, 228, 220), (60, 140, 60), (40, 90, 200), (200, 120, 20)
GRIPPER, TOUCH, SENSOR, MARK = (40, 40, 40), (220, 30, 30), (140, 140, 140), (255, 255, 255)
LATCH_BARS, HANDLE_BARS, TRUTH_MARK = (190, 80, 60), (200, 160, 40), (40, 160, 60)
CONTACT_NAMES = {-1: "none", 0: "left finger", 1: "palm", 2: "right finger"}
GRASP_NAMES = {0: "nothing", 1: "latch", 2: "handle"}
MAX_DRAWN_PARTICLES = 300  # the heaviest ones; the heatmap shows the whole set
HEAT_BINS, HEAT_HALF_CM = 32, 6.0


class Command(enum.Enum):
    """Session keys that are not env actions."""

    DISCARD = "discard"
    QUIT = "quit"


def belief_heatmap(
    centres: torch.Tensor, weights: torch.Tensor, low: torch.Tensor, cell: float, bins: int
) -> torch.Tensor:
    """Weighted 2D histogram [bins, bins] of particle centres [N, 2] over the square low + [0, bins * cell]^2.

    Image layout: row 0 is the top (largest y), column 0 the left (smallest x); centres
    outside the square are dropped. One bincount, no loop over particles.
    """
    index = torch.floor((centres - low) / cell).long()
    inside = ((index >= 0) & (index < bins)).all(-1)
    flat = (bins - 1 - index[:, 1]) * bins + index[:, 0]
    return torch.bincount(flat[inside], weights[inside].double(), minlength=bins * bins).view(bins, bins)


def _dashed(surface, colour, points, width=2):
    """Every other edge of the closed polygon `points`."""
    for i in range(0, len(points), 2):
        pygame.draw.line(surface, colour, points[i], points[(i + 1) % len(points)], width)


class _WorldView:
    """World (cm, y up) to pixel mapping of a square of `half` cm around `centre`, drawn `size` px wide."""

    def __init__(self, centre: tuple[float, float], half: float, size: int, origin: tuple[int, int] = (0, 0)):
        self.centre, self.half, self.size, self.origin = centre, half, size, origin
        self.scale = size / (2 * half)

    def px(self, xy: torch.Tensor) -> list[tuple[int, int]]:
        xy = torch.as_tensor(xy, dtype=torch.float64).reshape(-1, 2)
        u = (xy[:, 0] - self.centre[0]) * self.scale + self.size / 2 + self.origin[0]
        v = self.size / 2 - (xy[:, 1] - self.centre[1]) * self.scale + self.origin[1]
        return list(zip(u.round().long().tolist(), v.round().long().tolist()))

    def contains(self, xy, margin: float = 0.0) -> bool:
        return all(abs(float(xy[i]) - self.centre[i]) <= self.half * (1 - margin) for i in range(2))


class StalkView:
    """Action scaling, drawing and status of the stalk domain; the true stalk only with show_truth."""

    domain = "stalk"

    def __init__(self, env: EnvBase, show_truth: bool):
        config = env.base_env.config
        self.geometry, self.show_truth = config.gripper, show_truth
        self.unit = torch.tensor([config.max_translation, config.max_translation, config.max_rotation, 1.0])
        self.view = _WorldView((0.0, 0.0), 18.0, SCENE)

    def action(self, unit: tuple, td: TensorDictBase, fine: bool) -> torch.Tensor:
        action = torch.tensor(unit) * self.unit
        if fine:
            action[:3] *= FINE_STEP
        return action

    def on_reset(self, td: TensorDictBase) -> None:
        """Centre the scene between the gripper and the initial estimate (never the hidden truth)."""
        g, est = td["gripper"][0, :2], td["prior", "estimate"][0, :2]
        half = max(14.0, 0.6 * float((g - est).norm()) + 6.0)
        self.view = _WorldView(tuple(((g + est) / 2).tolist()), half, SCENE)

    def _pose(self, td) -> torch.Tensor:
        g = td["gripper"][0]
        return torch.stack((g[0], g[1], torch.atan2(g[3], g[2])))

    def _draw_gripper(self, surface, view: _WorldView, pose: torch.Tensor, contact: int, width: int = 4):
        u = torch.stack((torch.cos(pose[2]), torch.sin(pose[2])))
        pygame.draw.line(
            surface, SENSOR, *view.px(torch.stack((pose[:2], pose[:2] + self.geometry.sensor_reach * u))), 1
        )
        for k, seg in enumerate(gripper_segments(pose, self.geometry)):
            pygame.draw.line(surface, TOUCH if k == contact else GRIPPER, *view.px(seg), width + 2 * (k == contact))

    def draw_scene(self, surface: pygame.Surface, td: TensorDictBase) -> None:
        pose = self._pose(td)
        if not self.view.contains(pose[:2], margin=0.15):
            self.view = _WorldView(tuple(pose[:2].tolist()), self.view.half, SCENE)
        view = self.view
        surface.fill(BACKGROUND)
        first = 5 * math.floor((view.centre[0] - view.half) / 5)
        for x in range(first, int(view.centre[0] + view.half) + 5, 5):  # 5 cm grid
            ((u, _),) = view.px(torch.tensor([x, 0.0]))
            pygame.draw.line(surface, GRID, (u, 0), (u, SCENE))
        first = 5 * math.floor((view.centre[1] - view.half) / 5)
        for y in range(first, int(view.centre[1] + view.half) + 5, 5):
            ((_, v),) = view.px(torch.tensor([0.0, y]))
            pygame.draw.line(surface, GRID, (0, v), (SCENE, v))
        states, weights = td["particles", "states"][0], td["particles", "weights"][0]
        order = weights.argsort()[-MAX_DRAWN_PARTICLES:]  # ascending: the heaviest are drawn last, on top
        alpha = (255 * weights[order] / weights.max().clamp_min(1e-30)).round().long().clamp(0, 255)
        layer = pygame.Surface((SCENE, SCENE), pygame.SRCALPHA)
        for poly, a in zip(capsule_outlines(states[order].double(), 8), alpha.tolist()):
            if a >= 8:
                pygame.draw.polygon(layer, (*PARTICLE, a), view.px(poly), 1)
        surface.blit(layer, (0, 0))
        if self.show_truth:
            truth = pygame.Surface((SCENE, SCENE), pygame.SRCALPHA)
            pygame.draw.polygon(truth, (*STALK, 170), view.px(capsule_outlines(td["truth", "state"][0].double())))
            surface.blit(truth, (0, 0))
        _dashed(surface, ESTIMATE, view.px(capsule_outlines(td["prior", "estimate"][0].double())))
        self._draw_gripper(surface, view, pose, int(td["contact"][0]))

    def draw_panel(self, surface: pygame.Surface, td: TensorDictBase, font: pygame.font.Font) -> int:
        """The belief heatmap of the stalk centre; returns the height used."""
        states, weights = td["particles", "states"][0], td["particles", "weights"][0]
        mean = (weights[:, None] * states[:, :2]).sum(0)
        low = mean - HEAT_HALF_CM
        heat = belief_heatmap(states[:, :2], weights, low, 2 * HEAT_HALF_CM / HEAT_BINS, HEAT_BINS)
        colours = matplotlib.colormaps["viridis"]((heat / heat.max().clamp_min(1e-300)).numpy())[..., :3]
        image = pygame.image.frombuffer(
            (colours * 255).round().astype("uint8").tobytes(), (HEAT_BINS, HEAT_BINS), "RGB"
        )
        surface.blit(font.render(f"belief over the stalk centre (+-{HEAT_HALF_CM:g} cm)", True, TEXT), (8, 6))
        top, side = 26, PANEL - 16
        surface.blit(pygame.transform.scale(image, (side, side)), (8, top))
        view = _WorldView(tuple(mean.tolist()), HEAT_HALF_CM, side, (8, top))
        clip = surface.get_clip()
        surface.set_clip(pygame.Rect(8, top, side, side))
        self._draw_gripper(surface, view, self._pose(td), int(td["contact"][0]), width=2)
        if self.show_truth:
            ((u, v),) = view.px(td["truth", "state"][0, :2])
            pygame.draw.circle(surface, MARK, (u, v), 5, 2)
        surface.set_clip(clip)
        return top + side

    def outcome(self, metrics: TensorDictBase) -> str:
        """The errors of a deploy (its ("next", "metrics") at the last step)."""
        inserted = "inserted" if bool(metrics["inserted"][0]) else "not inserted"
        return f"{inserted}, dist {float(metrics['dist_cm'][0]):.1f} cm, align {float(metrics['align_deg'][0]):.0f} deg"

    def status(self, td: TensorDictBase) -> str:
        contact = int(td["contact"][0])
        return (
            f"entropy {float(td['belief_info', 'entropy'][0]):.2f} nats   contacts {int(td['contacts'][0])}   "
            f"contact: {CONTACT_NAMES[contact]}   ESS {float(td['belief_info', 'ess'][0]):.0f}"
        )


class DoorView:
    """Action building, drawing and status of the door; the latch's unlock colour and thresholds only with show_truth."""

    domain = "door"

    def __init__(self, env: EnvBase, show_truth: bool):
        self.base, self.show_truth = env.base_env, show_truth
        c = self.base.config
        self.unit = torch.tensor([c.max_move, c.max_move, c.max_rotation, 0.0, 1.0])
        belief = [t for t in env.transform if isinstance(t, CategoricalBelief)]
        self.bins = belief[0].bin_centres.clone()
        self.bin_width = float(self.bins[-1] - self.bins[-2])

    def action(self, unit, td: TensorDictBase, fine: bool) -> torch.Tensor:
        closed = bool(td["proprio"][0, 3] > 0.5)
        if unit == TOGGLE_GRIP:
            return torch.tensor([0.0, 0.0, 0.0, -1.0 if closed else 1.0, 0.0])
        action = torch.tensor(unit) * self.unit
        if fine:
            action[:3] *= FINE_STEP
        action[3] = 1.0 if closed else -1.0
        return action

    def on_reset(self, td: TensorDictBase) -> None:
        pass

    def draw_scene(self, surface: pygame.Surface, td: TensorDictBase) -> None:
        b = self.base
        frame = render_door(
            config=b.config,
            ee=td["proprio"][0, :2].tolist(),
            gripper_closed=bool(td["proprio"][0, 3] > 0.5),
            held=int(td["grasp"][0]),
            latch_angle=float(td["latch_angle"][0]),
            handle_angle=float(td["handle_angle"][0]),
            door_angle=float(b.door_angle[0]),
            latch_unlocked=self.show_truth and bool(past_threshold(b.latch_angle[0], b.thresholds[0, 0])),
            size=SCENE,
        )
        surface.blit(pygame.image.frombuffer(frame.tobytes(), (SCENE, SCENE), "RGB"), (0, 0))

    def _histogram(self, surface, font, top, title, probs, angle, threshold, colour) -> int:
        left, width, height = 12, PANEL - 24, 110
        surface.blit(font.render(title, True, TEXT), (left, top))
        top += 20
        pygame.draw.rect(surface, BACKGROUND, (left, top, width, height))
        to_x = lambda deg: left + round((deg + 100.0) / 200.0 * width)  # noqa: E731  axis -100..100 degrees
        peak = float(probs.max())
        bar = max(2, round(self.bin_width / 200.0 * width) - 1)
        for centre, p in zip(self.bins.tolist(), probs.tolist()):
            h = round(height * p / peak)
            pygame.draw.rect(surface, colour, (to_x(centre) - bar // 2, top + height - h, bar, h))
        pygame.draw.line(surface, ESTIMATE, (to_x(angle), top), (to_x(angle), top + height), 2)
        if threshold is not None:
            pygame.draw.line(surface, TRUTH_MARK, (to_x(threshold), top), (to_x(threshold), top + height), 2)
        for deg in (-90, -60, 0, 60, 90):
            label = font.render(f"{deg:+d}" if deg else "0", True, DIM)
            surface.blit(label, (to_x(deg) - label.get_width() // 2, top + height + 2))
        return top + height + 18

    def draw_panel(self, surface: pygame.Surface, td: TensorDictBase, font: pygame.font.Font) -> int:
        n = self.bins.numel()
        belief = td["belief"][0]
        thresholds = self.base.thresholds[0].tolist() if self.show_truth else (None, None)
        top = 6
        for i, (name, colour, angle_key) in enumerate(
            (("latch", LATCH_BARS, "latch_angle"), ("handle", HANDLE_BARS, "handle_angle"))
        ):
            probs = belief[i * n : (i + 1) * n]
            p_ccw = float(probs[n // 2 :].sum())
            title = f"{name} threshold belief  P(CCW) {p_ccw:.2f}"
            top = self._histogram(surface, font, top, title, probs, float(td[angle_key][0]), thresholds[i], colour)
        surface.blit(
            font.render("blue: current angle" + ("  green: truth" if self.show_truth else ""), True, DIM), (12, top)
        )
        return top + 18

    def outcome(self, metrics: TensorDictBase) -> str:
        return f"{int(metrics['n_grasp'][0])} grasps"

    def status(self, td: TensorDictBase) -> str:
        closed = "closed" if bool(td["proprio"][0, 3] > 0.5) else "open"
        outcome = ""
        if bool(td["attempt_H"][0]):
            outcome = "   handle turned" if bool(td["o_H"][0]) else "   handle did not turn"
        if bool(td["attempt_D"][0]):
            outcome = "   door moved" if bool(td["o_D"][0]) else "   door did not move"
        return (
            f"entropy {float(td['belief_info', 'entropy'][0]):.2f} nats   gripper {closed} on "
            f"{GRASP_NAMES[int(td['grasp'][0])]}   grasps {int(td['metrics', 'n_grasp'][0])}{outcome}"
        )


_MATCHED_FIELDS = ("source", "domain", "k", "particles", "belief_filter")


def check_output_folder(out: str | os.PathLike, info: dict) -> None:
    """`out` must be new, empty, or a dataset of human demonstrations recorded with the same settings."""
    out = check_dataset_output(out, replace=True)
    if not (out / MANIFEST).exists():
        return
    manifest = read_manifest(out)
    for field in _MATCHED_FIELDS:
        if manifest.get(field) != info.get(field):
            raise UserError(
                f"{out} holds episodes with {field}={manifest.get(field)!r}, this session records {field}={info.get(field)!r}: "
                "teleop appends only to a human dataset of the same domain and settings; choose another --out"
            )


class TeleopSession:
    """One operator session on a B = 1 recording env: keys -> actions, steps, recorded episodes, drawing."""

    def __init__(
        self,
        env: EnvBase,
        task,
        out: str | os.PathLike,
        info: dict,
        show_truth: bool = False,
        keep_failed: bool = False,
    ):
        if tuple(env.batch_size) != (1,):
            raise ValueError(
                f"teleop drives one env: the recording env must have batch_size [1], got {list(env.batch_size)}"
            )
        if task.teleop_view is None:
            raise ValueError(f"the {task.name} task has no teleop view")
        self.env, self.domain, self.out, self.keep_failed = env, task.name, Path(out), keep_failed
        self.info = {**info, "domain": task.name, "source": "human", "demonstrator": "teleop"}
        check_output_folder(self.out, self.info)
        pygame.display.init()
        pygame.font.init()
        self.font, self.small = pygame.font.Font(None, 20), pygame.font.Font(None, 17)
        self.view = task.teleop_view(env, show_truth)
        self.bindings = {pygame.key.key_code(name): b.action for b in task.teleop_keys for name in b.keys}
        self.commands = {pygame.key.key_code(n): Command.DISCARD for n in DISCARD_KEYS}
        self.commands.update({pygame.key.key_code(n): Command.QUIT for n in QUIT_KEYS})
        self.help = key_table(task.teleop_keys)
        self.keys, self.next_keys = task.record_keys(), task.record_next_keys()
        self.saved = self.failed = self.discarded = self._unreported_discards = 0
        self.message = f"recording into {self.out}"
        self._new_episode()

    def _new_episode(self) -> None:
        self.td = self.env.reset()
        self.steps: list[TensorDictBase] = []
        self.view.on_reset(self.td)

    # ------------------------------------------------------------------ logic
    def handle_key(self, key: int, mod: int = 0) -> torch.Tensor | Command | None:
        """The env action [A] for a bound key, a Command for a session key, None for any other key."""
        if key in self.commands:
            return self.commands[key]
        if key not in self.bindings:
            return None
        return self.view.action(self.bindings[key], self.td, fine=bool(mod & pygame.KMOD_SHIFT))

    def step(self, action: torch.Tensor) -> TensorDictBase:
        """Apply one action [A], record the step; an ended episode is written if it succeeded (or with
        keep_failed), else dropped, and so is a truncated one."""
        td = self.td.clone(False).set("action", torch.as_tensor(action, dtype=torch.float32).reshape(1, -1))
        td, root = self.env.step_and_maybe_reset(td)
        record = td.select(*self.keys, "action")
        record.set("next", td.get("next").select(*self.next_keys))
        self.steps.append(record)
        self.td = root
        if bool(td["next", "done"].any()):
            metrics = td["next", "metrics"]
            success = bool(metrics["success"].any())
            outcome = f"{'SUCCESS' if success else 'FAILED'} ({self.view.outcome(metrics)})"
            if not bool(td["next", "terminated"].any()):
                self._drop(f"episode truncated after {len(self.steps)} steps: not saved")
            elif success or self.keep_failed:
                self._write_episode(success, outcome)
            else:
                self._drop(f"{outcome}: not saved (--keep-failed keeps failed episodes)")
            self.steps = []
            self.view.on_reset(self.td)
        return record

    def _write_episode(self, success: bool, outcome: str) -> None:
        episode = torch.cat(self.steps, 0)
        counts = {"successful": int(success), "failed": int(not success), "discarded": self._unreported_discards}
        manifest = write_dataset(self.out, [episode], {**self.info, **counts}, append=True)
        self._unreported_discards = 0
        self.saved += 1
        self.failed += not success
        self.message = f"{outcome}: saved episode {manifest['episodes'] - 1} ({episode.shape[0]} steps) to {self.out}"

    def _drop(self, message: str) -> None:
        self.discarded += 1
        self._unreported_discards += 1
        self.message = message

    def discard(self) -> None:
        """Drop the running episode and start a new one."""
        self._drop(f"discarded the episode after {len(self.steps)} steps")
        self._new_episode()

    # ---------------------------------------------------------------- drawing
    def draw(self, surface: pygame.Surface) -> None:
        """The scene, the belief panel with the keys, and the status bar, onto a WINDOW_SIZE surface."""
        self.view.draw_scene(surface.subsurface((0, 0, SCENE, SCENE)), self.td)
        panel = surface.subsurface((SCENE, 0, PANEL, SCENE))
        panel.fill(PANEL_BG)
        top = self.view.draw_panel(panel, self.td, self.small) + 10
        panel.blit(self.font.render("keys", True, TEXT), (8, top))
        for i, (keys, label) in enumerate(self.help):
            panel.blit(self.small.render(keys, True, TEXT), (8, top + 20 + 15 * i))
            panel.blit(self.small.render(label, True, TEXT), (100, top + 20 + 15 * i))
        bar = surface.subsurface((0, SCENE, WINDOW_SIZE[0], STATUS))
        bar.fill(PANEL_BG)
        head = (
            f"{self.domain}   saved {self.saved} ({self.failed} failed)   discarded {self.discarded}   "
            f"step {len(self.steps)}   "
        )
        bar.blit(self.font.render(head + self.view.status(self.td), True, TEXT), (8, 6))
        bar.blit(self.small.render(self.message + "   (keys: see the panel)", True, DIM), (8, 28))

    # ------------------------------------------------------------------- loop
    def run(self, events, surface: pygame.Surface | None = None) -> int:
        """Handle events until QUIT (window closed or the quit key) or the source ends; returns episodes saved.

        `surface`, if given, is redrawn after each key (and flipped when it is the display).
        """

        def redraw():
            if surface is not None:
                self.draw(surface)
                if pygame.display.get_init() and surface is pygame.display.get_surface():
                    pygame.display.flip()

        redraw()
        for event in events:
            if event.type == pygame.QUIT:
                break
            if event.type == pygame.WINDOWEXPOSED:
                redraw()
            if event.type != pygame.KEYDOWN:
                continue
            result = self.handle_key(event.key, getattr(event, "mod", 0))
            if result is Command.QUIT:
                break
            if result is Command.DISCARD:
                self.discard()
            elif result is not None:
                self.step(result)
            redraw()
        return self.saved


def pygame_events():
    """The window's event queue as an endless iterable (blocks until the next event)."""
    while True:
        yield pygame.event.wait()


def make_teleop_session(
    task,
    out,
    seed: int = 0,
    k: str | None = None,
    particles: int | None = None,
    show_truth: bool = False,
    keep_failed: bool = False,
):
    """A TeleopSession on the recording stack of `beacon collect` (one env) of `task` (a tasks.Task);
    `particles`: the stalk filter's (None: the task's default)."""
    if particles is not None and particles < 1:
        raise UserError(f"--particles must be >= 1, got {particles}")
    config = task.env_config(task.k(k))
    settings = task.recording_settings(particles=particles)
    env = task.make_recording_env(
        1, config, derive_seed(seed, 0, ENV_SEED_STREAM), derive_seed(seed, 0, DEMO_FILTER_STREAM), **settings
    )
    info = {"seed": seed, "k": task.recorded_k(k), **settings}
    return TeleopSession(env, task, out, info, show_truth=show_truth, keep_failed=keep_failed)
