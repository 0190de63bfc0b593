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


def chunked_policy(policy: TensorDictModuleBase, action_horizon: int, pred_horizon: int) -> MultiStepActorWrapper:
    """The per-step policy: replays `policy`'s "action_chunk" and re-plans every `action_horizon` steps
    (and on the first step of every episode), querying only the envs that need a new chunk."""
    return MultiStepActorWrapper(
        policy,
        n_steps=pred_horizon,
        action_keys=["action"],
        chunk_keys=["action_chunk"],
        replan_interval=action_horizon,
    )
