"""The latched door task (Table 2): its rows, demonstration set and env stack.

Recording stack: LatchedDoorEnv + InitTracker + DoorTactile + DoorAttemptHistory +
CategoricalBelief + DoorEvents (REPLAN_EVENT_KEY, which a policy that re-plans on events reads). Feature groups (keys, size with the defaults n_bins = 12, window = 4):
  P  "proprio"                        4   end-effector x, y (cm), wrist angle (deg), gripper closed
  T  "tactile"                        6   o_H, o_D, attempt_H, attempt_D, holds latch, holds handle
  H  "attempt_history"     6 window + 1   last attempts and outcomes with latch/handle angles,
     "latch_angle"                         then the angle the latch was last set to (deg)
  B  "belief"                  2 n_bins   latch then handle histogram (CategoricalBelief)
  O  ("truth","thresholds")           2   the hidden signed thresholds (deg): the oracle
A row is named by its groups: P 4, PTH 35, PTHB 59 (BEACON), PTHBO 61, PTHO 37 numbers.

The history holds the latch's set angle besides the attempts: the latch keeps the angle the robot
turned it to, so it is the robot's own record of the interaction, not hidden state. Without it,
"go to the latch" and "go to the handle" look the same to every row until the first handle attempt
(the attempts record the latch angle only when the handle is tried); the handle needs no such entry,
since it springs back to 0 when released. P stays the paper's proprioception-only baseline.
Door rows re-plan on events (a grasp change, an attempt outcome: DoorEvents), so a chunk never
carries an attempt on past the outcome that the belief has already taken in (docs/door_levers.md).

TASK, the registered task, adds its demonstrators (experts/), the metrics of evaluated episodes and the
frames of its episode videos (the scene beside the belief), and the teleop view.
"""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, TransformedEnv

from beacon_rl import experts
from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.experts.teleop_keys import DOOR_KEYS
from beacon_rl.tasks.row_spec import DemoSet, RowSpec
from beacon_rl.tasks.stats import episode_outcomes, mean_steps, mean_value, rate_with_interval
from beacon_rl.tasks.tables import figure_cell, rate_cell, seeds_cell
from beacon_rl.tasks.task import ENTROPY, FONT_PX, Task, get_row
from beacon_rl.transforms.categorical_belief import CategoricalBelief
from beacon_rl.transforms.contact_events import REPLAN_EVENT_KEY  # a task attribute: tasks.eval_stack reads it
from beacon_rl.transforms.door_features import EVENT_SIZE, DoorAttemptHistory, DoorEvents, DoorTactile

# the keys of each feature group, in the order they enter the observation
GROUP_KEYS = {
    "P": ("proprio",),
    "T": ("tactile",),
    "H": ("attempt_history", "latch_angle"),
    "B": ("belief",),
    "O": (("truth", "thresholds"),),
}
# the door rows' policy settings over DiffusionPolicyConfig's defaults
POLICY_DEFAULTS = {"replan_on_events": True}

# the oracle rows (O) learn from a demonstrator that reads the thresholds, the others from the belief reader
DEMO_SETS = {"door_belief": DemoSet("door", "belief", None), "door_oracle": DemoSet("door", "oracle", None)}

_PAPER = {
    "P": ("DP (baseline)", {"SR": 30, "T_exec": 341, "dtheta_H": 0.1, "dtheta_L": 0.9, "N_grasp": 7.3}),
    "PTH": ("+ tactile, history", {"SR": 55, "T_exec": 254, "dtheta_H": 0.1, "dtheta_L": 0.1, "N_grasp": 3.5}),
    "PTHB": ("+ belief (BEACON)", {"SR": 85, "T_exec": 225, "dtheta_H": 0.1, "dtheta_L": 0.0, "N_grasp": 3.3}),
    "PTHBO": ("+ oracle", {"SR": 80, "T_exec": 191, "dtheta_H": 0.0, "dtheta_L": 0.2, "N_grasp": 2.3}),
    "PTHO": ("- belief (oracle)", {"SR": 80, "T_exec": 222, "dtheta_H": 0.0, "dtheta_L": 0.1, "N_grasp": 2.9}),
}


