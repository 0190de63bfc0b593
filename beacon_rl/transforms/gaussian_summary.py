"""Gaussian summary of a particle belief: the paper's 27D belief input and the entropy it reports.

"belief" = weighted mean (6) + upper triangle, diagonal included, of the weighted covariance
(21), row by row; ("belief_info", "entropy") = h = 0.5 ln((2 pi e)^d |Sigma|), d = 6.
The covariance is the weighted second central moment sum_i w_i (s_i - mu)(s_i - mu)^T
(weights sum to one, no small-sample correction). For the entropy only, `jitter` (default
1e-6, in the squared units of each coordinate) is added to the diagonal so that a collapsed
or rank-deficient cloud gives a finite h (at least 3 ln(2 pi e 1e-6) ~ -32.9) instead of -inf;
the 27D belief carries the covariance without jitter. The log-determinant is taken in
float64.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from beacon_rl.transforms.particle_belief import ensure_composite

ENTROPY_KEY = ("belief_info", "entropy")
STATE_DIM = 6
_TRIU = torch.triu_indices(STATE_DIM, STATE_DIM)


def gaussian_summary(
    states: torch.Tensor, weights: torch.Tensor, jitter: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor]:
    """(belief [..., 27], entropy [..., 1]) of particles states [..., N, 6] with weights [..., N] summing to one."""
    w = weights[..., None]
    mean = (w * states).sum(-2)
    centred = states - mean[..., None, :]
    cov = (w * centred).transpose(-1, -2) @ centred
    upper = cov[..., _TRIU[0], _TRIU[1]]
    eye = torch.eye(STATE_DIM, dtype=torch.float64, device=states.device)
    logdet = torch.linalg.slogdet(cov.double() + jitter * eye).logabsdet
    entropy = 0.5 * (STATE_DIM * math.log(2 * math.pi * math.e) + logdet)
    return torch.cat((mean, upper), -1), entropy.to(states.dtype)[..., None]


class GaussianSummary(Transform):
    """Writes the 27D Gaussian summary of ("particles", ...) under `out_key` and the entropy under belief_info.

    Works inside an env (after ParticleBelief) and on recorded data (forward), e.g. to
    summarise demonstrations that stored the particle set.
    """

    def __init__(self, out_key: str = "belief", in_key: str = "particles", jitter: float = 1e-6):
        if not jitter >= 0:
            raise ValueError(f"GaussianSummary jitter must be >= 0, got {jitter!r}")
        self.jitter = jitter
        super().__init__(in_keys=[(in_key, "states"), (in_key, "weights")], out_keys=[out_key, ENTROPY_KEY])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        belief, entropy = gaussian_summary(
            next_tensordict.get(self.in_keys[0]), next_tensordict.get(self.in_keys[1]), self.jitter
        )
        next_tensordict.set(self.out_keys[0], belief)
        next_tensordict.set(self.out_keys[1], entropy)
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch, device = observation_spec.shape, observation_spec.device
        dtype = observation_spec[self.in_keys[0]].dtype
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*batch, STATE_DIM + len(_TRIU[0])), dtype=dtype, device=device
        )
        ensure_composite(observation_spec, ENTROPY_KEY[0])["entropy"] = Unbounded(
            shape=(*batch, 1), dtype=dtype, device=device
        )
        return observation_spec
