"""Per-episode keys of a policy's counter-based sampling noise, carried in the TensorDict.

A batched env's policy is often queried for a subset of its envs (the chunk executor re-plans only
the envs that need a new chunk), so a stateful generator per env would advance with the other envs'
schedules. Instead each env carries a key of its current episode and its step within it; the policy
hashes (key, step, denoising step) into its noise (seeding.counter_normal), so env b's actions depend
on its own seed only, whatever batch, process or re-planning pattern it runs in.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from beacon_rl.seeding import Seeds, env_keys, fold_in

NOISE_KEY, NOISE_STEP_KEY = "noise_key", "noise_step"


class NoiseKeys(Transform):
    """Writes NOISE_KEY (int64 [1]: the key of env b's current episode, fold_in(key_b, episode number))
    and NOISE_STEP_KEY (int64 [1]: steps since its reset). `seed`: one per env or an int (seeding.env_seeds)."""

    def __init__(self, seed: Seeds = 0):
        super().__init__(in_keys=[], out_keys=[NOISE_KEY, NOISE_STEP_KEY])
        self.seed = seed
        self._keys: torch.Tensor | None = None
        self._episodes: torch.Tensor | None = None

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        """A fresh key and step 0 on the rows in "_reset" (all rows without it); the other rows keep theirs."""
        batch, device = tensordict_reset.batch_size, tensordict_reset.device
        if self._keys is None:
            self._keys = env_keys(self.seed, batch.numel(), device).reshape(*batch, 1)
            self._episodes = torch.zeros_like(self._keys)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        previous = tensordict.get(NOISE_KEY, None) if tensordict is not None else None
        mask = torch.ones_like(self._keys, dtype=torch.bool) if reset is None or previous is None else reset
        mask = mask.reshape(self._keys.shape)
        key = fold_in(self._keys, self._episodes)
        self._episodes = self._episodes + mask.long()
        tensordict_reset.set(NOISE_KEY, key if previous is None else torch.where(mask, key, previous))
        step = tensordict.get(NOISE_STEP_KEY, None) if tensordict is not None else None
        zero = torch.zeros_like(self._keys)
        tensordict_reset.set(NOISE_STEP_KEY, zero if step is None else torch.where(mask, zero, step))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(NOISE_KEY, tensordict.get(NOISE_KEY))
        next_tensordict.set(NOISE_STEP_KEY, tensordict.get(NOISE_STEP_KEY) + 1)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch, device = observation_spec.shape, observation_spec.device
        for key in (NOISE_KEY, NOISE_STEP_KEY):
            observation_spec[key] = Unbounded(shape=(*batch, 1), dtype=torch.int64, device=device)
        return observation_spec
