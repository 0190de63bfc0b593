"""Belief and feature transforms of beacon_rl."""

from beacon_rl.transforms.categorical_belief import CategoricalBelief
from beacon_rl.transforms.gaussian_summary import GaussianSummary, gaussian_summary
from beacon_rl.transforms.initial_estimate import InitialEstimate
from beacon_rl.transforms.particle_belief import ParticleBelief, ParticleFilter, contact_log_likelihood
from beacon_rl.transforms.privileged_state import PrivilegedState

__all__ = [
    "CategoricalBelief",
    "GaussianSummary",
    "gaussian_summary",
    "InitialEstimate",
    "ParticleBelief",
    "ParticleFilter",
    "contact_log_likelihood",
    "PrivilegedState",
]
