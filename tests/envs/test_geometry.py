"""Segment and capsule distances against brute-force sampling, gripper layout by hand."""

import math

import torch

from beacon_rl.envs.geometry import (
    GripperGeometry,
    capsule_axis,
    capsule_gripper_distance,
    closest_points_segments,
    gripper_segments,
    point_line_distance,
)


def _brute_distance(p0, p1, q0, q1, n=401):
    s = torch.linspace(0, 1, n, dtype=torch.float64)
    ps = p0[:, None, :] + (p1 - p0)[:, None, :] * s[None, :, None]
    qs = q0[:, None, :] + (q1 - q0)[:, None, :] * s[None, :, None]
    return torch.cdist(ps, qs).flatten(1).min(dim=1).values


def test_segment_distance_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    p0, p1, q0, q1 = (torch.randn(300, 2, generator=g, dtype=torch.float64) * 3 for _ in range(4))
    dist, cp, cq = closest_points_segments(p0, p1, q0, q1)
    brute = _brute_distance(p0, p1, q0, q1)
    # the sampled minimum can only over-estimate, by at most one sample spacing
    assert torch.all(dist <= brute + 1e-9)
    assert torch.allclose(dist, brute, atol=0.05)
    assert torch.allclose((cp - cq).norm(dim=-1), dist)


def test_degenerate_segments_are_points():
    p = torch.tensor([[0.0, 3.0]])
    q0, q1 = torch.tensor([[-1.0, 0.0]]), torch.tensor([[1.0, 0.0]])
    dist, _, cq = closest_points_segments(p, p, q0, q1)
    assert torch.allclose(dist, torch.tensor([3.0]))
    assert torch.allclose(cq, torch.tensor([[0.0, 0.0]]))
    dist, _, _ = closest_points_segments(q0, q1, p, p)
    assert torch.allclose(dist, torch.tensor([3.0]))
    dist, _, _ = closest_points_segments(p, p, q0, q0)
    assert torch.allclose(dist, torch.tensor([math.hypot(1.0, 3.0)]))


def test_parallel_segments():
    dist, _, _ = closest_points_segments(
        torch.tensor([0.0, 0.0]), torch.tensor([2.0, 0.0]), torch.tensor([1.0, 1.5]), torch.tensor([5.0, 1.5])
    )
    assert torch.isclose(dist, torch.tensor(1.5))


def test_capsule_axis_from_double_angle():
    phi = math.radians(30)
    s = torch.tensor([1.0, 2.0, 4.0, math.cos(2 * phi), math.sin(2 * phi), 1.5])
    a0, a1 = capsule_axis(s)
    assert torch.allclose(a1 - a0, torch.tensor([4 * math.cos(phi), 4 * math.sin(phi)]), atol=1e-6)
    assert torch.allclose((a0 + a1) / 2, torch.tensor([1.0, 2.0]))


def test_gripper_segments_hand_built_pose():
    geo = GripperGeometry(palm_width=6.0, finger_length=5.0)
    seg = gripper_segments(torch.tensor([1.0, 1.0, math.pi / 2]), geo)
    # facing +y: the left finger (+y local) lies at world x = 1 - 3
    assert torch.allclose(seg[0], torch.tensor([[-2.0, 6.0], [-2.0, 1.0]]), atol=1e-6)
    assert torch.allclose(seg[1], torch.tensor([[-2.0, 1.0], [4.0, 1.0]]), atol=1e-6)
    assert torch.allclose(seg[2], torch.tensor([[4.0, 1.0], [4.0, 6.0]]), atol=1e-6)


def test_capsule_gripper_distance_per_segment():
    geo = GripperGeometry(palm_width=6.0, finger_length=5.0)
    seg = gripper_segments(torch.tensor([0.0, 0.0, 0.0]), geo)
    # a vertical capsule (phi = 90 deg) 2 cm in front of the palm, inside the U
    s = torch.tensor([2.0, 0.0, 2.0, -1.0, 0.0, 1.0])
    dist = capsule_gripper_distance(s, seg)
    assert torch.allclose(dist, torch.tensor([2.0, 2.0, 2.0]), atol=1e-6)
    # broadcast: [B, N] particles against [B] grippers
    states = s.expand(2, 5, 6)
    segs = torch.stack([seg, seg])[:, None]
    assert capsule_gripper_distance(states, segs).shape == (2, 5, 3)


def test_point_line_distance():
    d = point_line_distance(torch.tensor([3.0, 4.0]), torch.tensor([0.0, 0.0]), torch.tensor([1.0, 0.0]))
    assert torch.isclose(d, torch.tensor(4.0))
