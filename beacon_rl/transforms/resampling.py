"""Systematic (low-variance) resampling, shared by the particle filter and the particle-set encoder."""

from __future__ import annotations

import torch

from beacon_rl.fast import fused_filter


def systematic_draw(weights: torch.Tensor, num: int, offset: torch.Tensor, fused: bool = True) -> torch.Tensor:
    """Indices [..., num], ascending, of particles drawn from weights [..., N] (>= 0, positive sum).

    One offset [...] in [0, 1) per row places the positions u_j = (offset + j) / num * sum(w),
    j < num; particle i is drawn once for every u_j in [cdf_(i-1), cdf_i), so a particle of
    weight w_i is drawn floor or ceil of num * w_i / sum(w) times and a zero-weight particle
    (an empty interval) never. In O(N), with no search: the positions below cdf_i number
    b_i = ceil(cdf_i num / sum(w) - offset), and the particle drawn at u_j is the number of
    particles with b_i <= j (a histogram of the b_i, summed up). With `fused`, CPU rows run in the
    C++ kernel of fused_filter (the same indices).
    """
    if fused and fused_filter.usable(weights, offset):
        flat = fused_filter.systematic_draw(weights.reshape(-1, weights.shape[-1]), num, offset.reshape(-1))
        return flat.view(*weights.shape[:-1], num)
    cdf = weights.cumsum(-1)
    total = cdf[..., -1:]
    below = (cdf * (num / total)).sub_(offset[..., None]).ceil_().clamp_(0, num).long()
    hist = torch.zeros((*weights.shape[:-1], num + 1), dtype=torch.long, device=weights.device)
    index = hist.scatter_add_(-1, below, hist.new_ones(()).expand_as(below))[..., :num].cumsum(-1)
    # rounding can put the last position at sum(w): take the particle where the cdf reaches sum(w)
    return torch.minimum(index, (cdf < total).sum(-1, keepdim=True))
