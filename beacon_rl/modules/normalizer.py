"""Per-dimension min-max normalization to [-1, 1], stored as buffers so it travels with the policy."""

from __future__ import annotations

import torch
from torch import nn


class MinMaxNormalizer(nn.Module):
    """y = scale * x + offset maps each dimension's training range [min, max] onto [-1, 1].

    A dimension whose range is below `range_eps` (a constant flag, a never-touched contact) is only
    shifted so its value lands on 0: scaling it by 1 / range would blow tiny noise up to +-1.
    The statistics are buffers: saved in the state dict, moved with `.to()`, never trained.
    """

    def __init__(self, dim: int, range_eps: float = 1e-4):
        super().__init__()
        self.dim = dim
        self.range_eps = range_eps
        self.register_buffer("data_min", torch.full((dim,), -1.0))
        self.register_buffer("data_max", torch.full((dim,), 1.0))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> MinMaxNormalizer:
        """Fit on samples x [..., dim] (all leading dims are pooled)."""
        if x.shape[-1] != self.dim:
            raise ValueError(f"MinMaxNormalizer expects the last dim to be {self.dim}, got shape {tuple(x.shape)}")
        flat = x.reshape(-1, self.dim).to(self.scale.dtype)
        if flat.shape[0] == 0 or not torch.isfinite(flat).all():
            raise ValueError("MinMaxNormalizer.fit needs at least one sample and finite values")
        lo, hi = flat.min(0).values, flat.max(0).values
        span = hi - lo
        degenerate = span < self.range_eps
        scale = torch.where(degenerate, torch.ones_like(span), 2 / span.clamp(min=self.range_eps))
        offset = torch.where(degenerate, -(lo + hi) / 2, -1 - scale * lo)
        self.data_min.copy_(lo)
        self.data_max.copy_(hi)
        self.scale.copy_(scale)
        self.offset.copy_(offset)
        self.fitted.fill_(True)
        return self

    def _check(self, x: torch.Tensor) -> None:
        if not bool(self.fitted):
            raise ValueError("MinMaxNormalizer used before fit(): fit it on the training split first")
        if x.shape[-1] != self.dim:
            raise ValueError(f"MinMaxNormalizer expects the last dim to be {self.dim}, got shape {tuple(x.shape)}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        return x * self.scale + self.offset

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        self._check(y)
        return (y - self.offset) / self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalize(x)
