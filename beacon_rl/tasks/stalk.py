"""The stalk alignment task (Table 1): its rows, demonstration sets and env stacks.

Recording stack: StalkAlignEnv (its k) + InitTracker + StepCounter + ParticleBelief + GaussianSummary +
the gripper-frame views (transforms/gripper_frame.py) + ContactEvents (REPLAN_EVENT_KEY, which a policy
that re-plans on events reads). It computes every input any stalk row reads:
gripper, contact, the particle set, the 27D world-frame Gaussian "belief", ("prior", "estimate"),
("truth", "state"), and their views relative to the gripper under "gripper_frame"; rows pick
theirs by key. Every row reads the gripper-frame view by default (the actions act in that frame);
`beacon_world` is BEACON on the paper's world-frame 27D summary, the ablation of that choice.

TASK, the registered task, adds its demonstrators (experts/), the metrics of evaluated episodes and the
frames of its episode videos (the particle cloud drawn), and the teleop view.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv

from beacon_rl import experts
from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv
from beacon_rl.experts.teleop_keys import STALK_KEYS
from beacon_rl.files import UserError
from beacon_rl.tasks.calibration import FAILURES, as_stalk_state, failure_classes
from beacon_rl.tasks.row_spec import DemoSet, RowSpec
from beacon_rl.tasks.stats import (
    entropy_trace,
    episode_outcomes,
    mean_steps,
    mean_value,
    rate_with_interval,
    running_mean_std,
)
from beacon_rl.tasks.tables import figure_cell, rate_cell, seeds_cell
from beacon_rl.tasks.task import ENTROPY, Task, get_row
from beacon_rl.transforms.contact_events import REPLAN_EVENT_KEY, ContactEvents  # the key: a task attribute
from beacon_rl.transforms.gaussian_summary import GaussianSummary
from beacon_rl.transforms.gripper_frame import GRIPPER_FRAME, GripperFrameGaussian, GripperFrameState
from beacon_rl.transforms.particle_belief import ParticleBelief

GRIPPER, CONTACT, STEP_COUNT = "gripper", "contact", "step_count"
ESTIMATE, TRUTH, GAUSSIAN = ("prior", "estimate"), ("truth", "state"), "belief"
G_ESTIMATE, G_TRUTH, G_GAUSSIAN = ((GRIPPER_FRAME, name) for name in ("estimate", "truth", "belief"))
PARTICLES = (("particles", "states"), ("particles", "weights"))

DEMO_SETS = {
    "stalk_belief_mixed": DemoSet("stalk", "belief", "0:1"),
    "stalk_belief_k1": DemoSet("stalk", "belief", "1.0"),
    "stalk_privileged": DemoSet("stalk", "privileged", "1.0"),  # k only moves the start pose: match k = 1 eval
    # the mixed set's scenes recorded through the paper's filter (eq. 1 as written: BELIEF_FILTERS["paper"])
    "stalk_belief_mixed_paper": DemoSet("stalk", "belief", "0:1", {"belief_filter": "paper"}),
}

ROWS = (
    RowSpec("init_estimate", "stalk", (GRIPPER, CONTACT, G_ESTIMATE), "stalk_belief_mixed", "Init Est. -> Init Est. (6D)",
            {"SR": 20, "Ins": 50, "Steps": 278, "Dist": 4.3, "Align": 31.3}),
    RowSpec("belief_k1", "stalk", (GRIPPER, CONTACT, G_GAUSSIAN), "stalk_belief_k1", "Belief k=1.0 -> Belief (27D)",
            {"SR": 50, "Ins": 70, "Steps": 231, "Dist": 2.0, "Align": 18.0}),
    RowSpec("beacon", "stalk", (GRIPPER, CONTACT, G_GAUSSIAN), "stalk_belief_mixed", "Belief k in [0,1] (BEACON) -> Belief (27D)",
            {"SR": 80, "Ins": 100, "Steps": 139, "Dist": 1.4, "Align": 11.9}),
    RowSpec("beacon_world", "stalk", (GRIPPER, CONTACT, GAUSSIAN), "stalk_belief_mixed",
            "BEACON, world-frame mean + covariance (the paper's input)",
            {"SR": 80, "Ins": 100, "Steps": 139, "Dist": 1.4, "Align": 11.9}),
    RowSpec("belief_transformer", "stalk", (GRIPPER, CONTACT), "stalk_belief_mixed", "Belief (transformer) -> Belief (128D)",
            {"SR": 80, "Ins": 90, "Steps": 137, "Dist": 2.3, "Align": 17.5}, window_keys=PARTICLES,
            condition="particle_set", condition_kwargs={"num_particles": 64, "gripper_frame": True}),
    RowSpec("privileged", "stalk", (GRIPPER, CONTACT, G_TRUTH), "stalk_privileged", "Privileged -> Privileged (6D)",
            {"SR": 100, "Ins": 100, "Steps": 73, "Dist": 1.2, "Align": 4.1}),
    RowSpec("privileged_on_init_estimate", "stalk", (GRIPPER, CONTACT, G_TRUTH), "stalk_privileged",
            "Privileged -> Init Est. (6D)", {"SR": 30, "Ins": 80, "Steps": 146, "Dist": 2.9, "Align": 26.7},
            eval_keys=(GRIPPER, CONTACT, G_ESTIMATE), trained_as="privileged"),
    # BEACON trained and tested with the paper's likelihood: its demonstrations' filter, which its checkpoints
    # keep and its evaluations run; the paper has no such row (the full reproduction runs it)
    RowSpec("beacon_paper_likelihood", "stalk", (GRIPPER, CONTACT, G_GAUSSIAN), "stalk_belief_mixed_paper",
            "BEACON, the paper's eq. 1 filter in training and test"),
)  # fmt: skip
# the test protocol of `beacon reproduce`: k drawn per episode in [0, 1], the same episodes for every row; every
# row also at k = 1. The paper does not state its test k; its BEACON row (80% SR, 100% insertion, 139 steps)
# matches the shipped BEACON at k ~ U[0, 1] (82%, 95%, 165 steps on 100 episodes), not at k = 1 (68%)
TEST_K = "0:1"

# recorded besides the rows' inputs: what the demonstrators and the analyses read
EXTRA_KEYS = (
    ESTIMATE,
    TRUTH,
    STEP_COUNT,
    "contacts",
    ("prior", "std"),
    ("prior", "k"),
    ("belief_info", "entropy"),
    ("belief_info", "ess"),
)
EXTRA_NEXT_KEYS = ("contacts",)
# the DART sigma of the demonstrations by default: noise at 0.3 cost the policies insertions (docs/imitation_levers.md)
ACTION_NOISE = 0.0


def parse_k(k: str | float | None) -> float | tuple[float, float]:
    """The k the env config takes: "1.0" -> 1.0, "0:1" -> (0.0, 1.0); None -> 1.0. Values lie in [0, 1], LO <= HI."""
    text = "1.0" if k is None else str(k)
    try:
        parts = [float(v) for v in text.split(":")]
    except ValueError:
        parts = []
    if not 1 <= len(parts) <= 2 or not all(0.0 <= v <= 1.0 for v in parts) or parts[0] > parts[-1]:
        raise UserError(
            f"k must be a number in [0, 1] or a range LO:HI with 0 <= LO <= HI <= 1 such as 0:1, got {text!r}"
        )
    return parts[0] if len(parts) == 1 else (parts[0], parts[1])


def env_config(k=None) -> StalkAlignConfig:
    """The base env config of a recording or evaluation at noise scale k (default 1.0)."""
    return StalkAlignConfig(k=1.0 if k is None else k)


# the stalk filter's settings by name (ParticleFilter fields, docs/belief.md). Datasets and checkpoints record
# theirs; those made before the choice existed ran "paper" (eq. 1 as written, every reading taken in).
BELIEF_FILTERS = {
    "calibrated": {},
    "paper": {"likelihood": "paper", "roughening": 0.1, "repeat_tolerance": 0.0},
}
DEFAULT_FILTER, LEGACY_FILTER = "calibrated", "paper"


def check_belief_filter(name: str) -> str:
    if name not in BELIEF_FILTERS:
        raise UserError(f"unknown belief filter {name!r}; choose one of {', '.join(BELIEF_FILTERS)}")
    return name


def belief_transforms(
    particles: int = 1000, filter_seed: int = 0, gripper=None, belief_filter: str = DEFAULT_FILTER
) -> list:
    """The belief the stalk's policies read: the particle filter (settings `belief_filter`) and its Gaussian summary."""
    settings = BELIEF_FILTERS[check_belief_filter(belief_filter)]
    return [ParticleBelief(particles, seed=filter_seed, gripper=gripper, **settings), GaussianSummary()]


