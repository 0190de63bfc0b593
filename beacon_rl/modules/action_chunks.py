"""Receding-horizon execution of action chunks on batched TorchRL envs.

The diffusion policy is queried once per T_a steps and its chunk is replayed one action per step.
TorchRL's `MultiStepActorWrapper` does exactly this: it keeps the chunk ("action_chunk") and a step
counter in the TensorDict, re-queries when the counter reaches `replan_interval` or when "is_init"
(InitTracker) marks a fresh episode, and runs the actor on the subset of envs that need a chunk only.
The env must carry those two entries from step to step, which is what `chunk_executor_transforms`
adds (InitTracker + a TensorDictPrimer for the cache and the counter), and must present the
observation window the policy reads (`observation_window_transforms`).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import CatFrames, InitTracker, TensorDictPrimer, Transform, UnsqueezeTransform
from torchrl.modules import MultiStepActorWrapper


def observation_window_transforms(
    obs_horizon: int, in_key: NestedKey = "observation", out_key: NestedKey | None = None
) -> list[Transform]:
    """Transforms to append to an env so `out_key` (default: `in_key`, replaced in place, as in the
    dataset) holds the last `obs_horizon` flat observations as [T_o, obs_dim], oldest first; at a
    reset the window is filled with the first observation (as the demonstrations pad it)."""
    out_key = in_key if out_key is None else out_key
    return [
        UnsqueezeTransform(-2, in_keys=[in_key], out_keys=[out_key]),
        CatFrames(N=obs_horizon, dim=-2, in_keys=[out_key], out_keys=[out_key]),
    ]


def chunk_executor_transforms(
    pred_horizon: int, action_dim: int, chunk_key: NestedKey = "action_chunk"
) -> list[Transform]:
    """InitTracker ("is_init") plus a primer declaring the cached chunk and the step counter, so batched
    (and Serial/Parallel) envs carry them between steps and zero them for envs that reset."""
    primer = TensorDictPrimer(
        Composite(
            {
                chunk_key: Unbounded(shape=(pred_horizon, action_dim)),
                "counter": Unbounded(shape=(1,), dtype=torch.int32),
            }
        ),
        expand_specs=True,
    )
    return [InitTracker(), primer]


class EventReplanWrapper(MultiStepActorWrapper):
    """A MultiStepActorWrapper that also re-plans the envs whose `event_key` entry is True."""

    def __init__(self, actor: TensorDictModuleBase, event_key: NestedKey, **kwargs):
        super().__init__(actor, **kwargs)
        self.event_key = event_key

    @property
    def in_keys(self):
        return [*super().in_keys, self.event_key]

    def _init(self, tensordict):
        counter = tensordict.get(self.counter_key, None)
        if counter is not None:
            interval = self.replan_interval if self.replan_interval is not None else self.n_steps
            event = tensordict.get(self.event_key).reshape(counter.shape)
            tensordict.set(self.counter_key, torch.where(event, torch.full_like(counter, interval), counter))
        super()._init(tensordict)


def chunked_policy(
    policy: TensorDictModuleBase, action_horizon: int, pred_horizon: int, event_key: NestedKey | None = None
) -> MultiStepActorWrapper:
    """The per-step policy: replays `policy`'s "action_chunk" and re-plans every `action_horizon` steps
    (and on the first step of every episode, and with an `event_key` on every event step), querying
    only the envs that need a new chunk."""
    kwargs = dict(n_steps=pred_horizon, action_keys=["action"], chunk_keys=["action_chunk"])
    if event_key is None:
        return MultiStepActorWrapper(policy, replan_interval=action_horizon, **kwargs)
    return EventReplanWrapper(policy, event_key, replan_interval=action_horizon, **kwargs)
