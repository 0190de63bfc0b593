"""Systematic (low-variance) resampling, shared by the particle filter and the particle-set encoder."""

from __future__ import annotations

import torch


def systematic_draw(weights: torch.Tensor, num: int, offset: torch.Tensor) -> torch.Tensor:
    """Indices [..., num] of particles drawn from weights [..., N] (>= 0, positive sum).

    One offset [...] in [0, 1) per row places the positions u_j = (offset + j) / num * sum(w),
    j < num; particle i is drawn once for every u_j in [cdf_(i-1), cdf_i), so a particle of
    weight w_i is drawn floor or ceil of num * w_i / sum(w) times and a zero-weight particle
    (an empty interval) never.
    """
    cdf = weights.cumsum(-1)
    j = torch.arange(num, device=weights.device, dtype=weights.dtype)
    positions = (offset[..., None] + j) / num * cdf[..., -1:]
    index = torch.searchsorted(cdf.contiguous(), positions.contiguous(), right=True)
    # rounding can put the last position at sum(w): take the last particle of positive weight
    last = (weights.shape[-1] - 1) - (weights > 0).flip(-1).int().argmax(-1, keepdim=True)
    return torch.minimum(index, last)