def representation_transforms() -> list:
    """The gripper-frame views of the estimate, the truth and the Gaussian summary (after belief_transforms)."""
    return [GripperFrameState(ESTIMATE, G_ESTIMATE), GripperFrameState(TRUTH, G_TRUTH), GripperFrameGaussian(GAUSSIAN)]


def make_recording_env(
    num_envs: int,
    config: StalkAlignConfig,
    seed: int,
    filter_seed: int = 0,
    particles: int = 1000,
    belief_filter: str = DEFAULT_FILTER,
    device=None,
) -> TransformedEnv:
    """The batched recording stack (see the module docstring) on `device` (None: torch's default)."""
    base = StalkAlignEnv(config, num_envs=num_envs, seed=seed, device=device)
    beliefs = belief_transforms(particles, filter_seed, config.gripper, belief_filter)
    transforms = [*beliefs, *representation_transforms()]
    # StepCounter: the step t (int64 [1]) the demonstrator's forced commit depends on, as a readable input
    return TransformedEnv(base, Compose(InitTracker(), StepCounter(), *transforms, ContactEvents(REPLAN_EVENT_KEY)))


METRIC_NAMES = (
    "episodes",
    "success_rate",
    "success_ci95",
    "insertion_rate",
    "insertion_ci95",
    "steps_mean",
    "dist_cm_mean",
    "align_deg_mean",
    "contacts_mean",
    "entropy_per_step",
    "entropy_final_mean",
    "never_deployed_rate",
    "belief_wrong_rate",
    "motor_rate",
    "success_per_episode",
)
# ("next", ...) keys an evaluation keeps besides the recorded ones, for the failure classes
FINAL_KEYS = (GAUSSIAN, GRIPPER, TRUTH)


