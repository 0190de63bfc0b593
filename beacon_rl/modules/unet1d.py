"""ConditionalUnet1D: the noise-prediction network of diffusion policy (after Chi et al.), sized for CPUs.

A 1D U-Net over the action-chunk time axis. Every residual block is FiLM-conditioned (per-channel
scale and bias) on one global vector: the sinusoidal embedding of the diffusion step
(-> Linear -> Mish -> Linear) concatenated with the policy's condition (the flattened T_o
observation window by default).

Short horizons: the reference halves the length at every level but the last, which needs a
horizon divisible by 2^(levels-1) and takes T_p = 4 down to a single step, where a kernel-5 conv
only sees zero padding around one sample. Here a level halves the length only while the result
stays >= `min_length` (2 by default) and the length is even; otherwise it keeps the length
(identity) and still widens the channels. T_p = 4 with three levels runs at lengths 4 -> 2 -> 2 and
back up 2 -> 4 (every level but the deepest fuses its skip); any horizon >= 1 works, odd ones simply do not downsample.
At length L a conv kernel wider than 2L - 1 only adds taps that read zero padding, so each block's
kernel is min(kernel_size, 2L - 1): at L = 2 a kernel of 3 sees the same inputs as 5 at 60% of the cost.

`forward` is the plain module path, the reference. A policy query and a training step run the
same weights through its fast twin, fast/dense_unet.py's DenseUnet1D (dense matrices for the short
convs, the FiLM linears split per query and timestep); tests/modules/test_unet.py compares the two.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sin/cos embedding of the integer diffusion step k: [b] -> [b, dim]."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        angles = k.float()[:, None] * self.freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        if out_channels % n_groups:
            raise ValueError(f"channel width {out_channels} is not divisible by n_groups={n_groups}")
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the first one's output is modulated as scale * h + bias, with (scale, bias)
    a linear function of the global condition; 1x1 conv on the skip when the width changes.
    `length` is the sequence length the block runs at (its dense matrices are built for it)."""

    def __init__(
        self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int, length: int
    ):
        super().__init__()
        self.out_channels, self.length = out_channels, length
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.skip = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """epsilon_theta(x_k, k, cond): x [b, T_p, act_dim], k [b] int, cond [b, cond_dim] -> [b, T_p, act_dim]."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        horizon: int,
        down_dims: tuple[int, ...] = (32, 64, 128),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 64,
        min_length: int = 2,
    ):
        super().__init__()
        if not down_dims:
            raise ValueError("down_dims must name at least one level width")
        self.horizon, self.step_embed_dim = horizon, step_embed_dim
        self.step_embedding = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        film_dim = step_embed_dim + cond_dim
        widths = [action_dim, *down_dims]

        def res(cin: int, cout: int, length: int) -> FiLMResidualBlock:
            # a kernel wider than 2 * length - 1 only adds taps that always read zero padding
            return FiLMResidualBlock(cin, cout, film_dim, min(kernel_size, 2 * length - 1), n_groups, length)

        # lengths[i] is the sequence length entering level i of the down path
        lengths = [horizon]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):
            length = lengths[-1]
            halve = i < len(down_dims) - 1 and length % 2 == 0 and length // 2 >= min_length
            resample = nn.Conv1d(cout, cout, 3, stride=2, padding=1) if halve else nn.Identity()
            self.down.append(nn.ModuleList([res(cin, cout, length), res(cout, cout, length), resample]))
            lengths.append(length // 2 if halve else length)
        deep = lengths[-1]
        self.mid = nn.ModuleList([res(down_dims[-1], down_dims[-1], deep), res(down_dims[-1], down_dims[-1], deep)])
        self.up = nn.ModuleList()
        # mirror of down level i (i = L-2 .. 0): bring the length back to lengths[i], then fuse with
        # that level's skip; the deepest level's output is the mid blocks' input and needs no skip
        for i in range(len(down_dims) - 2, -1, -1):
            cdeep, cout = down_dims[i + 1], down_dims[i]
            doubled = lengths[i] != lengths[i + 1]
            resample = nn.ConvTranspose1d(cdeep, cdeep, 4, stride=2, padding=1) if doubled else nn.Identity()
            self.up.append(nn.ModuleList([resample, res(cdeep + cout, cout, lengths[i]), res(cout, cout, lengths[i])]))
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )
        self.lengths = lengths

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] != self.horizon:
            raise ValueError(f"ConditionalUnet1D built for horizon {self.horizon}, got input shape {tuple(x.shape)}")
        film = torch.cat([self.step_embedding(k.expand(x.shape[0])), cond], dim=-1)
        h = x.transpose(-1, -2)  # [b, C, T]
        skips = []
        for block1, block2, downsample in self.down:
            h = block2(block1(h, film), film)
            skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, film)
        for (upsample, block1, block2), skip in zip(self.up, reversed(skips[:-1])):
            h = torch.cat([upsample(h), skip], dim=1)
            h = block2(block1(h, film), film)
        return self.final(h).transpose(-1, -2)
