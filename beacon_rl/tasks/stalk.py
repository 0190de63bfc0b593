"""The stalk alignment task (Table 1): its rows, demonstration sets and env stacks.

Recording stack: StalkAlignEnv (its k) + InitTracker + ParticleBelief + GaussianSummary. It
computes every input any stalk row reads: gripper, contact, the particle set, the 27D Gaussian
"belief", ("prior", "estimate") and ("truth", "state"); rows pick theirs by key.
"""

from __future__ import annotations

from torchrl.envs import Compose, InitTracker, TransformedEnv

from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv
from beacon_rl.files import UserError
from beacon_rl.tasks.row_spec import DemoSet, RowSpec
from beacon_rl.transforms.gaussian_summary import GaussianSummary
from beacon_rl.transforms.particle_belief import ParticleBelief

GRIPPER, CONTACT = "gripper", "contact"
ESTIMATE, TRUTH, GAUSSIAN = ("prior", "estimate"), ("truth", "state"), "belief"
PARTICLES = (("particles", "states"), ("particles", "weights"))

DEMO_SETS = {
    "stalk_belief_mixed": DemoSet("stalk", "belief", "0:1"),
    "stalk_belief_k1": DemoSet("stalk", "belief", "1.0"),
    "stalk_privileged": DemoSet("stalk", "privileged", "1.0"),  # k only moves the start pose: match k = 1 eval
}

ROWS = (
    RowSpec("init_estimate", "stalk", (GRIPPER, CONTACT, ESTIMATE), "stalk_belief_mixed", "Init Est. -> Init Est. (6D)",
            {"SR": 20, "Ins": 50, "Steps": 278, "Dist": 4.3, "Align": 31.3}),
    RowSpec("belief_k1", "stalk", (GRIPPER, CONTACT, GAUSSIAN), "stalk_belief_k1", "Belief k=1.0 -> Belief (27D)",
            {"SR": 50, "Ins": 70, "Steps": 231, "Dist": 2.0, "Align": 18.0}),
    RowSpec("beacon", "stalk", (GRIPPER, CONTACT, GAUSSIAN), "stalk_belief_mixed", "Belief k in [0,1] (BEACON) -> Belief (27D)",
            {"SR": 80, "Ins": 100, "Steps": 139, "Dist": 1.4, "Align": 11.9}),
    RowSpec("belief_transformer", "stalk", (GRIPPER, CONTACT), "stalk_belief_mixed", "Belief (transformer) -> Belief (128D)",
            {"SR": 80, "Ins": 90, "Steps": 137, "Dist": 2.3, "Align": 17.5}, window_keys=PARTICLES,
            condition="particle_set", condition_kwargs={"num_particles": 64}),
    RowSpec("privileged", "stalk", (GRIPPER, CONTACT, TRUTH), "stalk_privileged", "Privileged -> Privileged (6D)",
            {"SR": 100, "Ins": 100, "Steps": 73, "Dist": 1.2, "Align": 4.1}),
    RowSpec("privileged_on_init_estimate", "stalk", (GRIPPER, CONTACT, TRUTH), "stalk_privileged",
            "Privileged -> Init Est. (6D)", {"SR": 30, "Ins": 80, "Steps": 146, "Dist": 2.9, "Align": 26.7},
            eval_keys=(GRIPPER, CONTACT, ESTIMATE), trained_as="privileged"),
)  # fmt: skip

# recorded besides the rows' inputs: what the demonstrators and the analyses read
EXTRA_KEYS = ("contacts", ("prior", "std"), ("prior", "k"), ("belief_info", "entropy"), ("belief_info", "ess"))
EXTRA_NEXT_KEYS = ("contacts",)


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


def belief_transforms(particles: int = 1000, filter_seed: int = 0, gripper=None) -> list:
    """The belief the stalk's policies read: the particle filter and its Gaussian summary."""
    return [ParticleBelief(particles, seed=filter_seed, gripper=gripper), GaussianSummary()]


def make_recording_env(
    num_envs: int, config: StalkAlignConfig, seed: int, filter_seed: int = 0, particles: int = 1000
) -> TransformedEnv:
    """The batched recording stack (see the module docstring)."""
    base = StalkAlignEnv(config, num_envs=num_envs, seed=seed)
    return TransformedEnv(base, Compose(InitTracker(), *belief_transforms(particles, filter_seed, config.gripper)))
