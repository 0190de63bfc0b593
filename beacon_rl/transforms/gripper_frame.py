"""Stalk inputs in the gripper's frame, the frame the actions act in.

A stalk state s = (c_x, c_y, d, cos 2phi, sin 2phi, r) seen from the gripper g = (g_x, g_y, cos th, sin th)
is A(th) s + b: the centre R(-th)(c - g), the angle (cos, sin) 2(phi - th) = R(-2th)(cos 2phi, sin 2phi),
d and r unchanged. Without it the policy has to compose R(-th)(c - g) itself through FiLM.

The map is affine, so a Gaussian summary's covariance maps as A Sigma A^T; its 27 numbers are then written
as mean (6), log standard deviations (6) and correlations (the 15 above the diagonal, row by row). Min-max
scaling of raw covariances squeezes the small variances that decide "commit now" into a sliver of [-1, 1];
their logarithms spread them out. `std_floor` (default 1e-3, in each coordinate's units) enters as
std = sqrt(var + std_floor^2), so a collapsed cloud gives a finite log std and correlations near 0.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from beacon_rl.transforms.particle_belief import ensure_composite

GRIPPER_FRAME = "gripper_frame"
STATE_DIM = 6
_TRIU = torch.triu_indices(STATE_DIM, STATE_DIM)  # the Gaussian summary's covariance layout
_OFF_DIAGONAL = torch.triu_indices(STATE_DIM, STATE_DIM, offset=1)  # the correlations' layout


def frame_map(gripper: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(A [..., 6, 6], b [..., 6]) with s_gripper = A s + b for grippers [..., 4] = (g_x, g_y, cos th, sin th)."""
    cos, sin = gripper[..., 2], gripper[..., 3]
    cos2, sin2 = cos * cos - sin * sin, 2 * cos * sin
    a = torch.zeros((*gripper.shape[:-1], STATE_DIM, STATE_DIM), dtype=gripper.dtype, device=gripper.device)
    a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1] = cos, sin, -sin, cos  # R(-th)
    a[..., 3, 3], a[..., 3, 4], a[..., 4, 3], a[..., 4, 4] = cos2, sin2, -sin2, cos2  # R(-2th)
    a[..., 2, 2] = a[..., 5, 5] = 1.0
    b = torch.zeros((*gripper.shape[:-1], STATE_DIM), dtype=gripper.dtype, device=gripper.device)
    b[..., :2] = -(a[..., :2, :2] @ gripper[..., :2, None])[..., 0]
    return a, b


def to_gripper_frame(state: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
    """Stalk states [..., 6] relative to the grippers [..., 4]."""
    a, b = frame_map(gripper)
    return (a @ state[..., None])[..., 0] + b


def covariance_from_summary(belief: torch.Tensor) -> torch.Tensor:
    """The symmetric covariance [..., 6, 6] from a Gaussian summary's upper triangle (belief[..., 6:])."""
    cov = belief.new_zeros((*belief.shape[:-1], STATE_DIM, STATE_DIM))
    cov[..., _TRIU[0], _TRIU[1]] = belief[..., STATE_DIM:]
    cov[..., _TRIU[1], _TRIU[0]] = belief[..., STATE_DIM:]
    return cov


def log_std_correlation(cov: torch.Tensor, std_floor: float) -> torch.Tensor:
    """(log std [..., 6], correlations [..., 15]) of covariances [..., 6, 6], concatenated; see the module."""
    std = torch.sqrt(torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0) + std_floor**2)
    corr = cov / (std[..., :, None] * std[..., None, :])
    return torch.cat((std.log(), corr[..., _OFF_DIAGONAL[0], _OFF_DIAGONAL[1]]), -1)


def gripper_frame_gaussian(belief: torch.Tensor, gripper: torch.Tensor, std_floor: float = 1e-3) -> torch.Tensor:
    """A 27D Gaussian summary (world mean + covariance triangle) as gripper-frame mean + log std + correlations."""
    a, b = frame_map(gripper)
    mean = (a @ belief[..., :STATE_DIM, None])[..., 0] + b
    cov = a @ covariance_from_summary(belief) @ a.transpose(-1, -2)
    return torch.cat((mean, log_std_correlation(cov, std_floor)), -1)


class _GripperFrameTransform(Transform):
    """Writes map(in_key, "gripper") [..., size] under out_key, at reset, after every step and on recorded data."""

    def __init__(self, in_key, out_key, map_fn, size: int):
        super().__init__(in_keys=[in_key, "gripper"], out_keys=[out_key])
        self.map_fn, self.size = map_fn, size

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        value, gripper = next_tensordict.get(self.in_keys[0]), next_tensordict.get(self.in_keys[1])
        next_tensordict.set(self.out_keys[0], self.map_fn(value, gripper.to(value.dtype)))
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec, out = observation_spec[self.in_keys[0]], self.out_keys[0]
        if isinstance(out, tuple):
            ensure_composite(observation_spec, out[0])
        observation_spec[out] = Unbounded(
            shape=(*observation_spec.shape, self.size), dtype=spec.dtype, device=spec.device
        )
        return observation_spec


class GripperFrameState(_GripperFrameTransform):
    """A 6D stalk state (the estimate, the truth) relative to the gripper."""

    def __init__(self, in_key, out_key):
        super().__init__(in_key, out_key, to_gripper_frame, STATE_DIM)


class GripperFrameGaussian(_GripperFrameTransform):
    """The 27D Gaussian summary as gripper-frame mean + log std + correlations (see the module docstring)."""

    def __init__(self, in_key="belief", out_key=(GRIPPER_FRAME, "belief"), std_floor: float = 1e-3):
        if not std_floor > 0:
            raise ValueError(f"GripperFrameGaussian std_floor must be > 0, got {std_floor!r}")
        self.std_floor = std_floor
        super().__init__(in_key, out_key, self._summary, 2 * STATE_DIM + len(_OFF_DIAGONAL[0]))

    def _summary(self, belief: torch.Tensor, gripper: torch.Tensor) -> torch.Tensor:
        return gripper_frame_gaussian(belief, gripper, self.std_floor)
