"""Scripted demonstrators, registered by (domain, name) for `beacon collect`.

Each factory takes the env config of the recording and a seed and returns a batched
TensorDictModuleBase policy that writes "action". Imports are lazy, so naming one domain's
demonstrator does not load the other domain's code.
"""

from __future__ import annotations

from beacon_rl.files import UserError


def _stalk_belief(config, seed: int):
    from beacon_rl.experts.stalk_belief import BeliefStalkExpert

    return BeliefStalkExpert(config, seed=seed)


def _stalk_belief_untimed(config, seed: int):
    from beacon_rl.experts.stalk_belief import UNTIMED_COMMIT, BeliefStalkExpert

    return BeliefStalkExpert(config, seed=seed, **UNTIMED_COMMIT)


def _stalk_belief_markov(config, seed: int):
    from beacon_rl.experts.stalk_belief_markov import MarkovianBeliefStalkExpert

    return MarkovianBeliefStalkExpert(config)  # deterministic: the env's seed draws the episodes


def _stalk_privileged(config, seed: int):
    from beacon_rl.experts.stalk_privileged import PrivilegedStalkExpert

    return PrivilegedStalkExpert(config, source="truth")


def _door_belief(config, seed: int):
    from beacon_rl.experts.door_belief import BeliefDoorExpert

    return BeliefDoorExpert(config, seed=seed)


def _door_oracle(config, seed: int):
    from beacon_rl.experts.door_oracle import OracleDoorExpert

    return OracleDoorExpert(config)  # deterministic: it reads the thresholds, the env's seed draws them


DEMONSTRATORS = {
    ("stalk", "belief"): _stalk_belief,  # commits on its thresholds or at 300 steps, a count no policy reads
    ("stalk", "belief_untimed"): _stalk_belief_untimed,  # on its thresholds alone: the belief sets' recorder
    ("stalk", "belief_markov"): _stalk_belief_markov,
    ("stalk", "privileged"): _stalk_privileged,
    ("door", "belief"): _door_belief,
    ("door", "oracle"): _door_oracle,
}


def _stalk_billiard(config, seed: int):
    from beacon_rl.experts.billiard import BilliardSearch

    return BilliardSearch(speed=config.max_translation, seed=seed)


def _stalk_probe(config, seed: int):
    from beacon_rl.experts.stalk_probe import ProbeScript

    return ProbeScript(config)  # deterministic: blind


def _door_probe(config, seed: int):
    from beacon_rl.experts.door_probe import DoorProbe

    return DoorProbe(config, n_bins=12)  # deterministic: it follows the recording stack's 12-bin belief


# scripted policies that record no demonstrations: the entropy baseline and the filters' showcase probes
SCRIPTED_POLICIES = {
    ("stalk", "billiard"): _stalk_billiard,
    ("stalk", "probe"): _stalk_probe,
    ("door", "probe"): _door_probe,
}


def _make(registry: dict, kind: str, domain: str, name: str, config, seed: int):
    if (domain, name) not in registry:
        known = ", ".join(f"{d}/{n}" for d, n in sorted(registry))
        raise UserError(f"no {kind} {name!r} for domain {domain!r}; known: {known}")
    return registry[domain, name](config, seed)


def make_scripted_policy(domain: str, name: str, config, seed: int = 0):
    """The (domain, name) scripted policy of SCRIPTED_POLICIES for an env built from `config`."""
    return _make(SCRIPTED_POLICIES, "scripted policy", domain, name, config, seed)


def demonstrator_names(domain: str) -> list[str]:
    return sorted(name for d, name in DEMONSTRATORS if d == domain)


def make_demonstrator(domain: str, name: str, config, seed: int = 0):
    """The (domain, name) demonstrator for an env built from `config`, seeded where it draws anything."""
    return _make(DEMONSTRATORS, "demonstrator", domain, name, config, seed)


__all__ = ["DEMONSTRATORS", "SCRIPTED_POLICIES", "demonstrator_names", "make_demonstrator", "make_scripted_policy"]
