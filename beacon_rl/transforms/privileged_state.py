"""The privileged belief (Table 1 row 5): the true stalk state, for the privileged policy and demonstrator."""

from __future__ import annotations

from torchrl.envs.transforms import RenameTransform

TRUTH_KEY = ("truth", "state")


class PrivilegedState(RenameTransform):
    """Copies ("truth", "state") [6] to `out_key`."""

    def __init__(self, out_key: str = "belief"):
        super().__init__(in_keys=[TRUTH_KEY], out_keys=[out_key], create_copy=True)