def metrics(episodes: list, config=None) -> dict:
    """METRIC_NAMES over the episodes (experiments/evaluate.py says what they are); `config` (default the
    domain's) gives the success thresholds the failure classes test the belief mean against."""
    final = episode_outcomes(episodes)
    outcome = final.get("metrics")
    gripper = final.get(GRIPPER)
    pose = torch.stack((gripper[:, 0], gripper[:, 1], torch.atan2(gripper[:, 3], gripper[:, 2])), -1)
    classes = failure_classes(
        final.get(TRUTH),
        as_stalk_state(final.get(GAUSSIAN)[:, :6]),
        pose,
        outcome.get("deployed").reshape(-1),
        outcome.get("success").reshape(-1),
        env_config() if config is None else config,
    )
    success, success_ci = rate_with_interval(outcome.get("success"))
    inserted, inserted_ci = rate_with_interval(outcome.get("inserted"))
    entropy_mean, _, _ = running_mean_std([entropy_trace(ep) for ep in episodes])
    return {
        "episodes": len(episodes),
        "success_rate": success,
        "success_ci95": success_ci,
        "insertion_rate": inserted,
        "insertion_ci95": inserted_ci,
        "steps_mean": mean_steps(episodes),
        "dist_cm_mean": mean_value(outcome.get("dist_cm")),
        "align_deg_mean": mean_value(outcome.get("align_deg")),
        "contacts_mean": mean_value(final.get("contacts")),
        "entropy_per_step": entropy_mean.tolist(),
        "entropy_final_mean": mean_value(final.get(ENTROPY)),
        **{f"{name}_rate": mean_value(classes[name]) for name in FAILURES},
        "success_per_episode": outcome.get("success").reshape(-1).int().tolist(),
    }


def summary(m: dict) -> list[str]:
    """The columns of a results table after the success rate."""
    return [
        f"Ins {m['insertion_rate']:6.1%}",
        f"steps {m['steps_mean']:6.1f}",
        f"dist {m['dist_cm_mean']:5.2f} cm",
        f"align {m['align_deg_mean']:5.1f} deg",
        f"contacts {m['contacts_mean']:5.2f}",
        f"H_end {m['entropy_final_mean']:6.2f}",
    ]


