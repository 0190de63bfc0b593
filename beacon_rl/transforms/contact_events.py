"""The stalk's re-planning events: a touch, the step on which the particle filter takes in new evidence.

A chunk of T_a actions is planned on the belief of its first step. After a touch the belief can move,
and its spread shrink, at once, so a policy that re-plans on events
(DiffusionPolicyConfig.replan_on_events) plans its next actions on the updated belief instead of
finishing a chunk planned before the touch.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite
from torchrl.envs.transforms import Transform

REPLAN_EVENT_KEY = "replan_event"  # a step's re-planning event (ContactEvents, door_features.DoorEvents)


class ContactEvents(Transform):
    """Writes `out_key` (bool [1]): the gripper touched the stalk on this step ("contact" >= 0; False at reset)."""

    def __init__(self, out_key: str = REPLAN_EVENT_KEY):
        super().__init__(in_keys=["contact"], out_keys=[out_key])
        self.out_key = out_key

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(self.out_key, torch.zeros_like(tensordict_reset.get("contact"), dtype=torch.bool))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.set(self.out_key, next_tensordict.get("contact") >= 0)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, 1)
        observation_spec[self.out_key] = Binary(n=1, shape=shape, dtype=torch.bool, device=observation_spec.device)
        return observation_spec
