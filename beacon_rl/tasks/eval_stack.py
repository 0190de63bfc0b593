"""The env stack of a row: the domain's recording stack plus the row's observation and the policy's windows.

Evaluation runs the very stack the demonstrations were recorded with (tasks.make_recording_env), so
every row of a domain meets the same seeded episodes and the same filter, and then adds:
- the integer inputs (the stalk's contact label, a step count) cast to float (as the dataset casts them);
- CatTensors(row.observation_keys_at_eval -> "observation"), in the row's key order (as the
  dataset concatenates them; `privileged_on_init_estimate` swaps the truth for the estimate here);
- the T_o observation window, and for rows that read per-step clouds (`window_keys`) a window of
  each under ("window", *key): the particle filter reads its own last cloud at the next step,
  so the cloud keys themselves must stay single-step; `PolicyInputs` hands the policy the windows;
- the chunk executor's InitTracker and primer (action_chunks.chunk_executor_transforms);
- the per-episode keys of the policy's sampling noise (transforms.NoiseKeys), so env b's actions
  depend on its own `noise_seed` only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import CatFrames, CatTensors, DTypeCastTransform, TransformedEnv, UnsqueezeTransform

from beacon_rl.modules.action_chunks import chunk_executor_transforms, chunked_policy, observation_window_transforms
from beacon_rl.seeding import Seeds
from beacon_rl.tasks import get_task, make_recording_env
from beacon_rl.tasks.row_spec import RowSpec
from beacon_rl.tasks.stalk import DEFAULT_FILTER
from beacon_rl.transforms.noise_keys import NoiseKeys

WINDOW = "window"


def window_key(key: NestedKey) -> tuple:
    """Where the eval stack keeps the T_o window of a per-step key."""
    return (WINDOW, *((key,) if isinstance(key, str) else key))


def make_row_env(
    row: RowSpec,
    num_envs: int,
    config,
    seed: Seeds,
    particles: int = 1000,
    filter_seed: Seeds = 0,
    belief_filter: str = DEFAULT_FILTER,
    device=None,
):
    """The recording stack of the row's domain (on `device`) plus the row's float "observation" (in the row's key
    order)."""
    env = make_recording_env(row.domain, num_envs, config, seed, filter_seed, particles, belief_filter, device)
    integer_keys = [k for k in row.observation_keys_at_eval if env.observation_spec[k].dtype == torch.int64]
    if integer_keys:  # the stalk's contact label, a step count: the dataset casts them the same way
        env.append_transform(DTypeCastTransform(torch.int64, torch.float32, in_keys=integer_keys))
    env.append_transform(CatTensors(list(row.observation_keys_at_eval), "observation", del_keys=False, sort=False))
    return env


def make_eval_env(
    row: RowSpec,
    num_envs: int,
    config,
    seed: Seeds,
    obs_horizon: int,
    pred_horizon: int,
    action_dim: int,
    particles: int = 1000,
    filter_seed: Seeds = 0,
    noise_seed: Seeds = 0,
    belief_filter: str = DEFAULT_FILTER,
    device=None,
) -> TransformedEnv:
    """The batched evaluation env of `row` (see the module docstring) on `device`; `config` is the base env's.
    Each seed is one per env or an int (seeding.env_seeds)."""
    env = make_row_env(row, num_envs, config, seed, particles, filter_seed, belief_filter, device)
    for transform in observation_window_transforms(obs_horizon):
        env.append_transform(transform)
    for key in row.window_keys:
        dims = env.observation_spec[key].ndim - 1  # per-env dims of the key
        env.append_transform(UnsqueezeTransform(-dims - 1, in_keys=[key], out_keys=[window_key(key)]))
        env.append_transform(
            CatFrames(N=obs_horizon, dim=-dims - 1, in_keys=[window_key(key)], out_keys=[window_key(key)])
        )
    for transform in chunk_executor_transforms(pred_horizon, action_dim):
        env.append_transform(transform)
    env.append_transform(NoiseKeys(noise_seed))
    return env


class PolicyInputs(TensorDictModuleBase):
    """Runs `policy` on its input keys, reading each of `window_keys` from its ("window", ...) copy, plus
    the `noise_keys` it declares, when the env carries them."""

    def __init__(self, policy: TensorDictModuleBase, window_keys=()):
        super().__init__()
        self.policy, self.window_keys = policy, tuple(window_keys)
        self.in_keys = [window_key(k) if k in self.window_keys else k for k in policy.in_keys]
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = tensordict.select(*(k for k in self.policy.in_keys if k not in self.window_keys))
        inputs.update(tensordict.select(*getattr(self.policy, "noise_keys", ()), strict=False))
        for key in self.window_keys:
            inputs.set(key, tensordict.get(window_key(key)))
        out = self.policy(inputs)
        return tensordict.update(out.select(*self.out_keys))


def eval_policy(policy, row: RowSpec) -> TensorDictModuleBase:
    """The per-step policy of a trained diffusion policy on the row's eval env: chunks replayed T_a steps
    (re-planned early on the domain's event steps when the policy's config says so)."""
    c = policy.config
    event_key = None
    if c.replan_on_events:
        event_key = get_task(row.domain).event_key  # the domains that write one
        if event_key is None:
            raise ValueError(f"replan_on_events: the {row.domain} domain writes no event key to re-plan on")
    return chunked_policy(PolicyInputs(policy, row.window_keys), c.action_horizon, c.pred_horizon, event_key)
