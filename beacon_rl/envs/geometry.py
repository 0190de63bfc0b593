"""Batched 2D geometry shared by the stalk env (contact, metrics) and the particle filter (eq. 1-2).

Everything broadcasts over leading dimensions, so one call covers [B] envs or [B, N]
particles. Units are cm and radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

_EPS = 1e-9


@dataclass(frozen=True)
class GripperGeometry:
    """A U of three thin segments in the gripper frame: x is the approach direction.

    The palm (k = 1) spans y in [-palm_width/2, palm_width/2] at x = 0, its centre is the
    gripper position; the left finger (k = 0, +y side) and right finger (k = 2, -y side)
    run from the palm ends forward to x = finger_length. The sensor is inserted from the
    palm centre along +x and reaches `sensor_reach` cm.
    """

    palm_width: float = 6.0
    finger_length: float = 5.0
    sensor_reach: float = 6.0

    def local_segments(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """[3, 2, 2]: segment k, endpoint j, (x, y) in the gripper frame."""
        w, L = self.palm_width / 2, self.finger_length
        return torch.tensor(
            [[[L, w], [0.0, w]], [[0.0, w], [0.0, -w]], [[0.0, -w], [L, -w]]],
            dtype=dtype,
            device=device,
        )


def rotate(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate 2D vectors v [..., 2] by the angle with the given cos and sin [...]."""
    x, y = v[..., 0], v[..., 1]
    return torch.stack((cos * x - sin * y, sin * x + cos * y), dim=-1)


def gripper_segments(pose: torch.Tensor, geometry: GripperGeometry) -> torch.Tensor:
    """World-frame segments [..., 3, 2, 2] of grippers at pose [..., 3] = (x, y, theta)."""
    local = geometry.local_segments(pose.dtype, pose.device)
    cos = torch.cos(pose[..., 2])[..., None, None]
    sin = torch.sin(pose[..., 2])[..., None, None]
    return rotate(local, cos, sin) + pose[..., None, None, :2]


def stalk_angle(state: torch.Tensor) -> torch.Tensor:
    """phi in (-pi/2, pi/2] from the double-angle encoding (cos 2phi, sin 2phi)."""
    return 0.5 * torch.atan2(state[..., 4], state[..., 3])


def capsule_axis(state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis endpoints ([..., 2], [..., 2]) of capsules s = (c_x, c_y, d, cos 2phi, sin 2phi, r).

    d is the distance between the two semicircle centres; a negative d (a perturbed
    particle) is treated as 0, a circle.
    """
    phi = stalk_angle(state)
    half = 0.5 * state[..., 2].clamp_min(0.0)
    offset = torch.stack((torch.cos(phi), torch.sin(phi)), dim=-1) * half[..., None]
    centre = state[..., :2]
    return centre - offset, centre + offset


def closest_points_segments(
    p0: torch.Tensor, p1: torch.Tensor, q0: torch.Tensor, q1: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Closest points between segments [p0, p1] and [q0, q1] (all [..., 2]).

    Returns (distance [...], point on p [..., 2], point on q [..., 2]). Degenerate
    segments (points) are handled. After Ericson, Real-Time Collision Detection 5.1.9.
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    a_safe, e_safe = a.clamp_min(_EPS), e.clamp_min(_EPS)
    denom = a * e - b * b
    s = torch.where(denom > _EPS, ((b * f - c * e) / denom.clamp_min(_EPS)).clamp(0, 1), torch.zeros_like(a))
    t = (b * s + f) / e_safe
    s = torch.where(t < 0, (-c / a_safe).clamp(0, 1), torch.where(t > 1, ((b - c) / a_safe).clamp(0, 1), s))
    t = t.clamp(0, 1)
    p_is_point, q_is_point = a <= _EPS, e <= _EPS
    s = torch.where(p_is_point, torch.zeros_like(s), torch.where(q_is_point, (-c / a_safe).clamp(0, 1), s))
    t = torch.where(q_is_point, torch.zeros_like(t), torch.where(p_is_point, (f / e_safe).clamp(0, 1), t))
    cp = p0 + d1 * s[..., None]
    cq = q0 + d2 * t[..., None]
    return (cp - cq).norm(dim=-1), cp, cq


def capsule_gripper_distance(state: torch.Tensor, segments: torch.Tensor) -> torch.Tensor:
    """Distance [..., 3] from each capsule axis to each gripper segment.

    state [..., 6] and segments [..., 3, 2, 2] broadcast: pass state [B, N, 6] with
    segments [B, 1, 3, 2, 2] to get every particle against its env's gripper.
    Subtract r for the surface clearance.
    """
    a0, a1 = capsule_axis(state)
    dist, _, _ = closest_points_segments(
        a0[..., None, :], a1[..., None, :], segments[..., 0, :], segments[..., 1, :]
    )
    return dist


def point_line_distance(point: torch.Tensor, origin: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Distance [...] from point to the infinite line origin + t * direction (unit)."""
    rel = point - origin
    return (rel[..., 0] * direction[..., 1] - rel[..., 1] * direction[..., 0]).abs()
