"""The oracle door demonstrator of the PTHBO and PTHO rows: it reads the true thresholds.

It is the belief demonstrator (door_belief.py) handed a belief that is certain: all the
mass on the one fine bin (`resolution` degrees wide) that holds each true threshold. It so
turns each part the right way at once, to the threshold rounded up to `resolution` plus
`margin`, and never tries a wrong direction; the only failed attempts it makes are
slips, which it retries in place (a certain belief does not move on evidence). As the
stalk's privileged set reads ("truth", "state"), this reads ("truth", "thresholds").

Its margin defaults to the widest the part limit allows (10 degrees; the belief demonstrator
keeps 5). The belief demonstrator's turns end near its cover of ~90 degrees whatever the
threshold, while the oracle's end at threshold + margin, a target that moves with every door:
policies imitating it at 5 degrees stopped short of the threshold in all their failures
(docs/door_levers.md, section 8), and 10 degrees absorbs most of that undershoot.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from beacon_rl.envs.latched_door import LatchedDoorConfig
from beacon_rl.experts.door_belief import BeliefDoorExpert


class OracleDoorExpert(TensorDictModuleBase):
    """Batched door demonstrator that goes straight to the thresholds; writes "action" [B, 5]."""

    def __init__(self, config: LatchedDoorConfig | None = None, resolution: float = 0.5, margin: float | None = None):
        super().__init__()
        config = config or LatchedDoorConfig()
        margin = config.part_limit - config.threshold_max if margin is None else margin
        span = config.threshold_max - config.threshold_min
        self.half = max(1, round(span / resolution))  # fine bins per direction
        # no handle try first: the oracle knows the latch is locked
        self.expert = BeliefDoorExpert(config, n_bins=2 * self.half, margin=margin, handle_first=0.0)
        self.config = config
        self.in_keys = [k for k in self.expert.in_keys if k != "belief"] + [("truth", "thresholds")]
        self.out_keys = ["action", *self.expert.next_state_keys]

    def make_tensordict_primer(self):
        """The wrapped belief demonstrator's per-env state (policy_state.py)."""
        return self.expert.make_tensordict_primer()

    def certain_belief(self, thresholds: torch.Tensor) -> torch.Tensor:
        """[B, 2 * 2 half]: latch then handle, one-hot on the fine bin of each signed threshold."""
        c, h = self.config, self.half
        width = (c.threshold_max - c.threshold_min) / h
        magnitude_bin = ((thresholds.abs() - c.threshold_min) / width).floor().long().clamp(0, h - 1)
        # bins are ordered by signed value: CW far..near, then CCW near..far
        index = torch.where(thresholds >= 0, h + magnitude_bin, h - 1 - magnitude_bin)
        return torch.nn.functional.one_hot(index, 2 * h).to(thresholds.dtype).flatten(-2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*(k for k in self.in_keys if k != ("truth", "thresholds")), strict=False)
        inputs.set("belief", self.certain_belief(tensordict.get(("truth", "thresholds"))))
        return tensordict.update(self.expert(inputs).select(*self.expert.out_keys))