def make_row(name: str, label: str = "", paper: dict | None = None) -> RowSpec:
    """The row whose inputs are the groups its name spells (e.g. "PTHB"); rows with O learn from the oracle."""
    unknown = sorted(set(name) - set(GROUP_KEYS))
    if unknown:
        raise ValueError(f"door row {name!r}: unknown feature groups {unknown}; known: {''.join(GROUP_KEYS)}")
    demos = "door_oracle" if "O" in name else "door_belief"
    keys = tuple(key for group in name for key in GROUP_KEYS[group])
    return RowSpec(name, "door", keys, demos, label, paper or {}, policy_defaults=POLICY_DEFAULTS)


ROWS = tuple(make_row(name, label, paper) for name, (label, paper) in _PAPER.items())

EXTRA_KEYS = ("grasp", "latch_angle", "handle_angle", ("belief_info", "entropy"))
EXTRA_NEXT_KEYS = ()
# the DART sigma of the demonstrations by default (docs/door_levers.md: 0.1 helped every PTHB row measured)
ACTION_NOISE = 0.1


def observation_size(row: str, n_bins: int = 12, window: int = 4) -> int:
    """Length of the row's "observation" vector."""
    sizes = {"P": 4, "T": 6, "H": EVENT_SIZE * window + 1, "B": 2 * n_bins, "O": 2}
    return sum(sizes[group] for group in row)


def env_config() -> LatchedDoorConfig:
    return LatchedDoorConfig()


def belief_transforms(epsilon: float, n_bins: int = 12, window: int = 4) -> list:
    """The T, H and B feature groups (P and O come from the env itself)."""
    return [DoorTactile(), DoorAttemptHistory(window), CategoricalBelief(n_bins, epsilon)]


def make_recording_env(
    num_envs: int, config: LatchedDoorConfig, seed: int, n_bins: int = 12, window: int = 4, device=None
):
    """The batched recording stack (see the module docstring) on `device` (None: torch's default)."""
    base = LatchedDoorEnv(config, num_envs=num_envs, seed=seed, device=device)
    transforms = [InitTracker(), *belief_transforms(config.epsilon, n_bins, window), DoorEvents(REPLAN_EVENT_KEY)]
    return TransformedEnv(base, Compose(*transforms))


METRIC_NAMES = (
    "episodes",
    "success_rate",
    "success_ci95",
    "steps_mean",
    "dtheta_H_mean",
    "dtheta_L_mean",
    "n_grasp_mean",
    "success_per_episode",
)


def metrics(episodes: list, config=None) -> dict:
    """METRIC_NAMES over the episodes (experiments/evaluate.py says what they are; `config` unused)."""
    final = episode_outcomes(episodes).get("metrics")
    success, success_ci = rate_with_interval(final.get("success"))
    return {
        "episodes": len(episodes),
        "success_rate": success,
        "success_ci95": success_ci,
        "steps_mean": mean_steps(episodes),
        "dtheta_H_mean": mean_value(final.get("dtheta_H")),
        "dtheta_L_mean": mean_value(final.get("dtheta_L")),
        "n_grasp_mean": mean_value(final.get("n_grasp")),
        "success_per_episode": final.get("success").reshape(-1).int().tolist(),
    }


def summary(m: dict) -> list[str]:
    """The columns of a results table after the success rate."""
    return [
        f"T_exec {m['steps_mean']:6.1f}",
        f"dH/dL {m['dtheta_H_mean']:.1f}/{m['dtheta_L_mean']:.1f} deg",
        f"N_grasp {m['n_grasp_mean']:.2f}",
    ]


