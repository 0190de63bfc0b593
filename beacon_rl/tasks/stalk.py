"""The stalk alignment task (Table 1): its rows, demonstration sets and env stacks.

Recording stack: StalkAlignEnv (its k) + InitTracker + StepCounter + ParticleBelief + GaussianSummary +
the gripper-frame views (transforms/gripper_frame.py) + ContactEvents (REPLAN_EVENT_KEY, which a policy
that re-plans on events reads). It computes every input any stalk row reads:
gripper, contact, the particle set, the 27D world-frame Gaussian "belief", ("prior", "estimate"),
("truth", "state"), and their views relative to the gripper under "gripper_frame"; rows pick
theirs by key. Every row reads the gripper-frame view by default (the actions act in that frame);
`beacon_world` is BEACON on the paper's world-frame 27D summary, the ablation of that choice.
"""

from __future__ import annotations

from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv

from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv
from beacon_rl.files import UserError
from beacon_rl.tasks.row_spec import DemoSet, RowSpec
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
)  # fmt: skip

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
