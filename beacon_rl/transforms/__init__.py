"""Belief and feature transforms of beacon_rl."""

from beacon_rl.transforms.categorical_belief import CategoricalBelief
