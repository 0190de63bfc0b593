"""The env + transform stack demonstrations are recorded with, and the keys each step records.

One stack per domain computes every input any row of that domain trains on, so all rows
of a domain train from the same dataset:
- stalk: StalkAlignEnv (its k) + InitTracker + ParticleBelief + GaussianSummary: gripper,
  contact, the particle set, the 27D Gaussian "belief", ("prior", "estimate"), ("truth", "state");
- door: LatchedDoorEnv + InitTracker + DoorTactile + DoorAttemptHistory + CategoricalBelief:
  the P, T, H, B, O groups of Table 2.
The recorded keys are the union of the rows' train, eval and window keys plus what the
demonstrators and the analyses read (grasp state, entropies, contact counts).
"""

from __future__ import annotations

from torchrl.envs import Compose, InitTracker, TransformedEnv

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.experiments.rollouts import DEFAULT_NEXT_KEYS
from beacon_rl.experiments.rows import ROWS

DOMAINS = ("stalk", "door")
_EXTRA_KEYS = {
    "stalk": ("contacts", ("prior", "std"), ("prior", "k"), ("belief_info", "entropy"), ("belief_info", "ess")),
    "door": ("grasp", "latch_angle", "handle_angle", ("belief_info", "entropy")),
}
_NEXT_KEYS = {"stalk": (*DEFAULT_NEXT_KEYS, "contacts"), "door": DEFAULT_NEXT_KEYS}


def _check_domain(domain: str) -> None:
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; choose one of {', '.join(DOMAINS)}")


def record_keys(domain: str) -> tuple:
    """Keys at t that each recorded step holds (besides "action" and the ("next", ...) outcomes)."""
    _check_domain(domain)
    keys = []
    for row in ROWS.values():
        if row.domain == domain:
            keys += [*row.train_keys, *(row.eval_keys or ()), *row.window_keys]
    keys += _EXTRA_KEYS[domain]
    return tuple(dict.fromkeys(keys))


def record_next_keys(domain: str) -> tuple:
    """("next", ...) entries each recorded step holds: reward, done flags, metrics (+ contact count)."""
    _check_domain(domain)
    return _NEXT_KEYS[domain]


def parse_k(k: str | float | None, domain: str):
    """The stalk's k as the env config takes it: "1.0" -> 1.0, "0:1" -> (0.0, 1.0); None for the door."""
    _check_domain(domain)
    if domain == "door":
        if k is not None:
            raise ValueError(f"k (the initial-estimate noise scale) is a stalk setting; the door takes none, got {k!r}")
        return None
    text = "1.0" if k is None else str(k)
    try:
        parts = [float(v) for v in text.split(":")]
    except ValueError:
        raise ValueError(f"k must be a number in [0, 1] or a range LO:HI such as 0:1, got {text!r}") from None
    if len(parts) > 2:
        raise ValueError(f"k must be a number in [0, 1] or a range LO:HI such as 0:1, got {text!r}")
    return parts[0] if len(parts) == 1 else (parts[0], parts[1])


def env_config(domain: str, k=None):
    """The base env config of a recording (the stalk's with its k)."""
    _check_domain(domain)
    if domain == "door":
        return LatchedDoorConfig()
    from beacon_rl.envs.stalk_align import StalkAlignConfig

    return StalkAlignConfig(k=1.0 if k is None else k)


def make_recording_env(
    domain: str, num_envs: int, config, seed: int, filter_seed: int = 0, particles: int = 1000, n_bins: int = 12
) -> TransformedEnv:
    """The batched recording stack of `domain`; `particles` (N) and `filter_seed` are the stalk filter's."""
    _check_domain(domain)
    if domain == "door":
        from beacon_rl.transforms.categorical_belief import CategoricalBelief
        from beacon_rl.transforms.door_features import DoorAttemptHistory, DoorTactile

        base = LatchedDoorEnv(num_envs, config, seed=seed)
        return TransformedEnv(
            base, Compose(InitTracker(), DoorTactile(), DoorAttemptHistory(), CategoricalBelief(n_bins, config.epsilon))
        )
    from beacon_rl.envs.stalk_align import StalkAlignEnv
    from beacon_rl.transforms.gaussian_summary import GaussianSummary
    from beacon_rl.transforms.particle_belief import ParticleBelief

    base = StalkAlignEnv(config, num_envs=num_envs, seed=seed)
    belief = ParticleBelief(particles, seed=filter_seed, gripper=config.gripper)
    return TransformedEnv(base, Compose(InitTracker(), belief, GaussianSummary()))
