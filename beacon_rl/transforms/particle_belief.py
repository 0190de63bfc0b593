"""The paper's particle filter over the hidden stalk (eq. 1-2) with manifold sampling, as a TorchRL Transform.

The belief is a weighted particle set per env, kept in the TensorDict as
("particles", "states") [B, N, 6] and ("particles", "weights") [B, N], so it survives
SerialEnv/ParallelEnv, is recorded in demonstrations, and is read back each step.
Every update is one batched torch computation over [B, N]: no loop over envs or particles.

One filter update on the observation z (the contact label of the new gripper pose), unless z and
the gripper pose repeat the last observation taken in (`repeat_tolerance`: the same reading is
not new evidence, and the belief stays as it is):

1. Likelihood, in log space, with x = (r - d_min) / sigma_c and d_min the capsule-axis distance to
   the nearest gripper segment k_hat: P(none) = 1 - sigmoid(x) (eq. 1); P(z = k) = 2 sigmoid(-|x|)
   (`likelihood="surface"`, the default) or sigmoid(x) (`"paper"`, eq. 1 as written), times
   epsilon if k_hat != k (eq. 2). docs/belief.md measures why the default is two-sided.
2. Manifold particle filter (Koval et al. 2013), on contact rows only: M = round(f N) of
   the particles with the lowest posterior weight are replaced by particles drawn from the
   belief before this observation (systematic sampling) and translated along the contact
   normal until they just touch the touching segment. Weights: the new particles are
   samples of a mixture component of the prior, prior' = (1 - f) * belief + f * manifold,
   so a kept particle's prior weight is (1 - f) w_i / sum_kept w, a manifold particle's is
   f / M, and every posterior weight is that prior weight times its eq. 1-2 likelihood,
   renormalised. When the belief predicted the contact the manifold keeps about a share f;
   when it did not, the manifold (likelihood ~ 1/2) takes nearly all the mass.
3. Recovery: if the belief gave the observation an evidence sum_i w_i P(z | s_i) below
   `min_evidence` (or a non-finite one), or the posterior cloud has collapsed, the set is
   re-drawn from the prior (the env's initial estimate and std), placed on the contact
   manifold for a contact, and weighted by eq. 1-2 (uniform if even that underflows);
   ("belief_info", "recovered") says so. The scale below which a cloud counts as collapsed
   is the floor: the prior std (5D) shrunk until its larger centre std equals sigma_c, the
   width of the contact sensor, i.e. the belief the sensor could just resolve (the angle
   pair takes 2 std_phi). A cloud whose weighted std is under `collapse_below` times the
   floor in every coordinate is made of (near-)duplicates: ESS cannot see this, since
   copies of one particle weigh as much as distinct ones, and no observation the sensor
   gives separates them again.
4. Systematic resampling when the effective sample size 1 / sum w^2 falls under
   `resample_below * N`, then roughening: Gaussian noise with std `roughening` (by default half
   the regularised particle filter's optimal kernel width for N, ~0.22 at N = 1000) times the
   weighted std of each of the 6 coordinates, or times the floor where that is larger (so
   roughening cannot shrink with a cloud that lost its diversity), the (cos 2phi, sin 2phi)
   pair projected back onto the unit circle, d and r clamped to >= 0.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from beacon_rl.envs.geometry import (
    GripperGeometry,
    capsule_gripper_sq_distances,
    capsule_touching_segment,
    gripper_segments,
    segment_normal,
    stalk_params,
    stalk_state,
)
from beacon_rl.fast import fused_draws, fused_filter
from beacon_rl.seeding import Seeds, env_generators
from beacon_rl.transforms.refilter import refilter
from beacon_rl.transforms.resampling import systematic_draw

ESS_KEY = ("belief_info", "ess")
RECOVERED_KEY = ("belief_info", "recovered")
# the last observation the filter took in (ParticleFilter.repeat_tolerance); NaN / -2 on a fresh belief
EVIDENCE_GRIPPER_KEY = ("belief_info", "evidence_gripper")
EVIDENCE_CONTACT_KEY = ("belief_info", "evidence_contact")
NO_EVIDENCE = -2
EVIDENCE_KEYS = (EVIDENCE_GRIPPER_KEY, EVIDENCE_CONTACT_KEY)
ESTIMATE_KEY = ("prior", "estimate")
PRIOR_STD_KEY = ("prior", "std")


LIKELIHOODS = ("surface", "paper")


def contact_log_likelihood(
    states: torch.Tensor,
    gripper: torch.Tensor,
    contact: torch.Tensor,
    geometry: GripperGeometry,
    sigma_c: float,
    epsilon: float,
    surface: bool = True,
) -> torch.Tensor:
    """log P(z | s) for particles states [B, N, 6], grippers [B, 4], contact z [B] -> [B, N].

    z = -1 is no contact, z = k in {0, 1, 2} contact on gripper segment k; k_hat = argmin_k
    of the axis distances, and a particle equidistant to two segments counts as a match.
    x = (r - d_min) / sigma_c; P(none) = 1 - sigmoid(x) (eq. 1). A contact scores
    2 sigmoid(-|x|) with `surface` (1 on the surface, falling off on both sides: the env never
    lets the gripper cut into the stalk, so a particle it cuts into is as wrong as one it misses),
    else sigmoid(x) as eq. 1 has it (rising to 1 inside: biased towards penetrating particles,
    docs/belief.md); times epsilon when k_hat != z (eq. 2).
    """
    left, palm, right = capsule_gripper_sq_distances(states, gripper[:, None], geometry)
    sq_min = torch.minimum(left, palm)
    sq_min = torch.minimum(sq_min, right, out=sq_min)
    d_min = sq_min.sqrt()
    x = torch.sub(states[..., 5], d_min, out=d_min).div_(sigma_c)
    z = contact.long()[:, None]
    log_alpha = F.logsigmoid(torch.where(z >= 0, x.abs().neg_(), x) if surface else x)
    touching = (z >= 0).to(states.dtype)
    sq_z = left.mul_(z == 0).add_(palm.mul_(z == 1)).add_(right.mul_(z == 2))  # 0 on rows without contact
    mismatch = sq_z.sub_(sq_min).sign_()  # 0 where segment z is the nearest, else 1 (on contact rows)
    log_mismatch = mismatch.mul_(math.log(epsilon)) if epsilon > 0 else mismatch.neg_().log1p_()
    if surface:
        log_mismatch = log_mismatch.add_(math.log(2.0))
    # none: log(1 - sigmoid(x)) = log(sigmoid(x)) - x; contact: log-sigmoid of its argument (+ log 2) (+ log epsilon)
    return log_alpha.sub_(x.mul_(1 - touching)).add_(log_mismatch.mul_(touching))


def regularised_bandwidth(num_particles: int, dim: int = 5) -> float:
    """Half the optimal Gaussian kernel width of a regularised particle filter, in units of the cloud's std:
    h = (4 / ((d + 2) N))^(1 / (d + 4)) / 2 (Musso, Oudjane and Le Gland 2001: h_opt over-smooths a
    multimodal posterior, and they advise half of it). d = 5: (c_x, c_y, d, phi, r)."""
    return 0.5 * (4.0 / ((dim + 2) * num_particles)) ** (1.0 / (dim + 4))


@functools.cache
def _compiled(fn):
    return torch.compile(fn, dynamic=True)  # one graph for every B and N (the manifold's M included)


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """1 / sum w^2 [B] of normalised weights [B, N]."""
    return 1.0 / weights.square().sum(-1)


class FilterDraws:
    """Every random number of the filter comes from here: uniform offsets for the systematic draws and
    standard normals for the prior draws and roughening. Row r draws from its own generator
    (`generators[r]`), so its numbers depend on its own stream only, not on the other rows nor on how
    many there are; `rows(index)` hands a subset of rows their generators. With `fused`, the rows are
    drawn in one call of fused_draws' extension where it is built (the same numbers), else one generator
    call per row and draw. The generators are CPU ones on every `device`: the numbers are drawn on the CPU
    and moved, so a filter on a GPU draws what it draws on the CPU (a CUDA generator's stream is another)."""

    def __init__(
        self,
        generators: Sequence[torch.Generator | None],
        dtype: torch.dtype,
        device: torch.device,
        fused: bool = True,
    ):
        self.generators, self.dtype, self.device, self.fused = list(generators), dtype, device, fused

    def rows(self, index: torch.Tensor) -> FilterDraws:
        return FilterDraws([self.generators[i] for i in index.tolist()], self.dtype, self.device, self.fused)

    def uniform(self, *shape: int, dim: int = 0) -> torch.Tensor:
        """U(0, 1) draws, `shape` per row, rows along `dim` (a view: each row's draws are contiguous)."""
        out = self._empty(shape)
        if not shape and self._fused(out):
            fused_draws.extension().uniform_rows(self.generators, out)
        else:
            self._per_row(torch.Tensor.uniform_, out)
        return out.movedim(0, dim).to(self.device)

    def normal(self, *shape: int, dim: int = 0) -> torch.Tensor:
        """N(0, 1) draws, `shape` per row, rows along `dim` (a view: each row's draws are contiguous)."""
        out = self._empty(shape)
        if self._fused(out):
            fused_draws.extension().normal_rows(self.generators, out)
        else:
            self._per_row(torch.Tensor.normal_, out)
        return out.movedim(0, dim).to(self.device)

    def uniform_then_normal(self, *shape: int) -> tuple[torch.Tensor, torch.Tensor]:
        """One U(0, 1) draw [rows] and then N(0, 1) draws [rows, *shape] per row, in one pass over the
        generators: the numbers of uniform() followed by normal(*shape)."""
        offsets, noise = self._empty(()), self._empty(shape)
        if self._fused(noise):
            fused_draws.extension().uniform_then_normal_rows(self.generators, offsets, noise)
        else:
            for offset, row, generator in zip(offsets.unbind(0), noise.unbind(0), self.generators):
                offset.uniform_(generator=generator)
                row.normal_(generator=generator)
        return offsets.to(self.device), noise.to(self.device)

    def _fused(self, out: torch.Tensor) -> bool:
        return self.fused and fused_draws.usable(out, self.generators)

    def _empty(self, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.empty((len(self.generators), *shape), dtype=self.dtype, device="cpu")

    def _per_row(self, fill, out: torch.Tensor) -> None:
        """fill_(row, generator=) per row: the numbers of torch.rand / torch.randn(shape, generator=)."""
        for row, generator in zip(out.unbind(0), self.generators):
            fill(row, generator=generator)


def systematic_resample(weights: torch.Tensor, num: int, draws: FilterDraws, fused: bool = True) -> torch.Tensor:
    """Indices [B, num] drawn from weights [B, N] by systematic resampling, one random offset per row."""
    return systematic_draw(weights, num, draws.uniform(), fused=fused)


def draw_around(estimate: torch.Tensor, std: torch.Tensor, num: int, draws: FilterDraws) -> torch.Tensor:
    """num particles [B, num, 6] around estimate [B, 6], Gaussian with std [B, 5] in (c_x, c_y, d, phi, r)."""
    noise = draws.normal(num, 5)
    return columns_first(stalk_state(stalk_params(estimate)[..., None, :] + std[..., None, :] * noise))


def columns_first(states: torch.Tensor) -> torch.Tensor:
    """states [B, N, 6] laid out as [6, B, N] in memory, so each coordinate is contiguous.

    The filter reads and writes coordinate by coordinate; strided columns cost it several
    times more per element on CPU. A tensor already in this layout is returned as is.
    """
    by_coordinate = states.permute(2, 0, 1)
    return states if by_coordinate.is_contiguous() else by_coordinate.contiguous().permute(1, 2, 0)


def weighted_std(states: torch.Tensor, weights: torch.Tensor, fused: bool = True) -> torch.Tensor:
    """Weighted std [B, 6] of each coordinate of particles states [B, N, 6] with normalised weights [B, N]."""
    by_coordinate = columns_first(states).permute(2, 0, 1)
    if fused and fused_filter.usable(by_coordinate, weights):
        return fused_filter.weighted_std(by_coordinate, weights)
    weighted = by_coordinate * weights
    mean = weighted.sum(-1, keepdim=True)
    return torch.sub(by_coordinate, mean, out=weighted).square_().mul_(weights).sum(-1).sqrt_().T


def _gather_particles(states: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    return states.gather(1, index[..., None].expand(-1, -1, states.shape[-1]))


def _normalise_log(log_w: torch.Tensor) -> torch.Tensor:
    return log_w - torch.logsumexp(log_w, dim=-1, keepdim=True)


def _pose(gripper: torch.Tensor) -> torch.Tensor:
    return torch.stack((gripper[..., 0], gripper[..., 1], torch.atan2(gripper[..., 3], gripper[..., 2])), dim=-1)


@dataclass(frozen=True)
class ParticleFilter:
    """The filter's parameters and its batched update; the Transform below moves its state through TensorDicts.

    num_particles: N per env (the paper: 1000).
    sigma_c: sharpness of the contact sigmoid, cm (eq. 1).
    epsilon: likelihood factor for a contact on another segment than the nearest (eq. 2).
    manifold_fraction: share f of the set re-drawn on the contact manifold on each contact.
    resample_below: resample when ESS < resample_below * N.
    likelihood: "surface" (two-sided contact term, the default) or "paper" (eq. 1 as written); see
        contact_log_likelihood.
    roughening: std of the post-resampling jitter, as a fraction of the weighted std (or of the floor);
        None: regularised_bandwidth(num_particles), ~0.22 at N = 1000.
    repeat_tolerance: an observation with the contact label of the last one the filter took in, at a
        gripper pose within this distance of that one's in every coordinate (cm, and cos / sin of the
        heading), carries no new evidence and leaves the belief as it is (a gripper resting on the stalk
        reads the same contact for many steps; multiplying it in each time makes the cloud over-confident).
        0 takes in every observation.
    collapse_below: a posterior narrower than this fraction of the floor in every coordinate
        is a collapse and triggers the recovery (0 turns the check off).
    min_evidence: below this marginal likelihood of an observation the set is re-drawn.
    gripper: the gripper's segments (must match the env's).
    compile: run eq. 1-2 and the manifold projection through torch.compile (fused loops;
        the first call of a process compiles, once for all shapes; timings in docs/benchmarks.md).
    fused: on CPU, run eq. 1-2, the manifold projection, the systematic draws, the weighted std and the
        roughening in the C++ kernel of fused_filter, and ParticleBelief's per-row draws in fused_draws'
        (the same numbers bit for bit, ~2.5x faster together; the torch code runs where they are not
        built, and on other devices).
    """

    num_particles: int = 1000
    sigma_c: float = 0.1
    epsilon: float = 0.1
    manifold_fraction: float = 0.1
    resample_below: float = 0.5
    roughening: float | None = None
    collapse_below: float = 0.1
    min_evidence: float = 1e-6
    gripper: GripperGeometry = GripperGeometry()
    likelihood: str = "surface"
    repeat_tolerance: float = 1e-2
    compile: bool = False
    fused: bool = True

    def __post_init__(self):
        if isinstance(self.num_particles, bool) or not isinstance(self.num_particles, int) or self.num_particles < 1:
            raise ValueError(f"num_particles must be an integer >= 1, got {self.num_particles!r}")
        if not self.sigma_c > 0:
            raise ValueError(f"sigma_c must be > 0 (cm), got {self.sigma_c!r}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must lie in [0, 1], got {self.epsilon!r}")
        if not 0.0 <= self.manifold_fraction <= 1.0:
            raise ValueError(f"manifold_fraction must lie in [0, 1], got {self.manifold_fraction!r}")
        if not 0.0 <= self.resample_below <= 1.0:
            raise ValueError(f"resample_below must lie in [0, 1], got {self.resample_below!r}")
        if self.roughening is not None and not self.roughening >= 0:
            raise ValueError(f"roughening must be >= 0 or None (the regularised bandwidth), got {self.roughening!r}")
        if self.likelihood not in LIKELIHOODS:
            raise ValueError(f"likelihood must be one of {', '.join(LIKELIHOODS)}, got {self.likelihood!r}")
        if not self.repeat_tolerance >= 0:
            raise ValueError(f"repeat_tolerance must be >= 0 (cm), got {self.repeat_tolerance!r}")
        if not 0.0 <= self.collapse_below <= 1.0:
            raise ValueError(f"collapse_below must lie in [0, 1], got {self.collapse_below!r}")
        if not 0.0 <= self.min_evidence < 1.0:
            raise ValueError(f"min_evidence must lie in [0, 1), got {self.min_evidence!r}")

    @property
    def roughening_scale(self) -> float:
        return regularised_bandwidth(self.num_particles) if self.roughening is None else self.roughening

    @property
    def num_manifold(self) -> int:
        return round(self.manifold_fraction * self.num_particles)

    def spread_floor(self, std: torch.Tensor) -> torch.Tensor:
        """The floor [B, 6] of the prior std [B, 5]: the prior shrunk until its larger centre std is sigma_c."""
        shrink = (self.sigma_c / std[:, :2].amax(-1, keepdim=True)).clamp(max=1.0)
        floor = std * shrink
        return torch.cat((floor[:, :3], 2 * floor[:, 3:4], 2 * floor[:, 3:4], floor[:, 4:]), -1)

    def log_likelihood(self, states: torch.Tensor, gripper: torch.Tensor, contact: torch.Tensor) -> torch.Tensor:
        if self._fused(states, gripper):
            by_coordinate = columns_first(states).permute(2, 0, 1)
            return fused_filter.contact_log_likelihood(
                by_coordinate, gripper, contact, self.gripper, self.sigma_c, self.epsilon, self.surface
            )
        fn = _compiled(contact_log_likelihood) if self.compile else contact_log_likelihood
        return fn(states, gripper, contact, self.gripper, self.sigma_c, self.epsilon, self.surface)

    @property
    def surface(self) -> bool:
        return self.likelihood == "surface"

    def repeated(
        self, gripper: torch.Tensor, contact: torch.Tensor, last_gripper: torch.Tensor, last_contact: torch.Tensor
    ) -> torch.Tensor:
        """[B] rows whose observation (gripper [B, 4], contact [B]) repeats the last one taken in (see
        repeat_tolerance); a NaN last gripper (a fresh belief) never matches."""
        if self.repeat_tolerance == 0:
            return torch.zeros_like(contact, dtype=torch.bool)
        moved = (gripper - last_gripper).abs().amax(-1)
        return (contact.long() == last_contact.long()) & (moved <= self.repeat_tolerance)

    def _fused(self, *tensors: torch.Tensor) -> bool:
        return self.fused and not self.compile and fused_filter.usable(*tensors)

    def touching(self, states: torch.Tensor, segment: torch.Tensor) -> torch.Tensor:
        fn = _compiled(capsule_touching_segment) if self.compile else capsule_touching_segment
        return fn(states, segment)

    def initial(
        self, estimate: torch.Tensor, std: torch.Tensor, draws: FilterDraws
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(states [B, N, 6], uniform weights [B, N]) drawn around the prior estimate."""
        states = draw_around(estimate, std, self.num_particles, draws)
        return states, torch.full(states.shape[:-1], 1.0 / self.num_particles, dtype=states.dtype, device=states.device)

    def update(
        self,
        states: torch.Tensor,
        weights: torch.Tensor,
        gripper: torch.Tensor,
        contact: torch.Tensor,
        estimate: torch.Tensor,
        std: torch.Tensor,
        draws: FilterDraws,
        repeated: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step on observation contact [B] at gripper [B, 4]: (states, weights, ess [B], recovered [B]).

        ess is that of the posterior weights before any resampling of this step. Steps 2-4
        of the module docstring run on the rows that need them, gathered by index. Rows in
        `repeated` [B] (see `repeated()`) keep their belief and draw nothing.
        States come back columns-first (see columns_first).
        """
        states = columns_first(states)
        if repeated is None or not bool(repeated.any()):
            return self._update(states, weights, gripper, contact, estimate, std, draws)
        ess, recovered = effective_sample_size(weights), torch.zeros_like(repeated)
        rows = (~repeated).nonzero().squeeze(-1)
        if rows.numel() == 0:
            return states, weights, ess, recovered
        states, weights, ess, recovered = _on_rows(
            rows, self._update_rows, (states, weights, ess, recovered), gripper, contact, estimate, std, draws
        )
        return columns_first(states), weights, ess, recovered

    def _update_rows(self, states, weights, _ess, _recovered, gripper, contact, estimate, std, draws):
        """_update on the rows _on_rows hands over (their _ess and _recovered are recomputed)."""
        return self._update(states, weights, gripper, contact, estimate, std, draws)

    def _update(self, states, weights, gripper, contact, estimate, std, draws):
        states = columns_first(states)
        contact = contact.long()
        log_prior = weights.log()
        log_lik = self.log_likelihood(states, gripper, contact)
        log_post = log_prior + log_lik
        log_evidence = torch.logsumexp(log_post, dim=-1)
        recovered = ~(log_evidence >= math.log(max(self.min_evidence, 1e-300)))

        rows = (contact >= 0).nonzero().squeeze(-1)
        if self.num_manifold > 0 and rows.numel() > 0:
            states, log_prior, log_lik = _on_rows(
                rows, self._add_manifold, (states, log_prior, log_lik), weights, gripper, contact, draws
            )
            log_post = log_prior.add_(log_lik)
        log_norm = torch.logsumexp(log_post, -1, keepdim=True)
        recovered = recovered | ~torch.isfinite(log_norm[:, 0])
        weights = log_post.sub_(log_norm).exp_()
        spread, floor = weighted_std(states, weights, fused=self._fused(weights)), self.spread_floor(std)
        recovered = recovered | (spread < self.collapse_below * floor).all(-1)

        rows = recovered.nonzero().squeeze(-1)
        if rows.numel() > 0:
            states, weights, spread = _on_rows(
                rows, self._reseed, (states, weights, spread), estimate, std, gripper, contact, draws
            )

        ess = effective_sample_size(weights)
        rows = (ess < self.resample_below * self.num_particles).nonzero().squeeze(-1)
        if rows.numel() > 0:
            states, weights = _on_rows(
                rows, self._resample_roughened, (states, weights), torch.maximum(spread, floor), draws
            )
        return columns_first(states), weights, ess, recovered

    def _add_manifold(self, states, log_prior, log_lik, weights, gripper, contact, draws):
        """Replace the M lowest-posterior particles by belief samples moved onto segment z's contact manifold.

        Gives back (states, log prior, log likelihood) of the new set; log_prior and log_lik are overwritten.
        """
        m, n = self.num_manifold, self.num_particles
        segment = gripper_segments(_pose(gripper), self.gripper)[
            torch.arange(contact.shape[0], device=contact.device), contact
        ]
        ancestors = systematic_resample(weights, m, draws, fused=self._fused(weights))
        fused = self._fused(states, gripper)
        states = columns_first(states)
        by_coordinate = states.permute(2, 0, 1)  # [6, B, N], contiguous
        if fused:
            normal = segment_normal(segment)
            on_manifold = fused_filter.touching_segment(by_coordinate, ancestors, segment, normal).permute(1, 2, 0)
        else:
            on_manifold = columns_first(self.touching(_gather_particles(states, ancestors), segment[:, None]))
        replace = torch.topk(log_prior + log_lik, m, dim=-1, largest=False, sorted=False).indices
        kept_mass = (1.0 - weights.gather(1, replace).sum(-1, keepdim=True)).clamp_min(1e-30)
        f = m / n
        log_mix = log_prior.sub_(kept_mass.log()).add_(math.log1p(-f) if f < 1 else -math.inf)
        log_mix = log_mix.scatter_(1, replace, math.log(f / m))
        new = on_manifold.permute(2, 0, 1)  # [6, B, M], contiguous
        if fused:
            by_coordinate = fused_filter.replace_columns(by_coordinate, replace, new)
        else:
            flat = (replace + torch.arange(0, replace.shape[0] * n, n, device=replace.device)[:, None]).view(-1)
            by_coordinate = by_coordinate.clone()
            by_coordinate.view(6, -1).index_copy_(1, flat, new.reshape(6, -1))
        log_lik = log_lik.scatter_(1, replace, self.log_likelihood(on_manifold, gripper, contact))
        return by_coordinate.permute(1, 2, 0), log_mix, log_lik

    def _reseed(self, _states, _weights, _spread, estimate, std, gripper, contact, draws):
        """A fresh set (replacing _states, _weights and their _spread) from the prior, on the contact
        manifold for contacts, weighted by eq. 1-2 (uniform if even that underflows)."""
        fresh = draw_around(estimate, std, self.num_particles, draws)
        segment = gripper_segments(_pose(gripper), self.gripper)[
            torch.arange(contact.shape[0], device=contact.device), contact.clamp_min(0)
        ]
        touching = (contact >= 0)[:, None, None]
        fresh = columns_first(torch.where(touching, self.touching(fresh, segment[:, None]), fresh))
        log_post = _normalise_log(self.log_likelihood(fresh, gripper, contact))
        uniform = torch.full_like(log_post, -math.log(self.num_particles))
        weights = torch.where(torch.isfinite(log_post).all(-1, keepdim=True), log_post, uniform).exp()
        return fresh, weights, weighted_std(fresh, weights)

    def _resample_roughened(self, states, weights, scale, draws):
        """Systematic resampling plus Gaussian roughening with std roughening * scale [rows, 6] per coordinate."""
        rows, n = weights.shape
        by_coordinate = columns_first(states).permute(2, 0, 1)  # [6, rows, n], contiguous
        offsets, noise = draws.uniform_then_normal(6, n)  # [rows], [rows, 6, n]
        drawn = systematic_draw(weights, n, offsets, fused=self._fused(weights))
        if self._fused(by_coordinate, scale, noise):
            moved = fused_filter.roughen(by_coordinate, drawn, self.roughening_scale * scale.T, noise)
            return moved.permute(1, 2, 0), torch.full_like(weights, 1.0 / n)
        flat = drawn + torch.arange(0, rows * n, n, device=weights.device)[:, None]
        moved = by_coordinate.reshape(6, rows * n).index_select(1, flat.view(-1)).view(6, rows, n)
        moved.addcmul_(self.roughening_scale * scale.T[..., None], noise.movedim(0, 1))
        moved[2].clamp_(min=0.0)
        moved[5].clamp_(min=0.0)
        moved[3:5] *= (moved[3].square() + moved[4].square()).clamp_min_(1e-18).rsqrt_()
        return moved.permute(1, 2, 0), torch.full_like(weights, 1.0 / n)


def _no_evidence(weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(evidence gripper [B, 4] NaN, evidence contact [B] NO_EVIDENCE): a belief that has taken in nothing yet."""
    rows = weights.shape[0]
    return weights.new_full((rows, 4), math.nan), torch.full((rows,), NO_EVIDENCE, device=weights.device)


def _on_rows(rows: torch.Tensor, fn, tensors: tuple[torch.Tensor, ...], *row_args):
    """Apply fn(*tensors[rows], *row_args[rows]) and put its results back into copies of tensors on those rows.

    The rows needing manifold sampling, recovery or resampling are gathered by index so the
    others cost nothing; when every row needs it, no gathering happens at all.
    """
    if rows.numel() == tensors[0].shape[0]:
        return fn(*tensors, *row_args)
    results = fn(
        *(t.index_select(0, rows) for t in tensors),
        *(_row_subset(a, rows) for a in row_args),
    )
    return tuple(full.index_copy(0, rows, part) for full, part in zip(tensors, results))


def _row_subset(arg, rows: torch.Tensor):
    if isinstance(arg, torch.Tensor):
        return arg.index_select(0, rows)
    return arg.rows(rows) if isinstance(arg, FilterDraws) else arg


def ensure_composite(spec: Composite, key: str) -> Composite:
    """The sub-Composite spec[key], created empty if absent (several transforms share "belief_info")."""
    if key not in spec.keys():
        spec[key] = Composite(shape=spec.shape, device=spec.device)
    return spec[key]


class ParticleBelief(Transform):
    """Keeps the particle belief of every env in the TensorDict; see the module docstring for one update.

    Reads "gripper", "contact", ("prior", "estimate") and ("prior", "std") (the env's k
    already scales that std, so one k governs estimate noise and particle spread); writes
    ("particles", "states"), ("particles", "weights"), ("belief_info", "ess"),
    ("belief_info", "recovered") and the observation last taken in, ("belief_info",
    "evidence_gripper" / "evidence_contact"); `out_key` names the particle group. `seed` (one per env or an int, as
    seeding.env_seeds) seeds one generator per env, so env b's particles depend on its own seed only; `gripper` must match the env's geometry. A reset
    redraws only the rows in "_reset". `forward` re-filters recorded steps (a [T] or [B, T]
    rollout) and gives back the beliefs a fresh env stack with this seed recorded.
    """

    def __init__(
        self,
        num_particles: int = 1000,
        *,
        seed: Seeds = 0,
        out_key: str = "particles",
        **filter_params,
    ):
        """filter_params: the other ParticleFilter fields (sigma_c, epsilon, ..., gripper), documented there."""
        self.filter = ParticleFilter(num_particles, **filter_params)
        self.states_key, self.weights_key = (out_key, "states"), (out_key, "weights")
        super().__init__(
            in_keys=["gripper", "contact", ESTIMATE_KEY, PRIOR_STD_KEY],
            out_keys=[self.states_key, self.weights_key, ESS_KEY, RECOVERED_KEY, *EVIDENCE_KEYS],
        )
        self.seed = seed
        self._generators: list[torch.Generator] | None = None

    def _draws(self, rows: int, dtype: torch.dtype, device: torch.device) -> FilterDraws:
        """The draws of all `rows` envs, from (CPU) generators made from `seed` at the first call."""
        if self._generators is None or len(self._generators) != rows:
            self._generators = env_generators(self.seed, rows)
        return FilterDraws(self._generators, dtype, device, fused=self.filter.fused)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        """A fresh set around the prior on the rows in "_reset" (all rows without it), drawn from those rows'
        generators only, so a batch-mate's reset leaves a row's stream alone; the other rows keep theirs.

        TorchRL's auto-reset (step_and_maybe_reset) passes "_reset" without the beliefs and keeps the
        other rows' values itself: those rows are then written blank (EnvBase drops them).
        """
        estimate = tensordict_reset.get(ESTIMATE_KEY)
        std = tensordict_reset.get(PRIOR_STD_KEY).to(estimate.dtype)
        batch, n = estimate.shape[:-1], self.filter.num_particles
        flat_est, flat_std = estimate.reshape(-1, 6), std.reshape(-1, 5)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        rows = None if reset is None else reset.reshape(-1).nonzero().squeeze(-1)
        draws = self._draws(flat_est.shape[0], estimate.dtype, estimate.device)
        if rows is not None:
            flat_est, flat_std, draws = flat_est.index_select(0, rows), flat_std.index_select(0, rows), draws.rows(rows)
        states, weights = self.filter.initial(flat_est, flat_std, draws)
        fresh = (
            states,
            weights,
            torch.full_like(weights[:, 0], float(n)),
            torch.zeros_like(weights[:, 0], dtype=torch.bool),
            *_no_evidence(weights),
        )
        if rows is not None:
            kept = self._kept_beliefs(tensordict, estimate.shape[:-1].numel(), weights)
            fresh = tuple(old.index_copy(0, rows, new) for old, new in zip(kept, fresh))
        self._write(tensordict_reset, batch, columns_first(fresh[0]), *fresh[1:])
        return tensordict_reset

    def _kept_beliefs(self, tensordict: TensorDictBase, rows: int, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(states [rows, N, 6], weights [rows, N], ess [rows], recovered [rows], evidence gripper [rows, 4] and
        contact [rows]) of the tensordict, or blank ones (zeros, uniform weights, no evidence) where it holds none."""
        n = self.filter.num_particles
        if tensordict.get(self.states_key, None) is None:
            weights = like.new_full((rows, n), 1.0 / n)
            return (
                like.new_zeros(rows, n, 6),
                weights,
                like.new_full((rows,), float(n)),
                torch.zeros(rows, dtype=torch.bool, device=like.device),
                *_no_evidence(weights),
            )
        return (
            tensordict.get(self.states_key).reshape(rows, n, 6),
            tensordict.get(self.weights_key).reshape(rows, n),
            tensordict.get(ESS_KEY).reshape(rows),
            tensordict.get(RECOVERED_KEY).reshape(rows),
            tensordict.get(EVIDENCE_GRIPPER_KEY).reshape(rows, 4),
            tensordict.get(EVIDENCE_CONTACT_KEY).reshape(rows),
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Re-filters recorded steps [..., T] (see refilter) with generators fresh from `seed`, as a new env stack would."""
        running, self._generators = self._generators, None
        try:
            return refilter(self, tensordict)
        finally:
            self._generators = running

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        states = tensordict.get(self.states_key)
        batch = states.shape[:-2]
        n = states.shape[-2]
        gripper = next_tensordict.get("gripper").reshape(-1, 4).to(states.dtype)
        estimate = next_tensordict.get(ESTIMATE_KEY, None)
        estimate = tensordict.get(ESTIMATE_KEY) if estimate is None else estimate
        std = next_tensordict.get(PRIOR_STD_KEY, None)
        std = tensordict.get(PRIOR_STD_KEY) if std is None else std
        contact = next_tensordict.get("contact").reshape(-1)
        last_gripper = tensordict.get(EVIDENCE_GRIPPER_KEY).reshape(-1, 4)
        last_contact = tensordict.get(EVIDENCE_CONTACT_KEY).reshape(-1)
        repeated = self.filter.repeated(gripper, contact, last_gripper, last_contact)
        out = self.filter.update(
            states.reshape(-1, n, 6),
            tensordict.get(self.weights_key).reshape(-1, n),
            gripper,
            contact,
            estimate.reshape(-1, 6).to(states.dtype),
            std.reshape(-1, 5).to(states.dtype),
            self._draws(gripper.shape[0], states.dtype, states.device),
            repeated,
        )
        taken = ~repeated
        evidence = (torch.where(taken[:, None], gripper, last_gripper), torch.where(taken, contact, last_contact))
        self._write(next_tensordict, batch, *out, *evidence)
        return next_tensordict

    def _write(self, td, batch, states, weights, ess, recovered, evidence_gripper, evidence_contact):
        n = states.shape[-2]
        td.set(self.states_key, states.reshape(*batch, n, 6))
        td.set(self.weights_key, weights.reshape(*batch, n))
        td.set(ESS_KEY, ess.reshape(*batch, 1))
        td.set(RECOVERED_KEY, recovered.reshape(*batch, 1))
        td.set(EVIDENCE_GRIPPER_KEY, evidence_gripper.reshape(*batch, 4))
        td.set(EVIDENCE_CONTACT_KEY, evidence_contact.reshape(*batch, 1).long())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch, device, n = observation_spec.shape, observation_spec.device, self.filter.num_particles
        dtype = observation_spec["gripper"].dtype
        particles = ensure_composite(observation_spec, self.states_key[0])
        particles["states"] = Unbounded(shape=(*batch, n, 6), dtype=dtype, device=device)
        particles["weights"] = Bounded(0.0, 1.0, shape=(*batch, n), dtype=dtype, device=device)
        info = ensure_composite(observation_spec, "belief_info")
        info["ess"] = Unbounded(shape=(*batch, 1), dtype=dtype, device=device)
        info["recovered"] = Binary(n=1, shape=(*batch, 1), dtype=torch.bool, device=device)
        info["evidence_gripper"] = Unbounded(shape=(*batch, 4), dtype=dtype, device=device)
        info["evidence_contact"] = Bounded(NO_EVIDENCE, 2, shape=(*batch, 1), dtype=torch.int64, device=device)
        return observation_spec
