"""Scripted demonstrators and scripted policies of the two domains, by name (each task carries its own: tasks/).

Each factory takes the env config of the recording and a seed and returns a batched
TensorDictModuleBase policy that writes "action". Imports are lazy, so naming one domain's
demonstrator does not load the other domain's code.
"""

from __future__ import annotations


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


STALK_DEMONSTRATORS = {
    "belief": _stalk_belief,  # commits on its thresholds or at 300 steps, a count no policy reads
    "belief_untimed": _stalk_belief_untimed,  # on its thresholds alone: the belief sets' recorder
    "belief_markov": _stalk_belief_markov,
    "privileged": _stalk_privileged,
}
DOOR_DEMONSTRATORS = {"belief": _door_belief, "oracle": _door_oracle}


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
STALK_SCRIPTED_POLICIES = {"billiard": _stalk_billiard, "probe": _stalk_probe}
DOOR_SCRIPTED_POLICIES = {"probe": _door_probe}

__all__ = ["DOOR_DEMONSTRATORS", "DOOR_SCRIPTED_POLICIES", "STALK_DEMONSTRATORS", "STALK_SCRIPTED_POLICIES"]