def results_table(results: dict) -> list[str]:
    """Table 2 in results.md: each cell 'ours (paper)'."""
    lines = [
        "| Model | Features | SR % | SR by seed | Demo SR | T_exec | dtheta_H / dtheta_L (deg) | N_grasp |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, m in results["rows"].items():
        row, p = get_row(name), get_row(name).paper
        lines.append(
            f"| {row.label} | {name} | {rate_cell(m, 'success_rate', 'success_ci95', p['SR'])} | "
            f"{seeds_cell(m)} | {figure_cell(m['steps_mean'], p['T_exec'])} | {m['dtheta_H_mean']:.1f} / "
            f"{m['dtheta_L_mean']:.1f} ({p['dtheta_H']} / {p['dtheta_L']}) | "
            f"{figure_cell(m['n_grasp_mean'], p['N_grasp'], '{:.2f}')} |"
        )
    return lines


HELD = {0: "nothing", 1: "the latch", 2: "the handle"}
LEGEND = "left: latch (green once unlocked), handle, gripper; right: the belief"


def status_line(episode: TensorDictBase, t: int) -> str:
    """The video's status at step t: the step, what the gripper holds and what its last attempt did, the entropy."""
    entropy = f"belief entropy {float(episode.get(ENTROPY)[t].reshape(())):.2f} nats"
    attempt = ""
    for key, outcome, name in (("attempt_H", "o_H", "handle turn"), ("attempt_D", "o_D", "pull")):
        if bool(episode.get(key)[t].reshape(())):
            attempt = f", {name} {'worked' if bool(episode.get(outcome)[t].reshape(())) else 'failed'}"
    return f"step {t} | holds {HELD[int(episode.get('grasp')[t].reshape(()))]}{attempt} | {entropy}"


def outcome_line(episode: TensorDictBase) -> tuple[str, bool]:
    """Why a finished episode ended, with its grasps, and whether that is a success."""
    final, steps = episode.get("next")[-1], episode.shape[0]
    outcome = final.get("metrics")
    if bool(final.get("terminated").reshape(())):
        n_grasp = int(outcome.get("n_grasp").reshape(()))
        return f"door opened after {steps} steps, {n_grasp} grasps", bool(outcome.get("success").reshape(()))
    return f"truncated at {steps} steps: the door is still closed", False


def belief_panel(belief: torch.Tensor, n_bins: int, width: int, height: int) -> np.ndarray:
    """Bar charts of the latch (top) and handle (bottom) histograms [2 n_bins], CW bins left of CCW ones."""
    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw, font = ImageDraw.Draw(image), ImageFont.load_default(size=FONT_PX)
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


def frames(episode: TensorDictBase, config, size: int, n_bins: int = 12) -> list[np.ndarray]:
    """One RGB frame per step of an episode: the scene and, right of it, the belief."""
    from beacon_rl.envs.door_render import render_door
    from beacon_rl.envs.latched_door import past_threshold

    proprio = episode.get("proprio")
    door_angle = config.door_pull_step * episode.get("o_D").reshape(-1).float().cumsum(0)
    latch, handle = episode.get("latch_angle").reshape(-1), episode.get("handle_angle").reshape(-1)
    latch_threshold = episode.get(("truth", "thresholds"))[:, 0]
    unlocked = past_threshold(latch, latch_threshold)
    out = []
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
        out.append(np.concatenate((scene, belief_panel(episode.get("belief")[t], n_bins, size, size)), 1))
    return out


def teleop_view(env, show_truth: bool):
    from beacon_rl.experts.teleop import DoorView  # pygame: loaded by the teleop GUI only

    return DoorView(env, show_truth)


TASK = Task(
    name="door",
    env_config=lambda k=None: env_config(),
    recording_stack=lambda num_envs, config, seed, filter_seed=0, device=None: make_recording_env(
        num_envs, config, seed, device=device
    ),
    own_rows=ROWS,
    demo_sets=DEMO_SETS,
    demonstrators=experts.DOOR_DEMONSTRATORS,
    scripted_policies=experts.DOOR_SCRIPTED_POLICIES,
    metrics=metrics,
    metric_names=METRIC_NAMES,
    extra_keys=EXTRA_KEYS,
    extra_next_keys=EXTRA_NEXT_KEYS,
    action_noise=ACTION_NOISE,
    event_key=REPLAN_EVENT_KEY,
    frames=frames,
    status_line=status_line,
    outcome_line=outcome_line,
    legend=LEGEND,
    summary=summary,
    results_table=results_table,
    teleop_view=teleop_view,
    teleop_keys=DOOR_KEYS,
    showcase_row="PTHB",
    paired_rows=(("PTHB", "PTH"), ("PTHB", "P")),
    dagger_rows=("PTHB", "PTHBO", "PTHO"),
)
