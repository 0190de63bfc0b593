"""Gripper-frame stalk inputs: hand-computed frames, the way back to the world frame, the stacks' specs."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from beacon_rl.envs.geometry import stalk_angle
from beacon_rl.tasks import ROWS, env_config, make_recording_env
from beacon_rl.tasks.eval_stack import make_eval_env
from beacon_rl.transforms.gripper_frame import (
    GripperFrameGaussian,
    covariance_from_summary,
    frame_map,
    gripper_frame_gaussian,
    to_gripper_frame,
)

# gripper at (1, 2) facing +y (theta = 90 deg); stalk centre 3 cm ahead of it, axis along +y (phi = 90 deg)
GRIPPER = torch.tensor([1.0, 2.0, 0.0, 1.0])
STALK = torch.tensor([1.0, 5.0, 2.0, -1.0, 0.0, 1.5])


def _random_pairs(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    theta, phi = torch.rand(n, generator=g) * 2 * math.pi, (torch.rand(n, generator=g) - 0.5) * math.pi
    gripper = torch.cat((torch.randn(n, 2, generator=g) * 5, theta.cos()[:, None], theta.sin()[:, None]), -1)
    state = torch.stack(
        (*torch.randn(2, n, generator=g) * 5, torch.rand(n, generator=g) + 1, (2 * phi).cos(), (2 * phi).sin(),
         torch.rand(n, generator=g) + 1), -1)  # fmt: skip
    return gripper.double(), state.double(), theta.double(), phi.double()


def test_state_in_the_gripper_frame_by_hand():
    # ahead 3 cm along the gripper's own x axis, axis aligned with the gripper (phi - theta = 0)
    expected = torch.tensor([3.0, 0.0, 2.0, 1.0, 0.0, 1.5])
    assert torch.allclose(to_gripper_frame(STALK, GRIPPER), expected, atol=1e-6)


def test_rotating_back_recovers_the_world_frame_values():
    gripper, state, theta, phi = _random_pairs()
    local = to_gripper_frame(state, gripper)
    a, b = frame_map(gripper)
    back = (a.transpose(-1, -2) @ (local - b)[..., None])[..., 0]  # A is orthogonal
    assert torch.allclose(back, state, atol=1e-9)
    relative = torch.remainder(stalk_angle(local) - (phi - theta) + math.pi / 2, math.pi) - math.pi / 2
    assert relative.abs().max() < 1e-6  # the angle read from the local encoding is phi - theta (mod pi)
    assert torch.allclose(local[:, :2].norm(dim=-1), (state[:, :2] - gripper[:, :2]).norm(dim=-1))


def _world_summary():
    """Mean STALK and a covariance with var (4, 1, .25, .04, .01, .09), cov_xy = 1, cov(x, cos 2phi) = 0.1."""
    cov = torch.diag(torch.tensor([4.0, 1.0, 0.25, 0.04, 0.01, 0.09]))
    cov[0, 1] = cov[1, 0] = 1.0
    cov[0, 3] = cov[3, 0] = 0.1
    upper = cov[torch.triu_indices(6, 6)[0], torch.triu_indices(6, 6)[1]]
    return torch.cat((STALK, upper)), cov


def test_gaussian_summary_as_log_std_and_correlations_by_hand():
    belief, _ = _world_summary()
    out = gripper_frame_gaussian(belief, GRIPPER)
    assert out.shape == (27,)
    assert torch.allclose(out[:6], torch.tensor([3.0, 0.0, 2.0, 1.0, 0.0, 1.5]), atol=1e-6)
    # theta = 90 deg: x' = y - 2, y' = -(x - 1); the angle block turns by -180 deg: (c', s') = -(c, s)
    # var x' = 1, var y' = 4, cov(x', y') = -1 -> corr -0.5; cov(y', c') = cov(-x, -c) = 0.1 -> corr 0.1 / (2 * 0.2)
    variance = torch.tensor([1.0, 4.0, 0.25, 0.04, 0.01, 0.09])
    assert torch.allclose(out[6:12], 0.5 * (variance + 1e-3**2).log(), atol=1e-6)  # std = sqrt(var + floor^2)
    corr = torch.zeros(6, 6)
    corr[0, 1], corr[1, 3] = -0.5, 0.25
    off = torch.triu_indices(6, 6, offset=1)
    assert torch.allclose(out[12:], corr[off[0], off[1]], atol=1e-5)


def test_log_std_and_correlations_map_back_to_the_covariance():
    gripper, _, _, _ = _random_pairs(8)
    g = torch.Generator().manual_seed(1)
    root = torch.randn(8, 6, 6, generator=g, dtype=torch.float64)
    cov = root @ root.transpose(-1, -2) + 0.1 * torch.eye(6, dtype=torch.float64)
    triu = torch.triu_indices(6, 6)
    belief = torch.cat((torch.randn(8, 6, generator=g, dtype=torch.float64), cov[:, triu[0], triu[1]]), -1)
    assert torch.allclose(covariance_from_summary(belief), cov)
    floor = 1e-3
    out = gripper_frame_gaussian(belief, gripper, std_floor=floor)
    std = out[:, 6:12].exp()
    corr = torch.eye(6, dtype=torch.float64).repeat(8, 1, 1)
    off = torch.triu_indices(6, 6, offset=1)
    corr[:, off[0], off[1]] = corr[:, off[1], off[0]] = out[:, 12:]
    local = corr * std[:, :, None] * std[:, None, :] - floor**2 * torch.eye(6, dtype=torch.float64)
    a, _ = frame_map(gripper)
    assert torch.allclose(a.transpose(-1, -2) @ local @ a, cov, atol=1e-9)


def test_a_collapsed_cloud_gives_finite_log_std():
    belief = torch.cat((STALK, torch.zeros(21)))
    out = gripper_frame_gaussian(belief, GRIPPER, std_floor=1e-3)
    assert torch.allclose(out[6:12], torch.full((6,), math.log(1e-3))) and (out[12:] == 0).all()
    with pytest.raises(ValueError, match="std_floor"):
        GripperFrameGaussian(std_floor=0.0)


@pytest.mark.parametrize("batch", [1, 3])
def test_recording_and_eval_stacks_pass_check_env_specs_and_agree_with_the_world_values(batch):
    env = make_recording_env("stalk", batch, env_config("stalk", 1.0), seed=0, particles=16)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert torch.allclose(td["gripper_frame", "truth"], to_gripper_frame(td["truth", "state"], td["gripper"]))
    assert torch.allclose(td["gripper_frame", "estimate"], to_gripper_frame(td["prior", "estimate"], td["gripper"]))
    assert torch.allclose(td["gripper_frame", "belief"], gripper_frame_gaussian(td["belief"], td["gripper"]))
    for name in ("beacon", "beacon_world", "privileged_on_init_estimate"):
        check_env_specs(make_eval_env(ROWS[name], batch, env_config("stalk", 1.0), 0, 2, 4, 4, particles=16), seed=0)
