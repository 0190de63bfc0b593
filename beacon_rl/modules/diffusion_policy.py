"""The diffusion policy: a TensorDictModule that denoises an action chunk conditioned on the observation window."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from beacon_rl.fast.dense_unet import DenseUnet1D
from beacon_rl.files import UserError
from beacon_rl.modules.condition_encoder import CONDITION_ENCODERS
from beacon_rl.modules.noise_schedules import DDIMSchedule, DDPMSchedule
from beacon_rl.modules.normalizer import MinMaxNormalizer
from beacon_rl.modules.unet1d import ConditionalUnet1D
from beacon_rl.seeding import counter_normal, drawn_for, fold_in
from beacon_rl.transforms.noise_keys import NOISE_KEY, NOISE_STEP_KEY

SAMPLERS = ("ddpm", "ddim")
# rows per denoiser call when sampling with noise keys (see sample_chunk): a query of m rows runs in
# blocks of the largest size, the rest padded up to the next size (the default B = 50 in one call of 64)
KEYED_BLOCKS = (16, 32, 64)
# the longest T_o / T_p a config takes: one training step (batch 256) at T_p = 32 peaks at 1.6 GB and 2.8 s
# on one CPU thread, at T_p = 64 at 5.1 GB and 20 s, at T_p = 128 at 19 GB (the fast path's dense convs grow as L^2)
MAX_HORIZON = 32


def keyed_blocks(rows: int) -> list[int]:
    """The block sizes, each in KEYED_BLOCKS, that `sample_chunk` splits `rows` keyed rows into."""
    largest = KEYED_BLOCKS[-1]
    full, rest = divmod(rows, largest)
    return [largest] * full + ([min(size for size in KEYED_BLOCKS if size >= rest)] if rest else [])


@dataclass
class DiffusionPolicyConfig:
    """Everything that defines a policy's shapes, network and sampler (stored in every checkpoint).

    action_low / action_high: the bounds sampled actions are clipped to after unnormalization
    (e.g. the env's action spec); empty means the training data's per-dimension range.
    condition / condition_kwargs: which `CONDITION_ENCODERS` entry builds the condition vector.
    replan_on_events: the chunk executor also re-plans on the env's event steps (a grasp change,
    an attempt), for the envs that had one (a domain that writes an event key: the door).
    """

    obs_dim: int
    action_dim: int
    obs_horizon: int = 2
    pred_horizon: int = 4
    action_horizon: int = 4
    down_dims: tuple[int, ...] = (32, 64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 64
    num_train_steps: int = 100
    sampler: str = "ddpm"
    num_inference_steps: int = 10
    clip_sample: bool = True
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    condition: str = "observation_window"
    condition_kwargs: dict[str, Any] = field(default_factory=dict)
    replan_on_events: bool = False

    def __post_init__(self):
        """Settings come from users (flags, checkpoints): a bad one is a UserError, before any tensor is made."""
        self.down_dims = tuple(int(d) for d in self.down_dims)
        self.action_low = tuple(float(v) for v in self.action_low)
        self.action_high = tuple(float(v) for v in self.action_high)
        if self.sampler not in SAMPLERS:
            raise UserError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if self.condition not in CONDITION_ENCODERS:
            raise UserError(f"unknown condition encoder {self.condition!r}; known: {sorted(CONDITION_ENCODERS)}")
        for name in ("obs_horizon", "pred_horizon"):
            if not 1 <= getattr(self, name) <= MAX_HORIZON:
                raise UserError(f"{name} must be in [1, {MAX_HORIZON}], got {getattr(self, name)}")
        if not 1 <= self.action_horizon <= self.pred_horizon:
            raise UserError(
                f"action_horizon must be in [1, pred_horizon={self.pred_horizon}], got {self.action_horizon}"
            )
        if not 1 <= self.num_inference_steps <= self.num_train_steps:
            raise UserError(
                f"num_inference_steps must be in [1, num_train_steps={self.num_train_steps}], "
                f"got {self.num_inference_steps}"
            )
        if len(self.action_low) != len(self.action_high) or len(self.action_low) not in (0, self.action_dim):
            raise UserError(
                f"action_low/action_high must both be empty or both have action_dim={self.action_dim} entries, "
                f"got {len(self.action_low)} and {len(self.action_high)}"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DiffusionPolicyConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise UserError(f"unknown DiffusionPolicyConfig fields: {unknown}")
        return cls(**d)


class DiffusionPolicy(TensorDictModuleBase):
    """epsilon-prediction diffusion policy (Chi et al.) as a TensorDict module.

    Reads the encoder's keys ("observation": the [T_o, obs_dim] window by default) and writes
    "action_chunk" [T_p, act_dim] (unnormalized, clipped to the action bounds) and "action"
    (the chunk's first action). `loss(sample_td)` is the DDPM training objective.
    Sampling noise: when the TensorDict carries NOISE_KEY and NOISE_STEP_KEY (transforms.NoiseKeys: an
    env's episode key and its step in the episode), env b's noise is the counter-based draw of
    (key_b, step_b, denoising step), so its actions do not depend on which other envs are queried with
    it; otherwise it comes from `generator`, else from `self.generator` when one is set (`set_seed`).
    `fast` (default True) runs the U-Net's fast twin (fast/dense_unet.py's `prepare` / `denoise`: the
    condition's FiLM share and the timesteps' embeddings computed once per query); False runs the
    plain module forward at every step, the reference the tests and benchmarks compare it with.
    """

    def __init__(self, config: DiffusionPolicyConfig):
        super().__init__()
        self.config = config
        self.condition_encoder = CONDITION_ENCODERS[config.condition](
            obs_dim=config.obs_dim, obs_horizon=config.obs_horizon, **config.condition_kwargs
        )
        self.in_keys = list(self.condition_encoder.in_keys)
        self.noise_keys = [NOISE_KEY, NOISE_STEP_KEY]  # read when present (see the class docstring)
        self.out_keys = ["action_chunk", "action"]
        self.action_normalizer = MinMaxNormalizer(config.action_dim)
        self.noise_net = ConditionalUnet1D(
            action_dim=config.action_dim,
            cond_dim=self.condition_encoder.out_dim,
            horizon=config.pred_horizon,
            down_dims=config.down_dims,
            kernel_size=config.kernel_size,
            n_groups=config.n_groups,
            step_embed_dim=config.step_embed_dim,
        )
        self.dense_noise_net = DenseUnet1D(self.noise_net)
        self.train_schedule = DDPMSchedule(config.num_train_steps, config.clip_sample)
        self.sample_schedule = (
            self.train_schedule
            if config.sampler == "ddpm"
            else DDIMSchedule(config.num_train_steps, config.num_inference_steps, config.clip_sample)
        )
        bounds = bool(config.action_low)
        self.register_buffer("action_low", torch.tensor(config.action_low) if bounds else torch.empty(0))
        self.register_buffer("action_high", torch.tensor(config.action_high) if bounds else torch.empty(0))
        self.generator: torch.Generator | None = None
        self.fast = True

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def set_seed(self, seed: int) -> DiffusionPolicy:
        """Draw all sampling noise from a private generator seeded with `seed`."""
        device = next(self.parameters()).device
        self.generator = torch.Generator(device=device).manual_seed(seed)
        return self

    @torch.no_grad()
    def fit_normalizers(self, train_td: TensorDictBase) -> None:
        """Fit the condition and action normalizers on the training split (never on validation)."""
        self.condition_encoder.fit(train_td)
        self.action_normalizer.fit(train_td.get("action"))

    def _check_action(self, action: torch.Tensor) -> None:
        expected = (self.config.pred_horizon, self.config.action_dim)
        if tuple(action.shape[-2:]) != expected:
            raise ValueError(
                f"'action' must be a chunk [b, T_p={expected[0]}, {expected[1]}], got {tuple(action.shape)}"
            )

    def loss(self, sample_td: TensorDictBase, generator: torch.Generator | None = None) -> torch.Tensor:
        """MSE(eps, eps_theta(sqrt(abar_k) a0 + sqrt(1 - abar_k) eps, k, cond)), k ~ U{0..T-1}."""
        action = sample_td.get("action")
        self._check_action(action)
        x0 = self.action_normalizer.normalize(action)
        cond = self.condition_encoder(sample_td)
        b = x0.shape[0]
        noise = drawn_for(x0, generator, torch.randn, x0.shape, dtype=x0.dtype)
        k = drawn_for(x0, generator, torch.randint, self.config.num_train_steps, (b,))
        x_k = self.train_schedule.add_noise(x0, noise, k)
        if self.fast:
            dense = self.dense_noise_net
            eps = dense.denoise(dense.dense_weights(repeated_film=False), x_k, dense.row_films(k, cond))
        else:
            eps = self.noise_net(x_k, k, cond)
        return torch.nn.functional.mse_loss(eps, noise)

    @torch.no_grad()
    def sample_chunk(self, td: TensorDictBase, generator: torch.Generator | None = None) -> torch.Tensor:
        """Denoise pure Gaussian noise into an unnormalized action chunk [*batch, T_p, act_dim].

        With noise keys (see the class docstring) the rows run in blocks of one of the few sizes of
        KEYED_BLOCKS (`keyed_blocks`; the last one padded with copies of its last row): CPU BLAS and
        oneDNN kernels pick their summation order by batch size, so a row's floats, and then its
        episode, would depend on how many envs are queried with it. A block of any of these sizes
        gives a row the same floats (tests/modules/test_diffusion_policy.py checks it on the shipped
        policies); a fixed 64 made the door's small event re-plans pay for 64 rows.
        """
        batch = td.batch_size
        flat = td.reshape(-1)
        key, step = flat.get(NOISE_KEY, None), flat.get(NOISE_STEP_KEY, None)
        if key is None or step is None:
            action = self._denoise(flat, generator if generator is not None else self.generator, None)
        else:
            rows, blocks = flat.shape[0], keyed_blocks(flat.shape[0])
            padded = torch.arange(sum(blocks), device=key.device).clamp_(max=rows - 1)
            query = fold_in(key.reshape(-1), step.reshape(-1))
            action = torch.cat([self._denoise(flat[index], None, query[index]) for index in padded.split(blocks)])[
                :rows
            ]
        return action.reshape(*batch, *action.shape[1:])

    def _denoise(self, flat: TensorDictBase, generator: torch.Generator | None, keys: torch.Tensor | None):
        """Chunks [b, T_p, act_dim] of the rows of `flat`, their noise from `generator` or, with `keys` [b],
        counter_normal(keys, i) at sampling position i (0: the initial draw, i > 0: step i's)."""
        cond = self.condition_encoder(flat)
        shape = (cond.shape[0], self.config.pred_horizon, self.config.action_dim)

        def keyed(i: int) -> torch.Tensor:
            return counter_normal(keys, i, shape[1] * shape[2], cond.dtype).reshape(shape)

        x = drawn_for(cond, generator, torch.randn, shape, dtype=cond.dtype) if keys is None else keyed(0)
        timesteps = self.sample_schedule.timesteps()
        if self.fast:
            plan = self.dense_noise_net.prepare(cond)
            step_films = self.dense_noise_net.step_film(plan, torch.tensor(timesteps, device=cond.device))
        for i, t in enumerate(timesteps):
            if self.fast:
                eps = self.dense_noise_net.denoise(plan, x, plan.films(step_films[i : i + 1]))
            else:
                eps = self.noise_net(x, torch.full((1,), t, device=cond.device, dtype=torch.long), cond)
            x = self.sample_schedule.step(eps, t, x, generator, None if keys is None else keyed(i + 1))
        action = self.action_normalizer.unnormalize(x.clamp(-1, 1))
        if self.action_low.numel():
            low, high = self.action_low, self.action_high
        else:
            low, high = self.action_normalizer.data_min, self.action_normalizer.data_max
        return torch.maximum(torch.minimum(action, high), low)

    def forward(self, tensordict: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        chunk = self.sample_chunk(tensordict, generator)
        tensordict.set("action_chunk", chunk)
        tensordict.set("action", chunk[..., 0, :])
        return tensordict
