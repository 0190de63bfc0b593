"""Asking a demonstrator what it would do where the learner is (DAgger, Ross et al. 2011).

`DemonstratorLabels` runs a learner (the per-step policy of a trained row) and a scripted
demonstrator on the same TensorDict every step. The demonstrator's action is the step's label,
written to EXPERT_ACTION (the key action_noise.as_labelled turns into the dataset's "action"); the
action executed is the learner's, or with probability `beta` the demonstrator's, drawn per step and
per env (the mixture policy pi_i = beta pi* + (1 - beta) pi_hat_i of Ross et al.), and DEMONSTRATED
says which. The coin is keyed by the episode's noise key and step (transforms.NoiseKeys), so a rollout
does not depend on its batch layout, like the evaluation's sampling noise.

The demonstrator keeps its per-env state in the TensorDict as in a demonstration (policy_state.py),
so it labels every step of the learner's episode from the observations and its own state. Where that
state was written assuming its own action ran, a demonstrator with `follow_executed(tensordict,
own_action, executed_action)` rewrites its state for t + 1 after the executed action is known;
the others' state follows the observations alone (door: the committed directions read the belief,
the pending handle try the attempts; stalk `belief_markov` and `privileged` keep none).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from beacon_rl.experts.action_noise import EXPERT_ACTION
from beacon_rl.seeding import counter_uniform, fold_in
from beacon_rl.transforms.noise_keys import NOISE_KEY, NOISE_STEP_KEY

DEMONSTRATED = "demonstrated"  # bool [1]: the demonstrator's action was the one executed at this step
# sub-stream of an episode step's key for the mixing coin (the scripted policies' draws use -1, the diffusion
# policy's noise the counters 0..K)
_MIX_STREAM = -2


class DemonstratorLabels(TensorDictModuleBase):
    """Executes `learner`'s action, or with probability `beta` per step `demonstrator`'s; labels every step
    with the demonstrator's action (EXPERT_ACTION) and marks the executed source (DEMONSTRATED).

    Needs the env to carry NoiseKeys (the eval stack does) and the demonstrator's state primer (the
    collectors append it: get_primers_from_module finds the demonstrator inside)."""

    def __init__(self, learner: TensorDictModuleBase, demonstrator: TensorDictModuleBase, beta: float):
        super().__init__()
        if not 0.0 <= beta <= 1.0:
            raise ValueError(
                f"beta (the probability of executing the demonstrator's action) must be in [0, 1], got {beta}"
            )
        self.learner, self.demonstrator, self.beta = learner, demonstrator, float(beta)
        state_out = [k for k in demonstrator.out_keys if k != "action"]
        self.in_keys = list(dict.fromkeys([*learner.in_keys, *demonstrator.in_keys, NOISE_KEY, NOISE_STEP_KEY]))
        self.out_keys = list(dict.fromkeys([*learner.out_keys, EXPERT_ACTION, DEMONSTRATED, *state_out]))
        self._state_out = state_out

    def mixing_coin(self, tensordict: TensorDictBase) -> torch.Tensor:
        """[*B, 1] bool: where the demonstrator's action runs at this step (uniform of the episode step < beta)."""
        key, step = tensordict.get(NOISE_KEY), tensordict.get(NOISE_STEP_KEY)
        u = counter_uniform(fold_in(fold_in(key.reshape(-1), step.reshape(-1)), _MIX_STREAM), 0, 1)
        return (u < self.beta).reshape(*tensordict.batch_size, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the noise keys too: the demonstrator's random choices are keyed by them (policy_state.draw_uniform)
        asked = self.demonstrator(
            tensordict.select(*self.demonstrator.in_keys, NOISE_KEY, NOISE_STEP_KEY, strict=False)
        )
        label = asked.get("action")
        tensordict = self.learner(tensordict)
        demonstrated = self.mixing_coin(tensordict).to(label.device)
        executed = torch.where(demonstrated, label, tensordict.get("action").to(label.dtype))
        follow = getattr(self.demonstrator, "follow_executed", None)
        if follow is not None:
            follow(asked, label, executed)
        tensordict.update(asked.select(*self._state_out))
        tensordict.set(EXPERT_ACTION, label)
        tensordict.set(DEMONSTRATED, demonstrated)
        tensordict.set("action", executed)
        return tensordict
