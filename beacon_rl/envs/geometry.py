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


def dot2(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """u . v [...] of 2D vectors [..., 2] (written out: a sum over a last dim of 2 is several times slower on CPU)."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]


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


def axis_direction(state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos phi [...], sin phi [...]) from the unit pair (cos 2phi, sin 2phi), by the half-angle formulas.

    phi in (-pi/2, pi/2] as in stalk_angle, so cos phi >= 0 and sin phi has the sign of
    sin 2phi; square roots instead of atan2, cos and sin (several times cheaper on CPU).
    """
    cos2 = state[..., 3]
    cos = (1 + cos2).mul_(0.5).clamp_min_(0.0).sqrt_()
    sin = (1 - cos2).mul_(0.5).clamp_min_(0.0).sqrt_()
    return cos, torch.copysign(sin, state[..., 4], out=sin)


def capsule_axis(state: torch.Tensor, half_angle: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis endpoints ([..., 2], [..., 2]) of capsules s = (c_x, c_y, d, cos 2phi, sin 2phi, r).

    d is the distance between the two semicircle centres; a negative d (a perturbed
    particle) is treated as 0, a circle. The direction comes from phi = stalk_angle (exact
    for any pair, the env's contact geometry) or, with half_angle, from axis_direction
    (faster; needs a unit pair, as the particle filter's states are).
    """
    if half_angle:
        direction = torch.stack(axis_direction(state), dim=-1)
    else:
        phi = stalk_angle(state)
        direction = torch.stack((torch.cos(phi), torch.sin(phi)), dim=-1)
    offset = direction * (0.5 * state[..., 2].clamp_min(0.0))[..., None]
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
    a = dot2(d1, d1)
    e = dot2(d2, d2)
    f = dot2(d2, r)
    c = dot2(d1, r)
    b = dot2(d1, d2)
    a_safe, e_safe = a.clamp_min(_EPS), e.clamp_min(_EPS)
    denom = a * e - b * b
    s = torch.where(denom > _EPS, ((b * f - c * e) / denom.clamp_min(_EPS)).clamp(0, 1), 0.0)
    t = (b * s + f) / e_safe
    s = torch.where(t < 0, (-c / a_safe).clamp(0, 1), torch.where(t > 1, ((b - c) / a_safe).clamp(0, 1), s))
    t = t.clamp(0, 1)
    p_is_point, q_is_point = a <= _EPS, e <= _EPS
    s = torch.where(p_is_point, 0.0, torch.where(q_is_point, (-c / a_safe).clamp(0, 1), s))
    t = torch.where(q_is_point, 0.0, torch.where(p_is_point, (f / e_safe).clamp(0, 1), t))
    cp = p0 + d1 * s[..., None]
    cq = q0 + d2 * t[..., None]
    gap = cp - cq
    return dot2(gap, gap).sqrt(), cp, cq


def capsule_gripper_distance(state: torch.Tensor, segments: torch.Tensor) -> torch.Tensor:
    """Distance [..., 3] from each capsule axis to each gripper segment.

    state [..., 6] and segments [..., 3, 2, 2] broadcast: pass state [B, N, 6] with
    segments [B, 1, 3, 2, 2] to get every particle against its env's gripper.
    Subtract r for the surface clearance.
    """
    a0, a1 = capsule_axis(state)
    dist, _, _ = closest_points_segments(a0[..., None, :], a1[..., None, :], segments[..., 0, :], segments[..., 1, :])
    return dist


def point_line_distance(point: torch.Tensor, origin: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """Distance [...] from point to the infinite line origin + t * direction (unit)."""
    rel = point - origin
    return (rel[..., 0] * direction[..., 1] - rel[..., 1] * direction[..., 0]).abs()


def stalk_params(state: torch.Tensor) -> torch.Tensor:
    """(c_x, c_y, d, phi, r) [..., 5] from the 6D encoding s = (c_x, c_y, d, cos 2phi, sin 2phi, r).

    The 5D form is where Gaussian noise is drawn (prior, particle spread); phi in (-pi/2, pi/2].
    """
    return torch.stack((state[..., 0], state[..., 1], state[..., 2], stalk_angle(state), state[..., 5]), dim=-1)


def stalk_state(params: torch.Tensor) -> torch.Tensor:
    """The 6D encoding [..., 6] of (c_x, c_y, d, phi, r) [..., 5]; d and r are clamped to >= 0."""
    phi = params[..., 3]
    return torch.stack(
        (
            params[..., 0],
            params[..., 1],
            params[..., 2].clamp_min(0.0),
            torch.cos(2 * phi),
            torch.sin(2 * phi),
            params[..., 4].clamp_min(0.0),
        ),
        dim=-1,
    )


def segment_normal(segment: torch.Tensor) -> torch.Tensor:
    """The unit normal [..., 2] of segments [..., 2, 2], the segment's direction turned by +90 degrees."""
    u = segment[..., 1, :] - segment[..., 0, :]
    return torch.stack((-u[..., 1], u[..., 0]), dim=-1) / u.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def capsule_touching_segment(state: torch.Tensor, segment: torch.Tensor) -> torch.Tensor:
    """Translate capsules [..., 6] along the contact normal until their surface just touches segment [..., 2, 2].

    Afterwards the axis-to-segment distance equals r (the contact manifold of that segment):
    a separated or shallowly penetrating capsule moves along the normal of its closest-point
    pair, which is exact for convex shapes. An axis that crosses the segment (distance 0, no
    normal) is first pushed out along the segment's normal, to the side of the capsule
    centre, until both axis ends clear the segment's line by r; the exact step then follows.
    Orientation, length and radius are kept.
    """
    q0, q1 = segment[..., 0, :], segment[..., 1, :]
    r = state[..., 5]
    seg_normal = segment_normal(segment)
    side = torch.where(dot2(state[..., :2] - q0, seg_normal) < 0, -1.0, 1.0).to(state.dtype)
    seg_normal = seg_normal * side[..., None]

    a0, a1 = capsule_axis(state, half_angle=True)
    dist, _, _ = closest_points_segments(a0, a1, q0, q1)
    depth = torch.minimum(dot2(a0 - q0, seg_normal), dot2(a1 - q0, seg_normal))
    crossing = dist <= 1e-6
    push = torch.where(crossing, r - depth, 0.0)[..., None] * seg_normal
    centre = state[..., :2] + push

    a0, a1 = a0 + push, a1 + push
    dist, cp, cq = closest_points_segments(a0, a1, q0, q1)
    normal = (cp - cq) / dist.clamp_min(_EPS)[..., None]
    step = torch.where(dist > _EPS, r - dist, 0.0)[..., None] * normal
    return torch.cat((centre + step, state[..., 2:]), dim=-1)


def capsule_gripper_sq_distance_local(
    state: torch.Tensor, gripper: torch.Tensor, geometry: GripperGeometry
) -> torch.Tensor:
    """capsule_gripper_distance(state, gripper_segments(pose))^2 [3, ...]: capsule_gripper_sq_distances stacked."""
    return torch.stack(capsule_gripper_sq_distances(state, gripper, geometry))


def capsule_gripper_sq_distances(
    state: torch.Tensor, gripper: torch.Tensor, geometry: GripperGeometry
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Squared capsule-axis distances ([...], [...], [...]) to the (left, palm, right) segments, fast, for the
    particle filter's hot path.

    Squared, and one tensor per segment: the caller takes one sqrt of the minimum instead
    of three. The state's coordinates are read one by one: a state laid out coordinate-first
    in memory (the particle filter's) makes each read contiguous.

    gripper [..., 4] = (g_x, g_y, cos theta, sin theta) broadcasts against state [..., 6],
    whose (cos 2phi, sin 2phi) pair must be a unit vector (as every encoded state is).
    In the gripper frame the three segments are axis-aligned and share four corners, so a
    segment's distance is the minimum of the axis-end-to-segment and corner-to-axis
    distances, or 0 where the axis properly crosses it (the axis line separates the
    segment's two corners and the segment's line separates the axis ends). Only
    arithmetic, min/max and sqrt: boolean masks and transcendental functions cost several
    times more per element on CPU.
    Temporaries are overwritten in place and dropped as soon as they are used up: a fresh
    (cold) buffer for each of ~100 intermediates of [B, N] cost more than their arithmetic
    (1.4x on B x N = 64 x 1000, the same numbers bit for bit).
    """
    w, length = geometry.palm_width / 2, geometry.finger_length
    ct, st = gripper[..., 2], gripper[..., 3]
    cphi, sphi = axis_direction(state)
    dx, dy = state[..., 0] - gripper[..., 0], state[..., 1] - gripper[..., 1]
    # capsule centre in the gripper frame, then the unit axis direction (the second of each pair in place)
    cx, cy = (ct * dx).add_(st * dy), dy.mul_(ct).sub_(dx.mul_(st))
    ux, uy = (ct * cphi).add_(st * sphi), sphi.mul_(ct).sub_(cphi.mul_(st))
    half = state[..., 2].clamp_min(0.0).mul_(0.5)
    hx, hy = half * ux, half * uy
    a0x, a0y, a1x, a1y = cx - hx, cy - hy, hx.add_(cx), hy.add_(cy)

    # corner q: coordinate along the axis from a0, t = q.u - a0.u, and across it, e = q.n - c.n
    a0u = (cx * ux).add_(cy * uy).sub_(half)
    cn = cy.mul_(ux).sub_(cx.mul_(uy))
    del cx, cy
    length_2 = half.mul_(2)  # the axis length
    wu, wn = w * uy, w * ux
    lu, ln = ux.mul_(length), uy.mul_(-length)
    del ux, uy
    e_pl, e_pr, e_fl, e_fr = wn - cn, (-wn).sub_(cn), (ln + wn).sub_(cn), ln.sub_(wn).sub_(cn)
    del wn, ln, cn

    def corner_sq(along, across):  # (along is a temporary, overwritten)
        t = along.sub_(a0u)
        clamped = t.clamp_min(0.0)
        return t.sub_(torch.minimum(clamped, length_2, out=clamped)).square_().add_(across.square())

    def ends_sq(segment, px, py):  # squared distance of an axis end to the segment (0 left, 1 palm, 2 right)
        if segment == 1:
            return (py.abs().sub_(w).clamp_min_(0.0).square_()).add_(px.square())
        clamped = px.clamp(0.0, length)
        return (py - w if segment == 0 else py + w).square_().add_(torch.sub(px, clamped, out=clamped).square_())

    def apart(p, q):  # 1 - (1 where the segment's corners and the axis ends both lie strictly on opposite sides)
        return torch.maximum(p, q, out=p).neg_().sign_().relu_().neg_().add_(1)

    def segment_sq(segment, corners, crossing):
        out = ends_sq(segment, a0x, a0y)
        out = torch.minimum(out, ends_sq(segment, a1x, a1y), out=out)
        return torch.minimum(out, corners, out=out).mul_(apart(*crossing))

    c_pl, c_pr = corner_sq(wu.clone(), e_pl), corner_sq(-wu, e_pr)
    c_fl, c_fr = corner_sq(lu + wu, e_fl), corner_sq(lu.sub_(wu), e_fr)
    left = segment_sq(0, torch.minimum(c_fl, c_pl, out=c_fl), (e_pl * e_fl, (a0y - w).mul_(a1y - w)))
    right = segment_sq(2, torch.minimum(c_fr, c_pr, out=c_fr), (e_pr * e_fr, (a0y + w).mul_(a1y + w)))
    palm = segment_sq(1, torch.minimum(c_pl, c_pr, out=c_pl), (e_pl.mul_(e_pr), a0x * a1x))
    return left, palm, right
