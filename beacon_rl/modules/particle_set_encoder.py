"""Particle-set encoder (Table 1 row 4): the raw weighted particle cloud -> a learned 128D latent per window step.

The Gaussian summary keeps only the first two moments of the belief; this encoder reads the cloud
itself, so two beliefs with the same mean and covariance but different shapes (one mode or two)
give different conditions. Per window step, a query built from that step's observation (gripper,
contact) cross-attends onto the embedded particles; the set is unordered, so there is no positional
encoding over particles. The weights enter as the attention bias log w (a zero-weight particle gets
-inf: masked out exactly) and, relative to the heaviest particle, in each particle's embedding.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from beacon_rl.modules.condition_encoder import CONDITION_ENCODERS, ObservationWindowEncoder
from beacon_rl.modules.normalizer import MinMaxNormalizer
from beacon_rl.transforms.gripper_frame import to_gripper_frame
from beacon_rl.transforms.resampling import systematic_draw

STATES, WEIGHTS = ("particles", "states"), ("particles", "weights")
LOG_WEIGHT_FLOOR = -20.0  # embedding input of negligible particles (zero-weight ones are masked anyway)


class ParticleSetEncoder(ObservationWindowEncoder):
    """Condition = flattened [T_o, obs_dim + latent_dim]: the min-max normalized observation and the latent.

    num_particles (K): attend over K particles drawn from the weights by systematic resampling
    (each drawn copy then has weight 1/K and no bias, so the attention is a consistent estimate of the
    full-set one, whose bias log w the multiplicities replace); None attends over the full set. Default 128: with N = 1000 the attention and
    embedding see ~8x fewer particles. The draw is random in training (torch's global RNG, which the trainer
    checkpoints) and deterministic in eval mode (a generator seeded with `eval_seed` at every call).
    The full set gives an output invariant to the particle order; a drawn subset depends on the order
    only through which copies the K positions land on (invariant in distribution).
    Set `encoder.num_particles = None` on a trained policy to evaluate it on the full set.
    gripper_frame: read each particle relative to the gripper of its window step (transforms.gripper_frame:
    the frame the actions act in, as the Gaussian rows read their summary; the observation must start with
    the world-frame "gripper" (x, y, cos, sin)); False reads world-frame particles (checkpoints made before).
    Particle states are min-max normalized with statistics of the training split's weighted particles.
    """

    def __init__(
        self,
        obs_dim: int,
        obs_horizon: int,
        latent_dim: int = 128,
        embed_dim: int = 64,
        num_heads: int = 4,
        num_particles: int | None = 128,
        state_dim: int = 6,
        eval_seed: int = 0,
        key: NestedKey = "observation",
        gripper_frame: bool = False,
    ):
        super().__init__(obs_dim, obs_horizon, key)
        if num_particles is not None and (isinstance(num_particles, bool) or int(num_particles) < 1):
            raise ValueError(f"num_particles must be None (the full set) or an integer >= 1, got {num_particles!r}")
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by num_heads ({num_heads})")
        self.in_keys = [key, STATES, WEIGHTS]
        self.latent_dim, self.state_dim, self.num_heads = latent_dim, state_dim, num_heads
        self.num_particles, self.eval_seed, self.gripper_frame = num_particles, eval_seed, gripper_frame
        self.out_dim = obs_horizon * (obs_dim + latent_dim)
        self.state_normalizer = MinMaxNormalizer(state_dim)
        self.particle_embedding = nn.Sequential(
            nn.Linear(state_dim + 1, embed_dim), nn.GELU(), nn.Linear(embed_dim, embed_dim)
        )
        self.query = nn.Sequential(nn.Linear(obs_dim, embed_dim), nn.GELU(), nn.Linear(embed_dim, embed_dim))
        self.query_norm, self.particle_norm = nn.LayerNorm(embed_dim), nn.LayerNorm(embed_dim)
        self.attention = nn.MultiheadAttention(embed_dim, num_heads, batch_first=True)
        self.mlp_norm = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(nn.Linear(embed_dim, 2 * embed_dim), nn.GELU(), nn.Linear(2 * embed_dim, embed_dim))
        self.head = nn.Linear(embed_dim, latent_dim)

    def _particles(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        states, weights = td.get(STATES), td.get(WEIGHTS)
        b = weights.shape[0]
        if (
            states.ndim != 4
            or tuple(states.shape[1:2]) != (self.obs_horizon,)
            or states.shape[-1] != self.state_dim
            or tuple(weights.shape) != tuple(states.shape[:-1])
        ):
            raise ValueError(
                f"particle-set encoder needs {STATES} [b, T_o={self.obs_horizon}, N, {self.state_dim}] and "
                f"{WEIGHTS} [b, T_o, N], got {tuple(states.shape)} and {tuple(weights.shape)}"
            )
        if b and not bool((weights.sum(-1) > 0).all() and (weights >= 0).all()):
            raise ValueError(f"{WEIGHTS} must be >= 0 with a positive sum in every particle set")
        if self.gripper_frame:  # each window step's particles seen from that step's gripper
            states = to_gripper_frame(states, self._window(td)[..., None, :4].to(states.dtype))
        return states, weights

    def fit(self, td: TensorDictBase) -> None:
        super().fit(td)
        states, weights = self._particles(td)
        self.state_normalizer.fit(states[weights > 0])

    def draw(self, weights: torch.Tensor) -> torch.Tensor:
        """Indices [..., K] of the attended particles, drawn by systematic resampling from weights [..., N]."""
        generator = None
        if not self.training:
            generator = torch.Generator(device=weights.device).manual_seed(self.eval_seed)
        offset = torch.rand(weights.shape[:-1], generator=generator, device=weights.device, dtype=weights.dtype)
        return systematic_draw(weights, self.num_particles, offset)

    def latent(self, obs: torch.Tensor, states: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Latent [..., latent_dim] of normalized observations [..., obs_dim] and particle sets
        (states [..., N, 6], weights [..., N])."""
        lead = obs.shape[:-1]
        obs, states, weights = obs.reshape(-1, obs.shape[-1]), states.flatten(0, -3), weights.flatten(0, -2)
        log_w = weights.log() - weights.sum(-1, keepdim=True).log()  # -inf where w = 0
        relative = (log_w - log_w.max(-1, keepdim=True).values).clamp(min=LOG_WEIGHT_FLOOR)
        if self.num_particles is not None:
            index = self.draw(weights)
            states = states.gather(-2, index[..., None].expand(-1, -1, states.shape[-1]))
            relative = relative.gather(-1, index)
            mask = None  # each drawn copy carries weight 1/K: no bias
        else:
            mask = log_w[:, None, :].repeat_interleave(self.num_heads, 0)  # [B' * heads, 1, N], added to the scores
        features = torch.cat([self.state_normalizer.normalize(states), relative[..., None]], -1)
        tokens = self.particle_norm(self.particle_embedding(features))
        query = self.query(obs)[:, None, :]  # [B', 1, d]
        attended, _ = self.attention(self.query_norm(query), tokens, tokens, attn_mask=mask, need_weights=False)
        h = query + attended
        h = h + self.mlp(self.mlp_norm(h))
        return self.head(h[:, 0]).reshape(*lead, self.latent_dim)

    def forward(self, td: TensorDictBase) -> torch.Tensor:
        obs = self.normalizer.normalize(self._window(td))  # [b, T_o, obs_dim]
        states, weights = self._particles(td)
        return torch.cat([obs, self.latent(obs, states, weights)], -1).flatten(-2)


CONDITION_ENCODERS["particle_set"] = ParticleSetEncoder
