"""Does the stalk belief know what it knows? The filter-consistency test, the history test, failure classes.

NEES: the truth's normalised estimation error squared e^T Sigma^-1 e under the particle cloud, e the truth
minus the cloud's weighted mean in (c_x, c_y, d, phi, r) and Sigma the particles' weighted covariance there
(phi the axis angle: its circular mean, deviations wrapped to (-pi/2, pi/2]). For a calibrated belief it is
chi-square with 5 degrees of freedom, so about 5% of steps lie above CHI2_95 and 1% above CHI2_99; many more
is an over-confident belief. docs/belief.md has the figures.

History test: score an episode's whole observation sequence (the readings the filter took in) under the
filter's own likelihood, once for the truth and once for the final belief mean; a model that prefers the
wrong state over the truth on the very data it saw is biased, and more particles only fit that bias better.
"""

from __future__ import annotations

import math

import torch

from beacon_rl.envs.stalk_align import StalkAlignConfig, alignment_metrics

CHI2_95, CHI2_99 = 11.0705, 15.0863  # chi-square quantiles, 5 degrees of freedom
COVARIANCE_JITTER = 1e-12  # added to Sigma's diagonal so a cloud of copies gives a huge but finite NEES


def _wrap_half_turn(angle: torch.Tensor) -> torch.Tensor:
    """Axis angles are defined modulo pi: wrapped to (-pi/2, pi/2]."""
    return angle - math.pi * torch.round(angle / math.pi)


def as_stalk_state(mean: torch.Tensor) -> torch.Tensor:
    """The stalk state [..., 6] of a particle mean [..., 6] (GaussianSummary's first 6): the (cos 2phi, sin 2phi)
    pair put back on the unit circle, which makes phi the particles' circular mean."""
    return torch.cat((mean[..., :3], torch.nn.functional.normalize(mean[..., 3:5], dim=-1), mean[..., 5:]), -1)


def belief_mean_state(states: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The stalk state [..., 6] at the weighted mean of particles states [..., N, 6], weights [..., N]."""
    return as_stalk_state((weights[..., None] * states).sum(-2))


def _relative(states: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """(c_x, c_y, d, phi, r) [..., 5] of stalk states [..., 6] relative to the stalk state mean [..., 6]."""
    phi = 0.5 * torch.atan2(states[..., 4], states[..., 3])
    phi_mean = 0.5 * torch.atan2(mean[..., 4], mean[..., 3])
    linear = states[..., [0, 1, 2, 5]] - mean[..., [0, 1, 2, 5]]
    return torch.cat((linear[..., :3], _wrap_half_turn(phi - phi_mean)[..., None], linear[..., 3:]), -1)


def nees(states: torch.Tensor, weights: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """NEES [...] of the truth [..., 6] under particles states [..., N, 6] with normalised weights [..., N]."""
    states, weights, truth = states.double(), weights.double(), truth.double()
    mean = belief_mean_state(states, weights)
    centred = _relative(states, mean[..., None, :])
    cov = (weights[..., None] * centred).transpose(-1, -2) @ centred
    cov = cov + COVARIANCE_JITTER * torch.eye(5, dtype=cov.dtype, device=cov.device)
    error = _relative(truth, mean)[..., None]
    return (error.transpose(-1, -2) @ torch.linalg.solve(cov, error))[..., 0, 0]


def over_bounds(values: torch.Tensor) -> tuple[float, float]:
    """The fractions of NEES values above the chi-square(5) 95% and 99% bounds (NaN when there are none)."""
    if values.numel() == 0:
        return math.nan, math.nan
    return float((values > CHI2_95).double().mean()), float((values > CHI2_99).double().mean())


def truth_beaten(filter_, grippers: torch.Tensor, contacts: torch.Tensor, taken: torch.Tensor, truth, final_mean):
    """[B] whether the final belief mean [B, 6] scores higher than the truth [B, 6] on the episode's readings
    (grippers [T, B, 4], contacts [T, B], the steps the filter took in `taken` [T, B]) under filter_'s likelihood."""
    steps, batch = contacts.shape
    candidates = torch.stack((truth, final_mean), 1).to(grippers.dtype)  # [B, 2, 6]
    log_lik = filter_.log_likelihood(
        candidates.repeat(steps, 1, 1), grippers.reshape(-1, 4), contacts.reshape(-1)
    ).view(steps, batch, 2)
    total = (log_lik.double() * taken[..., None]).sum(0)
    return total[:, 1] > total[:, 0]


FAILURES = ("never_deployed", "belief_wrong", "motor")


def failure_classes(
    truth: torch.Tensor,
    belief_mean: torch.Tensor,
    pose: torch.Tensor,
    deployed: torch.Tensor,
    success: torch.Tensor,
    config: StalkAlignConfig,
) -> dict[str, torch.Tensor]:
    """Each failed stalk episode's class [E] bool, from its last step (truth, belief mean [E, 6], gripper pose
    [E, 3], deployed, success [E]): never_deployed (the step budget ran out); belief_wrong (deployed where the
    insertion would have succeeded on the belief mean: the gripper did what its belief said, the belief was off);
    motor (deployed off its own belief: the belief mean would have failed too)."""
    failed = ~success
    on_belief = alignment_metrics(belief_mean, pose, deployed, config)["success"]
    return {
        "never_deployed": failed & ~deployed,
        "belief_wrong": failed & deployed & on_belief,
        "motor": failed & deployed & ~on_belief,
    }
