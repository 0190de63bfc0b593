"""Geometry the particle filter adds: fast gripper-frame distances, contact-manifold projection, 5D <-> 6D."""

import math

import torch

from beacon_rl.envs.geometry import (
    GripperGeometry,
    capsule_gripper_distance,
    capsule_gripper_sq_distance_local,
    capsule_touching_segment,
    gripper_segments,
    stalk_params,
    stalk_state,
)

GEO = GripperGeometry(palm_width=6.0, finger_length=5.0)


def _random_scene(n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    params = torch.randn(n, 5, generator=g, dtype=torch.float64) * torch.tensor(
        [4.0, 4.0, 2.0, 2.0, 0.7], dtype=torch.float64
    )
    states = stalk_state(params)
    theta = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    pose = torch.stack(
        (torch.randn(n, generator=g, dtype=torch.float64), torch.randn(n, generator=g, dtype=torch.float64), theta), -1
    )
    return states, pose


def test_fast_distance_matches_generic_segments():
    states, pose = _random_scene()
    gripper = torch.stack((pose[:, 0], pose[:, 1], pose[:, 2].cos(), pose[:, 2].sin()), -1)
    fast = capsule_gripper_sq_distance_local(states, gripper, GEO).sqrt().T
    generic = capsule_gripper_distance(states, gripper_segments(pose, GEO))
    assert torch.allclose(fast, generic, atol=1e-9)
    assert (generic < 1e-9).any()  # crossings are part of the sample


def test_fast_distance_crossing_and_collinear_cases_by_hand():
    at_origin = torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=torch.float64)
    cases = {
        # horizontal axis (-1, 0)-(1, 0) crosses the palm: 0 to the palm, 3 to each finger
        (0.0, 0.0, 2.0, 0.0, 0.5): (3.0, 0.0, 3.0),
        # vertical axis on the palm's own line x = 0, y in [5, 7]: 2 from the palm's end (0, 3)
        (0.0, 6.0, 2.0, math.pi / 2, 0.5): (math.hypot(0.0, 2.0), 2.0, math.hypot(0.0, 8.0)),
        # horizontal axis (1, 3)-(4, 3) along the left finger: 0 to it, 1 to the palm end (0, 3)
        (2.5, 3.0, 3.0, 0.0, 0.5): (0.0, 1.0, 6.0),
    }
    for params, expected in cases.items():
        s = stalk_state(torch.tensor(params, dtype=torch.float64))
        got = capsule_gripper_sq_distance_local(s, at_origin, GEO).sqrt()
        assert torch.allclose(got, torch.tensor(expected, dtype=torch.float64), atol=1e-9), (params, got)


def test_touching_segment_puts_the_surface_on_the_segment():
    states, pose = _random_scene(2000, seed=1)
    segments = gripper_segments(pose, GEO)
    for k in range(3):
        moved = capsule_touching_segment(states, segments[:, k])
        dist = capsule_gripper_distance(moved, segments)[:, k]
        assert torch.allclose(dist, moved[:, 5], atol=1e-8)
        assert torch.equal(moved[:, 2:], states[:, 2:])  # only the centre moves


def test_touching_segment_by_hand():
    palm = torch.tensor([[0.0, 3.0], [0.0, -3.0]])
    circle = stalk_state(torch.tensor([4.0, 1.0, 0.0, 0.0, 1.0]))  # 4 cm in front of the palm
    assert torch.allclose(capsule_touching_segment(circle, palm)[:2], torch.tensor([1.0, 1.0]))
    crossing = stalk_state(torch.tensor([0.5, 0.0, 4.0, 0.0, 1.0]))  # axis (-1.5, 0)-(2.5, 0) through the palm
    assert torch.allclose(capsule_touching_segment(crossing, palm)[:2], torch.tensor([3.0, 0.0]), atol=1e-6)


def test_params_state_round_trip():
    params = torch.tensor([[1.0, -2.0, 3.0, math.radians(60.0), 1.5], [0.0, 0.0, 1.0, math.radians(-80.0), 1.0]])
    assert torch.allclose(stalk_params(stalk_state(params)), params, atol=1e-6)
    assert stalk_state(torch.tensor([0.0, 0.0, -1.0, 0.0, -0.5]))[[2, 5]].tolist() == [0.0, 0.0]
