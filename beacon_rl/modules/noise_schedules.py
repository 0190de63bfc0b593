"""DDPM and DDIM noise schedules for epsilon-prediction diffusion (written here; diffusers is not a dependency).

Notation (Ho et al. 2020; Song et al. 2021): beta_t for t = 0..T-1, alpha_t = 1 - beta_t,
alpha_bar_t = prod_{s<=t} alpha_s. The forward process is
x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) eps.
"""

from __future__ import annotations

import math

import torch

from beacon_rl.seeding import drawn_for


def squaredcos_cap_v2_betas(num_steps: int, max_beta: float = 0.999, s: float = 0.008) -> torch.Tensor:
    """Cosine schedule of Nichol & Dhariwal: beta_t = min(1 - f((t+1)/T) / f(t/T), max_beta),
    f(u) = cos^2((u + s) / (1 + s) * pi / 2). Float64 so the closed forms hold to rounding."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    u = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
    return torch.clamp(1 - f[1:] / f[:-1], max=max_beta)


class DDPMSchedule:
    """The training-time forward process and the ancestral (DDPM) reverse step.

    The reverse step predicts x_0 from epsilon, clips it to [-1, 1] (clip_sample, the data are
    min-max normalized to that box), and draws x_{t-1} from the Gaussian posterior
    q(x_{t-1} | x_t, x_0) with the "fixed small" variance beta~_t = (1 - abar_{t-1}) / (1 - abar_t) beta_t.
    """

    def __init__(self, num_train_steps: int = 100, clip_sample: bool = True):
        self.num_train_steps = num_train_steps
        self.clip_sample = clip_sample
        self.betas = squaredcos_cap_v2_betas(num_train_steps)
        self.alphas = 1 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        # abar_{t-1}, with abar_{-1} = 1 (x_0 itself)
        self.alphas_cumprod_prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alphas_cumprod[:-1]])
        self.sqrt_abar = self.alphas_cumprod.sqrt()
        self.sqrt_one_minus_abar = (1 - self.alphas_cumprod).sqrt()
        # posterior coefficients in float64: at t = 0, 1 - abar_0 = beta_0 ~ 1e-4 loses digits in float32
        denom = 1 - self.alphas_cumprod
        self.posterior_coef_x0 = self.alphas_cumprod_prev.sqrt() * self.betas / denom
        self.posterior_coef_xt = self.alphas.sqrt() * (1 - self.alphas_cumprod_prev) / denom
        self.posterior_variance = ((1 - self.alphas_cumprod_prev) / denom * self.betas).clamp(min=1e-20)

    def _at(self, values: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """values[t] reshaped to broadcast against `like` ([b, ...]) in its dtype."""
        t = torch.as_tensor(t, device=values.device).long()
        out = values[t].to(device=like.device, dtype=like.dtype)
        return out.reshape(out.shape + (1,) * (like.ndim - out.ndim))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps, t of shape [b]."""
        return self._at(self.sqrt_abar, t, x0) * x0 + self._at(self.sqrt_one_minus_abar, t, x0) * noise

    def predict_x0(self, x_t: torch.Tensor, eps: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """x_0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t), clipped to [-1, 1] when clip_sample."""
        x0 = (x_t - self._at(self.sqrt_one_minus_abar, t, x_t) * eps) / self._at(self.sqrt_abar, t, x_t)
        return x0.clamp(-1, 1) if self.clip_sample else x0

    def posterior_mean_variance(
        self, x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor | int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance of q(x_{t-1} | x_t, x_0):
        mean = sqrt(abar_{t-1}) beta_t / (1 - abar_t) x_0 + sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t) x_t,
        var = (1 - abar_{t-1}) / (1 - abar_t) beta_t."""
        mean = self._at(self.posterior_coef_x0, t, x_t) * x0 + self._at(self.posterior_coef_xt, t, x_t) * x_t
        var = self._at(self.posterior_variance, t, x_t)
        return mean, var

    def timesteps(self) -> list[int]:
        """The reverse chain visits every training step: T-1, ..., 0."""
        return list(range(self.num_train_steps - 1, -1, -1))

    def step(
        self,
        eps: torch.Tensor,
        t: int,
        x_t: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One ancestral step x_t -> x_{t-1}; no noise is added at t = 0. `noise` (like x_t), when given,
        is the step's standard normal draw; otherwise it comes from `generator`."""
        mean, var = self.posterior_mean_variance(self.predict_x0(x_t, eps, t), x_t, t)
        if t == 0:
            return mean
        if noise is None:
            noise = drawn_for(x_t, generator, torch.randn, x_t.shape, dtype=x_t.dtype)
        return mean + var.sqrt() * noise


class DDIMSchedule(DDPMSchedule):
    """DDIM sampling (Song et al.) on the same trained schedule with a few evenly spaced steps.

    Timesteps are "leading" spaced: with T train steps and K inference steps, t_k = k * (T // K),
    visited from the largest down to 0; the step after t = 0 lands on x_0 (abar = 1).
    x_{t'} = sqrt(abar_t') x0_hat + sqrt(1 - abar_t' - sigma^2) eps_hat + sigma z, with
    sigma^2 = eta^2 (1 - abar_t') / (1 - abar_t) (1 - abar_t / abar_t'). eps_hat is recomputed from the
    clipped x0_hat so the step stays on the line through x_t (eta = 0 is the deterministic ODE step).
    """

    def __init__(
        self, num_train_steps: int = 100, num_inference_steps: int = 10, clip_sample: bool = True, eta: float = 0.0
    ):
        super().__init__(num_train_steps, clip_sample)
        if not 1 <= num_inference_steps <= num_train_steps:
            raise ValueError(
                f"num_inference_steps must be in [1, num_train_steps={num_train_steps}], got {num_inference_steps}"
            )
        self.num_inference_steps = num_inference_steps
        self.eta = eta
        ratio = num_train_steps // num_inference_steps
        self._timesteps = [k * ratio for k in range(num_inference_steps - 1, -1, -1)]
        self._prev = {
            t: (self._timesteps[i + 1] if i + 1 < len(self._timesteps) else -1) for i, t in enumerate(self._timesteps)
        }

    def timesteps(self) -> list[int]:
        return list(self._timesteps)

    def step(
        self,
        eps: torch.Tensor,
        t: int,
        x_t: torch.Tensor,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        t_prev = self._prev[t]
        abar = self._at(self.alphas_cumprod, t, x_t)
        abar_prev = self._at(self.alphas_cumprod, t_prev, x_t) if t_prev >= 0 else torch.ones_like(abar)
        x0 = self.predict_x0(x_t, eps, t)
        eps = (x_t - abar.sqrt() * x0) / (1 - abar).sqrt()
        sigma2 = self.eta**2 * (1 - abar_prev) / (1 - abar) * (1 - abar / abar_prev)
        x_prev = abar_prev.sqrt() * x0 + (1 - abar_prev - sigma2).clamp(min=0).sqrt() * eps
        if self.eta > 0 and t_prev >= 0:
            if noise is None:
                noise = drawn_for(x_t, generator, torch.randn, x_t.shape, dtype=x_t.dtype)
            x_prev = x_prev + sigma2.sqrt() * noise
        return x_prev