def results_table(results: dict) -> list[str]:
    """Table 1 in results.md: each cell 'ours (paper)', the rows at the test protocol's k and at k = 1, and
    the failure classes."""
    lines = [
        f"Test protocol: k drawn per episode in [{results['test_k'].replace(':', ', ')}]; 'SR at k = 1': the same",
        "policies on the same episodes at k = 1 (rows_at_k1). Failures, as shares of all episodes: never",
        "deployed / deployed on a wrong belief / deployed off its own belief (docs/belief.md).",
        "",
        "| Train -> Infer | SR % | SR by seed | Demo SR | SR at k = 1 | Ins % | Steps | Dist (cm) | Align (deg) | "
        "Failures % |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in results["rows"].items():
        row, k1 = get_row(name), results["rows_at_k1"][name]
        p = row.paper
        failures = " / ".join(f"{100 * m[f'{c}_rate']:.0f}" for c in FAILURES)
        lines.append(
            f"| {row.label} (`{name}`) | {rate_cell(m, 'success_rate', 'success_ci95', p.get('SR'))} | "
            f"{seeds_cell(m)} | {rate_cell(k1, 'success_rate', 'success_ci95', p.get('SR'))} | "
            f"{rate_cell(m, 'insertion_rate', 'insertion_ci95', p.get('Ins'))} | "
            f"{figure_cell(m['steps_mean'], p.get('Steps'))} | "
            f"{figure_cell(m['dist_cm_mean'], p.get('Dist'), '{:.2f}')} | "
            f"{figure_cell(m['align_deg_mean'], p.get('Align'))} | {failures} |"
        )
    return lines


CONTACTS = {-1: "none", 0: "left finger", 1: "palm", 2: "right finger"}
LEGEND = "green: stalk, blue dashes: estimate, orange: particles"


def status_line(episode: TensorDictBase, t: int) -> str:
    """The video's status at step t: the step, the contact, the belief entropy."""
    entropy = f"belief entropy {float(episode.get(ENTROPY)[t].reshape(())):.2f} nats"
    return f"step {t} | contact: {CONTACTS[int(episode.get(CONTACT)[t].reshape(()))]} | {entropy}"


def outcome_line(episode: TensorDictBase) -> tuple[str, bool]:
    """Why a finished episode ended, with its final errors, and whether that is a success."""
    final, steps = episode.get("next")[-1], episode.shape[0]
    outcome = final.get("metrics")
    success = bool(outcome.get("success").reshape(()))
    if not bool(final.get("terminated").reshape(())):
        return f"truncated at {steps} steps: never deployed", False
    dist, align = float(outcome.get("dist_cm").reshape(())), float(outcome.get("align_deg").reshape(()))
    errors = f"dist {dist:.1f} cm, align {align:.1f}\N{DEGREE SIGN}"
    if success:
        return f"success after {steps} steps: {errors}", True
    missed = "missed" if bool(outcome.get("inserted").reshape(())) else "off the stalk"  # the sensor ray's end
    return f"{missed} after {steps} steps: {errors}", False


def frames(episode: TensorDictBase, config, size: int) -> list[np.ndarray]:
    """One RGB frame per step of an episode recorded with its particle set."""
    from beacon_rl.envs.stalk_render import render_stalk

    g = episode.get(GRIPPER).double()
    pose = torch.stack((g[:, 0], g[:, 1], torch.atan2(g[:, 3], g[:, 2])), -1)
    # one view for the whole episode (the gripper's path and the stalk, 4 cm margin): a still background
    # lets the GIF store only what changes between frames
    points = torch.cat((pose[:, :2], episode.get(TRUTH)[:1, :2].double()))
    low, high = points.amin(0), points.amax(0)
    view_centre, view_half = ((low + high) / 2).tolist(), max(18.0, float((high - low).max()) / 2 + 4.0)
    has_particles = PARTICLES[0] in episode.keys(True)
    out = []
    for t in range(episode.shape[0]):
        out.append(
            render_stalk(
                pose=pose[t],
                truth_state=episode.get(TRUTH)[t],
                contact=int(episode.get(CONTACT)[t, 0]),
                geometry=config.gripper,
                estimate=episode.get(ESTIMATE)[t],
                particles=episode.get(PARTICLES[0])[t] if has_particles else None,
                weights=episode.get(PARTICLES[1])[t] if has_particles else None,
                size=size,
                view_half_size=view_half,
                view_centre=view_centre,
            )
        )
    return out


def teleop_view(env, show_truth: bool):
    from beacon_rl.experts.teleop import StalkView  # pygame: loaded by the teleop GUI only

    return StalkView(env, show_truth)


TASK = Task(
    name="stalk",
    env_config=env_config,
    recording_stack=make_recording_env,
    own_rows=ROWS,
    demo_sets=DEMO_SETS,
    demonstrators=experts.STALK_DEMONSTRATORS,
    scripted_policies=experts.STALK_SCRIPTED_POLICIES,
    metrics=metrics,
    metric_names=METRIC_NAMES,
    final_keys=FINAL_KEYS,
    extra_keys=EXTRA_KEYS,
    extra_next_keys=EXTRA_NEXT_KEYS,
    action_noise=ACTION_NOISE,
    event_key=REPLAN_EVENT_KEY,
    parse_k=parse_k,
    default_k="1.0",
    settings={"particles": 1000, "belief_filter": DEFAULT_FILTER},
    check_settings=lambda settings: check_belief_filter(settings["belief_filter"]),
    frames=frames,
    status_line=status_line,
    outcome_line=outcome_line,
    legend=LEGEND,
    summary=summary,
    results_table=results_table,
    teleop_view=teleop_view,
    teleop_keys=STALK_KEYS,
    showcase_row="beacon",
    test_protocols={"": TEST_K, "_k1": "1.0"},
    paired_rows=(("beacon", "belief_k1"), ("beacon", "init_estimate"), ("beacon", "beacon_paper_likelihood")),
    dagger_rows=("beacon",),
)
