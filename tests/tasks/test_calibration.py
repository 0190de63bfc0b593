import math

import pytest
import torch

from beacon_rl.envs.geometry import GripperGeometry
from beacon_rl.envs.stalk_align import StalkAlignConfig
from beacon_rl.tasks.calibration import CHI2_95, CHI2_99, failure_classes, nees, over_bounds, truth_beaten
from beacon_rl.transforms import ParticleFilter


def _state(cx=0.0, cy=0.0, d=2.0, phi=0.0, r=1.0):
    return torch.tensor([cx, cy, d, math.cos(2 * phi), math.sin(2 * phi), r], dtype=torch.float64)


def _cross_cloud(sigmas):
    """Ten equal-weight particles: +-sigma_i along each of (c_x, c_y, d, phi, r) about _state(): mean _state(),
    covariance diag(0.2 sigma_i^2)."""
    particles = []
    for i, s in enumerate(sigmas):
        for sign in (1.0, -1.0):
            offsets = [0.0] * 5
            offsets[i] = sign * s
            particles.append(_state(offsets[0], offsets[1], 2.0 + offsets[2], offsets[3], 1.0 + offsets[4]))
    return torch.stack(particles)[None], torch.full((1, 10), 0.1, dtype=torch.float64)


def test_nees_by_hand():
    sigmas = [0.5, 0.4, 0.3, 0.2, 0.1]
    states, weights = _cross_cloud(sigmas)
    # one sigma off in c_x: 0.5^2 / (0.2 * 0.5^2) = 5; plus one sigma in phi: 5 + 5 = 10
    assert nees(states, weights, _state(cx=0.5)[None]).item() == pytest.approx(5.0)
    assert nees(states, weights, _state(cx=0.5, phi=0.2)[None]).item() == pytest.approx(10.0)
    # phi is an axis angle: pi - 0.2 is 0.2 the other way round, the same distance from the mean
    assert nees(states, weights, _state(phi=math.pi - 0.2)[None]).item() == pytest.approx(5.0)
    assert nees(states, weights, _state()[None]).item() == pytest.approx(0.0, abs=1e-12)


def test_over_bounds_counts_the_chi_square_tails():
    values = torch.tensor([1.0, CHI2_95 + 0.1, CHI2_99 + 0.1, 2.0])
    assert over_bounds(values) == (0.5, 0.25)
    assert all(math.isnan(v) for v in over_bounds(torch.zeros(0)))


@pytest.mark.parametrize("likelihood, beaten", [("paper", True), ("surface", False)])
def test_a_state_the_gripper_cuts_into_beats_the_truth_under_eq_1_only(likelihood, beaten):
    # a palm contact with the gripper at the origin facing +x (palm x = 0): the truth, a circle of radius 1 at
    # x = 1, just touches (x = 0); the "mean" at x = 0.9 is cut 0.1 cm into (x = 1): eq. 1 scores it
    # sigmoid(1) = 0.73 against the truth's 0.5, the surface model 2 sigmoid(-1) = 0.54 against 1
    pf = ParticleFilter(10, gripper=GripperGeometry(palm_width=6.0, finger_length=5.0), likelihood=likelihood)
    truth = torch.tensor([[1.0, 0.0, 0.0, 1.0, 0.0, 1.0]])
    mean = torch.tensor([[0.9, 0.0, 0.0, 1.0, 0.0, 1.0]])
    grippers, contacts = torch.tensor([[[0.0, 0.0, 1.0, 0.0]]]).expand(3, 1, 4), torch.ones(3, 1, dtype=torch.long)
    taken = torch.ones(3, 1, dtype=torch.bool)
    assert truth_beaten(pf, grippers, contacts, taken, truth, mean).item() is beaten
    assert not truth_beaten(pf, grippers, contacts, torch.zeros_like(taken), truth, mean).item()  # nothing taken in


def test_failure_classes_by_hand():
    config = StalkAlignConfig()
    stalk = torch.tensor([0.0, 0.0, 2.0, -1.0, 0.0, 1.0])  # at the origin, axis along y
    up = stalk + torch.tensor([0.0, 5.0, 0, 0, 0, 0])
    facing = torch.tensor([-1.0, 0.0, 0.0])  # 1 cm left of the stalk's centre, facing +x
    truth = torch.stack((stalk, up, stalk, stalk))
    belief = torch.stack((stalk, stalk, stalk, stalk))
    pose = torch.stack((facing, facing, facing + torch.tensor([0.0, 4.0, 0.0]), facing))
    deployed = torch.tensor([False, True, True, True])
    success = torch.tensor([False, False, False, True])
    classes = failure_classes(truth, belief, pose, deployed, success, config)
    assert classes["never_deployed"].tolist() == [True, False, False, False]
    assert classes["belief_wrong"].tolist() == [False, True, False, False]  # on its belief, the stalk elsewhere
    assert classes["motor"].tolist() == [False, False, True, False]  # 4 cm off its own (right) belief
