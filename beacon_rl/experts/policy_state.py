"""Per-env state of a scripted policy, carried in the TensorDict as TorchRL carries recurrent states.

A stateful demonstrator reads its state at t from ("expert", name) and writes the state for
t + 1 to ("next", "expert", name). Its `make_tensordict_primer()` (the method torchrl's
`get_primers_from_module` and the collectors' `auto_register_policy_transforms` look for)
declares those keys, so the env carries them from step to step and a partial reset zeroes
only the reset envs' entries; the policy then re-initialises the rows where "is_init" is set.
The state is thus visible in recorded steps, survives worker processes, and one policy
object can drive any number of envs.

A policy's random choices come from `draw_uniform`: keyed per episode and step where the env carries
the evaluation stack's noise keys (transforms.NoiseKeys), so an evaluated episode does not depend on
its batch; from the policy's own generator otherwise (a recording batch, seeded per batch).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorSpec
from torchrl.envs import TensorDictPrimer

from beacon_rl.seeding import counter_uniform, fold_in
from beacon_rl.transforms.noise_keys import NOISE_KEY, NOISE_STEP_KEY

STATE = "expert"
# sub-stream of an episode step's key for a scripted policy's draws (the diffusion policy's noise uses
# counters 0..K of the same key; the two never drive one env)
_SCRIPTED_STREAM = -1


class PolicyState:
    """Mixin of a stateful policy: `state_spec` maps each state name to its per-env spec (no batch dims);
    `generator` is the policy's own stream (draw_uniform)."""

    state_spec: dict[str, TensorSpec]
    generator: torch.Generator

    @property
    def state_keys(self) -> list[tuple[str, str]]:
        return [(STATE, name) for name in self.state_spec]

    @property
    def next_state_keys(self) -> list[tuple[str, str, str]]:
        return [("next", *key) for key in self.state_keys]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The env transform that declares this policy's state (zeros at a reset, the policy's value after a step)."""
        return TensorDictPrimer({key: self.state_spec[key[1]].clone() for key in self.state_keys}, expand_specs=True)

    def read_state(self, tensordict: TensorDictBase, is_init: torch.Tensor) -> dict[str, torch.Tensor]:
        """The state at t, [B, ...] per name. A TensorDict without it must start every env (is_init [B] all
        set): the state is then zeros, which the policy re-initialises like any reset row."""
        if all(key in tensordict.keys(include_nested=True) for key in self.state_keys):
            return {
                name: tensordict.get((STATE, name)).reshape(is_init.shape[0], *spec.shape)
                for name, spec in self.state_spec.items()
            }
        if not bool(is_init.all()):
            raise ValueError(
                f"{type(self).__name__} met envs mid-episode without its state {self.state_keys}: "
                "add policy.make_tensordict_primer() to the env (or build the collector with "
                "auto_register_policy_transforms=True)"
            )
        return {
            name: torch.zeros(is_init.shape[0], *spec.shape, dtype=spec.dtype, device=is_init.device)
            for name, spec in self.state_spec.items()
        }

    def write_state(self, tensordict: TensorDictBase, state: dict[str, torch.Tensor]) -> None:
        """Store the state for t + 1 under ("next", "expert", name), where the env picks it up."""
        for name, value in state.items():
            tensordict.set(("next", STATE, name), value.reshape(*tensordict.batch_size, *self.state_spec[name].shape))

    def draw_uniform(self, tensordict: TensorDictBase, n: int, stream: int) -> torch.Tensor:
        """[B, n] uniforms in (0, 1) for this step, draw `stream` of the step (one per random choice of the
        policy). With NOISE_KEY and NOISE_STEP_KEY in the TensorDict, env b's are a hash of (its episode
        key, its step, stream); otherwise the next ones of `generator`, on its device (callers move them)."""
        key, step = tensordict.get(NOISE_KEY, None), tensordict.get(NOISE_STEP_KEY, None)
        if key is None or step is None:
            device = "cpu" if self.generator is None else self.generator.device
            return torch.rand(tensordict.batch_size.numel(), n, generator=self.generator, device=device)
        step_key = fold_in(fold_in(key.reshape(-1), step.reshape(-1)), _SCRIPTED_STREAM)
        return counter_uniform(step_key, stream, n)
