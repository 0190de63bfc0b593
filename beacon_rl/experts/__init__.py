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
    ("stalk", "belief"): _stalk_belief,
    ("stalk", "belief_markov"): _stalk_belief_markov,
    ("stalk", "privileged"): _stalk_privileged,
    ("door", "belief"): _door_belief,
    ("door", "oracle"): _door_oracle,
}


def demonstrator_names(domain: str) -> list[str]:
    return sorted(name for d, name in DEMONSTRATORS if d == domain)


def make_demonstrator(domain: str, name: str, config, seed: int = 0):
    """The (domain, name) demonstrator for an env built from `config`, seeded where it draws anything."""
    if (domain, name) not in DEMONSTRATORS:
        known = ", ".join(f"{d}/{n}" for d, n in sorted(DEMONSTRATORS))
        raise UserError(f"no demonstrator {name!r} for domain {domain!r}; known: {known}")
    return DEMONSTRATORS[domain, name](config, seed)


__all__ = ["DEMONSTRATORS", "demonstrator_names", "make_demonstrator"]
