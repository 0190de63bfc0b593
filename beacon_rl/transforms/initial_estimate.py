"""The initial-estimate belief (Table 1 rows 1 and 6): the env's noisy estimate drawn at reset, never updated."""

from __future__ import annotations

from torchrl.envs.transforms import RenameTransform

from beacon_rl.transforms.particle_belief import ESTIMATE_KEY


class InitialEstimate(RenameTransform):
    """Copies ("prior", "estimate") [6] to `out_key`; the env keeps that estimate fixed for the episode."""

    def __init__(self, out_key: str = "belief"):
        super().__init__(in_keys=[ESTIMATE_KEY], out_keys=[out_key], create_copy=True)
