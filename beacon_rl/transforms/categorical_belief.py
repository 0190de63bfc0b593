"""Histogram belief over the door's signed unlock thresholds (paper eq. 3-4).

Each part (latch, handle) keeps a categorical distribution over `n_bins` signed bins that
split [-90, -60] U [60, 90] degrees evenly (n_bins / 2 per sign, ordered by signed value).
Bin k stands for the hypothesis "the threshold is its inner edge" (the magnitude nearest
0, e.g. 60 for [60, 65)): U(angle, bin) = 1 iff the angle has the bin's sign and reaches
that edge. Any true threshold in the bin is at least that edge, so a success (which needs
angle >= true threshold) is never inconsistent with the true bin.

Likelihood, with the paper's known slip fixed so the two outcomes sum to one:
  P(o = 1 | bin) = U (1 - eps),   P(o = 0 | bin) = 1 - U (1 - eps).
The latch belief updates from o_H at the latch angle on steps with a handle attempt, the
handle belief from o_D at the handle angle on steps with a pull attempt. If an
observation has zero likelihood under every bin with mass (only possible with eps = 0 and
a threshold inside a bin) the prior is kept rather than dividing by zero.

The filter state is the log belief, ("belief_info", "log_belief") [2 n_bins]: repeated
failures multiply a bin by eps each time, which underflows float32 probabilities after
~40 slips (eps = 0.1) and would erase the true bin for good; in log space a bin only
leaves when its likelihood is exactly 0. "belief" [2 n_bins] (the latch then the handle
distribution) is its normalised exponential, ("belief_info", "entropy") [1] the sum of
the two Shannon entropies in nats. Both live in the TensorDict, so the filter survives
SerialEnv/ParallelEnv and replay.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Transform

from beacon_rl.envs.latched_door import past_threshold
from beacon_rl.transforms.refilter import refilter


class CategoricalBelief(Transform):
    """Bayes filter over signed threshold bins for the latch and the handle, batched over envs."""

    def __init__(
        self,
        n_bins: int = 12,
        epsilon: float = 0.1,
        threshold_range: tuple[float, float] = (60.0, 90.0),
        out_key: str = "belief",
        entropy_key=("belief_info", "entropy"),
        log_belief_key=("belief_info", "log_belief"),
    ):
        if isinstance(n_bins, bool) or not isinstance(n_bins, int) or n_bins < 2 or n_bins % 2:
            raise ValueError(
                f"n_bins must be an even integer >= 2 (half the bins per rotation direction), got {n_bins!r}"
            )
        if not 0.0 <= epsilon < 1.0:
            raise ValueError(f"epsilon (false-negative probability) must be in [0, 1), got {epsilon}")
        low, high = threshold_range
        if not 0.0 < low < high:
            raise ValueError(f"threshold_range must satisfy 0 < low < high, got {threshold_range}")
        super().__init__(
            in_keys=["latch_angle", "o_H", "attempt_H", "handle_angle", "o_D", "attempt_D"],
            out_keys=[out_key, entropy_key, log_belief_key],
        )
        self.n_bins, self.epsilon = n_bins, float(epsilon)
        self.out_key, self.entropy_key, self.log_belief_key = out_key, entropy_key, log_belief_key
        half = n_bins // 2
        edges = torch.linspace(low, high, half + 1)
        inner, centre = edges[:-1], 0.5 * (edges[:-1] + edges[1:])
        # signed, ascending: CW bins (far to near), then CCW bins (near to far)
        self.register_buffer("bin_thresholds", torch.cat((-inner.flip(0), inner)))
        self.register_buffer("bin_centres", torch.cat((-centre.flip(0), centre)))

    # ---------------------------------------------------------------- the filter
    def likelihood(self, angle: torch.Tensor, outcome: torch.Tensor) -> torch.Tensor:
        """P(o | bin) [B, n_bins] for angles [B, 1] and boolean outcomes [B, 1] (eq. 3-4, fixed)."""
        unlocked = past_threshold(angle, self.bin_thresholds).to(angle.dtype)
        p_success = unlocked * (1.0 - self.epsilon)
        return torch.where(outcome, p_success, 1.0 - p_success)

    def update(
        self, log_prior: torch.Tensor, angle: torch.Tensor, outcome: torch.Tensor, attempted: torch.Tensor
    ) -> torch.Tensor:
        """Normalised log posterior [B, n_bins]; rows without an attempt (or with impossible evidence) keep the prior."""
        log_posterior = log_prior + torch.log(self.likelihood(angle, outcome))
        log_total = torch.logsumexp(log_posterior, dim=-1, keepdim=True)
        keep = ~attempted | torch.isneginf(log_total)
        return torch.where(keep, log_prior, log_posterior - log_total)

    @staticmethod
    def entropy(distribution: torch.Tensor) -> torch.Tensor:
        """Shannon entropy in nats over the last dim, 0 log 0 = 0."""
        return -torch.special.xlogy(distribution, distribution).sum(-1)

    def _write(self, tensordict: TensorDictBase, log_latch: torch.Tensor, log_handle: torch.Tensor) -> TensorDictBase:
        latch, handle = log_latch.softmax(-1), log_handle.softmax(-1)
        tensordict.set(self.log_belief_key, torch.cat((log_latch, log_handle), dim=-1))
        tensordict.set(self.out_key, torch.cat((latch, handle), dim=-1))
        tensordict.set(self.entropy_key, (self.entropy(latch) + self.entropy(handle))[..., None])
        return tensordict

    def _log_uniform(self, like: torch.Tensor) -> torch.Tensor:
        value = -math.log(self.n_bins)
        return torch.full((*like.shape[:-1], self.n_bins), value, dtype=torch.float32, device=like.device)

    # ---------------------------------------------------------------- Transform hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        uniform = self._log_uniform(tensordict_reset.get("latch_angle"))
        latch, handle = uniform, uniform
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        previous = tensordict.get(self.log_belief_key, None) if tensordict is not None else None
        if reset is not None and previous is not None:
            latch = torch.where(reset, uniform, previous[..., : self.n_bins])
            handle = torch.where(reset, uniform, previous[..., self.n_bins :])
        return self._write(tensordict_reset, latch, handle)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        prior = tensordict.get(self.log_belief_key)
        latch = self.update(
            prior[..., : self.n_bins],
            next_tensordict.get("latch_angle"),
            next_tensordict.get("o_H"),
            next_tensordict.get("attempt_H"),
        )
        handle = self.update(
            prior[..., self.n_bins :],
            next_tensordict.get("handle_angle"),
            next_tensordict.get("o_D"),
            next_tensordict.get("attempt_D"),
        )
        return self._write(next_tensordict, latch, handle)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Re-filters recorded steps [..., T] from a uniform belief, as the env stack did (see refilter)."""
        return refilter(self, tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        device = observation_spec.device
        observation_spec[self.out_key] = Bounded(0.0, 1.0, shape=(*batch, 2 * self.n_bins), device=device)
        observation_spec[self.entropy_key] = Unbounded(shape=(*batch, 1), device=device)
        observation_spec[self.log_belief_key] = Unbounded(shape=(*batch, 2 * self.n_bins), device=device)
        return observation_spec
