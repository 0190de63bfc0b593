"""Gripper alignment on a hidden plant stalk (paper section 3), a batched TorchRL env.

A capsule-shaped stalk s = (c_x, c_y, d, cos 2phi, sin 2phi, r) is hidden; a U-shaped gripper
(geometry.GripperGeometry) moves kinematically in its own frame, feels which of its three
segments touches the stalk, and ends the episode by deploying the sensor. Units: cm, radians.

Every quantity lives in [B] torch tensors; the only per-env Python is the pymunk contact
check, run only for the envs the torch broad-phase finds within `broadphase_margin` of the
stalk (usually a handful, often none).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pymunk
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from beacon_rl.envs.geometry import (
    GripperGeometry,
    capsule_axis,
    capsule_gripper_distance,
    closest_points_segments,
    gripper_segments,
    point_line_distance,
    rotate,
    stalk_angle,
)
from beacon_rl.seeding import Seeds, counter_normal, counter_uniform, env_keys, fold_in

NO_CONTACT = -1


def _check_range(name: str, value, lo_min: float | None = None) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if lo > hi:
        raise ValueError(f"StalkAlignConfig.{name}: low {lo} is above high {hi}")
    if lo_min is not None and lo < lo_min:
        raise ValueError(f"StalkAlignConfig.{name}: low {lo} must be >= {lo_min}")
    return lo, hi


@dataclass(frozen=True)
class StalkAlignConfig:
    """Prior, noise, motion and success thresholds of the stalk alignment task.

    Prior (uniform, per episode): centre in `centre_range`^2, axis length d in
    `length_range`, radius r in `radius_range`, angle phi in `angle_range_deg`.
    Initial estimate: truth + N(0, (k * prior_std)^2) on (c_x, c_y, d, phi, r), with k a
    float or a (lo, hi) range drawn uniformly per episode; d and r of the estimate are
    clamped to `min_estimate_length` / `min_estimate_radius`.
    Success: deployed, the sensor ray (palm centre along +x, `gripper.sensor_reach` long)
    enters the capsule, dist < `success_dist_cm` and align < `success_align_deg`.
    """

    centre_range: tuple[float, float] = (-5.0, 5.0)
    length_range: tuple[float, float] = (1.0, 3.0)
    radius_range: tuple[float, float] = (1.0, 2.0)
    angle_range_deg: tuple[float, float] = (-90.0, 90.0)
    prior_std: tuple[float, float, float, float, float] = (2.5, 2.5, 0.5, math.radians(25.0), 0.25)
    k: float | tuple[float, float] = 1.0
    min_estimate_length: float = 0.05
    min_estimate_radius: float = 0.1
    standoff: float = 10.0
    start_clearance: float = 0.5
    workspace_half_size: float = 25.0
    max_steps: int = 400
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    max_translation: float = 1.0
    max_rotation: float = 0.1
    deploy_threshold: float = 0.5
    success_dist_cm: float = 1.5
    success_align_deg: float = 15.0
    contact_tolerance: float = 1e-3
    broadphase_margin: float = 0.05
    motion_samples: int = 8
    bisection_steps: int = 16

    def __post_init__(self):
        _check_range("centre_range", self.centre_range)
        _check_range("length_range", self.length_range, 0.0)
        _check_range("radius_range", self.radius_range, 0.0)
        _check_range("angle_range_deg", self.angle_range_deg)
        if len(self.prior_std) != 5 or min(self.prior_std) < 0:
            raise ValueError(f"StalkAlignConfig.prior_std must be 5 non-negative stds, got {self.prior_std}")
        _ = self.k_range  # validates k
        if self.max_steps < 1:
            raise ValueError(f"StalkAlignConfig.max_steps must be >= 1, got {self.max_steps}")
        if not 0 < self.contact_tolerance < self.broadphase_margin:
            raise ValueError(
                "StalkAlignConfig needs 0 < contact_tolerance < broadphase_margin, got "
                f"{self.contact_tolerance} and {self.broadphase_margin}"
            )
        if self.motion_samples < 1 or self.bisection_steps < 0:
            raise ValueError("StalkAlignConfig.motion_samples must be >= 1 and bisection_steps >= 0")

    @property
    def k_range(self) -> tuple[float, float]:
        """(lo, hi) of the per-episode noise scale k; both in [0, 1]."""
        k = self.k
        lo, hi = (float(k), float(k)) if isinstance(k, (int, float)) else tuple(float(v) for v in k)
        if not (0.0 <= lo <= 1.0 and 0.0 <= hi <= 1.0):
            raise ValueError(f"StalkAlignConfig.k must lie in [0, 1], got {k}")
        if lo > hi:
            raise ValueError(f"StalkAlignConfig.k range (lo, hi) has lo > hi: {k}")
        return lo, hi


def encode_stalk(centre: torch.Tensor, length: torch.Tensor, phi: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """6D capsule state (c_x, c_y, d, cos 2phi, sin 2phi, r) [..., 6] from its parts."""
    return torch.cat(
        (centre, length[..., None], torch.cos(2 * phi)[..., None], torch.sin(2 * phi)[..., None], radius[..., None]),
        dim=-1,
    )


def stalk_clearance(state: torch.Tensor, pose: torch.Tensor, geometry: GripperGeometry) -> torch.Tensor:
    """Gap [..., 3] between the capsule surface and each gripper segment (< 0: penetration)."""
    return capsule_gripper_distance(state, gripper_segments(pose, geometry)) - state[..., 5:6]


class PymunkContact:
    """Ground-truth contact label from pymunk: the stalk a Segment of radius r + tolerance.

    The gripper segments are thin (radius 0). The tolerance lets a gripper stopped exactly at
    the surface (by the env's bisection) register as touching. Among touching segments the
    deepest one (nearest to the stalk axis) is reported.
    """

    def __init__(self, tolerance: float):
        self.tolerance = tolerance
        self.space = pymunk.Space()
        self.stalk: pymunk.Segment | None = None
        self.probe_body = pymunk.Body(body_type=pymunk.Body.STATIC)  # outside the space: probes are queried only

    def label(self, axis: np.ndarray, radius: float, segments: np.ndarray) -> int:
        """Contact label in {-1, 0, 1, 2} for one stalk (axis endpoints [2, 2], radius) and gripper segments [3, 2, 2].

        Exact ties (the shared palm/finger corner) go to the lower index. Shapes are made
        afresh per query: pymunk's unsafe_set_* setters left stale collision data here.
        """
        if self.stalk is not None:
            self.space.remove(self.stalk)
        (ax, ay), (bx, by) = axis.tolist()
        self.stalk = pymunk.Segment(self.space.static_body, (ax, ay), (bx, by), float(radius) + self.tolerance)
        self.space.add(self.stalk)
        best, best_depth = NO_CONTACT, math.inf
        for k, (p, q) in enumerate(segments.tolist()):
            probe = pymunk.Segment(self.probe_body, tuple(p), tuple(q), 0.0)
            probe.cache_bb()
            for hit in self.space.shape_query(probe):
                depth = min(pt.distance for pt in hit.contact_point_set.points)
                if depth < best_depth:
                    best, best_depth = k, depth
        return best


class StalkAlignEnv(EnvBase):
    """Batched gripper alignment env; see the module docstring and StalkAlignConfig.

    Observation keys: "gripper" [4] = (g_x, g_y, cos theta, sin theta); "contact" [1] int64
    in {-1 none, 0 left finger, 1 palm, 2 right finger}; "contacts" [1] int64 contact onsets
    this episode; ("truth", "state") [6]; ("prior", "estimate") [6], ("prior", "std") [5]
    = k * prior_std in (c_x, c_y, d, phi, r) space, ("prior", "k") [1]; ("metrics", ...)
    dist_cm, align_deg [1] float and deployed, inserted, success [1] bool.
    Action [4] = (dx_local, dy_local, dtheta, e), clipped to the action spec; the motion is
    applied first (stopping at first contact), then e > deploy_threshold deploys the sensor
    from the new pose and terminates. Reward 1 on a successful deploy, else 0.
    """

    batch_locked = True

    def __init__(self, config: StalkAlignConfig | None = None, *, num_envs: int = 1, seed: Seeds = None, device=None):
        """B = `num_envs` stalks; `seed`: one per env or an int, as seeding.env_seeds (None: drawn from torch's
        global RNG). Env b's episodes depend on its own seed only: each reset draws its scene from a
        counter-based stream keyed by (seed_b, episode number of env b)."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        config = StalkAlignConfig() if config is None else config
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.config = config
        self._k_range = config.k_range
        self._contact_probe = PymunkContact(config.contact_tolerance)
        self._set_seed(seed)
        self._make_specs()
        B, dev = num_envs, self.device
        self._truth = torch.zeros(B, 6, device=dev)
        self._estimate = torch.zeros(B, 6, device=dev)
        self._std = torch.zeros(B, 5, device=dev)
        self._k = torch.zeros(B, 1, device=dev)
        self._pose = torch.zeros(B, 3, device=dev)
        self._contact = torch.full((B,), NO_CONTACT, dtype=torch.int64, device=dev)
        self._contacts = torch.zeros(B, dtype=torch.int64, device=dev)
        self._steps = torch.zeros(B, dtype=torch.int64, device=dev)

    # ----------------------------------------------------------------- specs
    def _make_specs(self):
        B, dev, c = self.batch_size, self.device, self.config
        flag = lambda: Binary(n=1, shape=(*B, 1), dtype=torch.bool, device=dev)  # noqa: E731
        scalar = lambda: Unbounded(shape=(*B, 1), device=dev)  # noqa: E731
        self.observation_spec = Composite(
            gripper=Unbounded(shape=(*B, 4), device=dev),
            contact=Bounded(low=-1, high=2, shape=(*B, 1), dtype=torch.int64, device=dev),
            contacts=Bounded(low=0, high=c.max_steps, shape=(*B, 1), dtype=torch.int64, device=dev),
            truth=Composite(state=Unbounded(shape=(*B, 6), device=dev), shape=B, device=dev),
            prior=Composite(
                estimate=Unbounded(shape=(*B, 6), device=dev),
                std=Unbounded(shape=(*B, 5), device=dev),
                k=Bounded(low=0.0, high=1.0, shape=(*B, 1), device=dev),
                shape=B,
                device=dev,
            ),
            metrics=Composite(
                dist_cm=scalar(),
                align_deg=scalar(),
                deployed=flag(),
                inserted=flag(),
                success=flag(),
                shape=B,
                device=dev,
            ),
            shape=B,
            device=dev,
        )
        self.action_spec = Bounded(
            low=torch.tensor([-c.max_translation, -c.max_translation, -c.max_rotation, 0.0], device=dev).expand(*B, 4),
            high=torch.tensor([c.max_translation, c.max_translation, c.max_rotation, 1.0], device=dev).expand(*B, 4),
            shape=(*B, 4),
            device=dev,
        )
        self.reward_spec = Unbounded(shape=(*B, 1), device=dev)
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=B, device=dev)

    def _set_seed(self, seed: Seeds) -> None:
        B = self.batch_size[0]
        self._keys = env_keys(seed, B, self.device)
        self._episodes = torch.zeros(B, dtype=torch.int64, device=self.device)

    # ----------------------------------------------------------------- reset

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B, c = self.batch_size[0], self.config
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(B, dtype=torch.bool, device=self.device) if mask is None else mask.reshape(B)
        # Each row's scene comes from its own stream at its episode number; only masked rows are kept.
        key = fold_in(self._keys, self._episodes)
        u = counter_uniform(key, 0, 6, self._truth.dtype)
        span = lambda lo_hi, col: lo_hi[0] + (lo_hi[1] - lo_hi[0]) * u[:, col]  # noqa: E731
        centre = torch.stack((span(c.centre_range, 0), span(c.centre_range, 1)), -1)
        length, radius = span(c.length_range, 2), span(c.radius_range, 3)
        phi = torch.deg2rad(span(c.angle_range_deg, 4))
        k = span(self._k_range, 5)[:, None]
        std = k * torch.tensor(c.prior_std, device=self.device)
        noise = std * counter_normal(key, 1, 5, self._truth.dtype)
        self._episodes = self._episodes + mask.long()
        estimate = encode_stalk(
            centre + noise[:, :2],
            (length + noise[:, 2]).clamp_min(c.min_estimate_length),
            phi + noise[:, 3],
            (radius + noise[:, 4]).clamp_min(c.min_estimate_radius),
        )
        truth = encode_stalk(centre, length, phi, radius)
        pose = self._start_pose(estimate, truth)
        m = mask[:, None]
        self._truth = torch.where(m, truth, self._truth)
        self._estimate = torch.where(m, estimate, self._estimate)
        self._std = torch.where(m, std, self._std)
        self._k = torch.where(m, k, self._k)
        self._pose = torch.where(m, pose, self._pose)
        self._steps = torch.where(mask, 0, self._steps)
        contact = self._contact_label(self._truth, self._pose)
        self._contacts = torch.where(mask, (contact != NO_CONTACT).long(), self._contacts)
        self._contact = torch.where(mask, contact, self._contact)
        deployed = torch.zeros(B, dtype=torch.bool, device=self.device)
        return self._observation(deployed)

    def _start_pose(self, estimate: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
        """Standoff from the estimated centre along the estimated normal with y <= 0, facing it.

        With phi in (-pi/2, pi/2] the normal (sin phi, -cos phi) has y <= 0. A noisy estimate
        can put that pose into the true stalk; then the gripper backs off along its heading to
        the first pose (0.25 cm grid, within the workspace) with `start_clearance`.
        """
        c = self.config
        phi = stalk_angle(estimate)
        normal = torch.stack((torch.sin(phi), -torch.cos(phi)), dim=-1)
        theta = torch.atan2(-normal[:, 1], -normal[:, 0])
        retreat = torch.arange(0.0, 15.0 + 1e-6, 0.25, device=self.device)  # [R]
        xy = estimate[:, None, :2] + normal[:, None, :] * (c.standoff + retreat[None, :, None])
        xy = xy.clamp(-c.workspace_half_size, c.workspace_half_size)
        poses = torch.cat((xy, theta[:, None, None].expand(-1, retreat.numel(), 1)), dim=-1)  # [B, R, 3]
        clear = stalk_clearance(truth[:, None], poses, c.gripper).amin(-1) >= c.start_clearance
        first = torch.where(clear.any(1), clear.int().argmax(1), retreat.numel() - 1)
        return poses[torch.arange(poses.shape[0], device=self.device), first]

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.config
        action = tensordict.get("action")
        if action.shape != (*self.batch_size, 4):
            raise ValueError(f"StalkAlignEnv action must have shape {[*self.batch_size, 4]}, got {list(action.shape)}")
        if not torch.isfinite(action).all():
            raise ValueError("StalkAlignEnv action contains NaN or inf")
        action = action.to(self._pose.dtype).clamp(self.action_spec.space.low, self.action_spec.space.high)
        self._pose = self._move(self._truth, self._pose, action[:, :3])
        contact = self._contact_label(self._truth, self._pose)
        self._contacts = self._contacts + ((contact != NO_CONTACT) & (self._contact == NO_CONTACT)).long()
        self._contact = contact
        self._steps = self._steps + 1
        deployed = action[:, 3] > c.deploy_threshold
        out = self._observation(deployed)
        success = out.get(("metrics", "success"))
        out.set("reward", success.to(self._pose.dtype))
        out.set("terminated", deployed[:, None])
        out.set("truncated", (self._steps >= c.max_steps)[:, None])
        out.set("done", out.get("terminated") | out.get("truncated"))
        return out

    def _move(self, truth: torch.Tensor, pose: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """Kinematic move in the gripper frame that stops at first contact with the stalk.

        The straight path (position and angle linear in the fraction f in [0, 1]) is checked
        at `motion_samples` fractions; where one penetrates, the interval before it is
        bisected, so the pose ends within ~2^-bisection_steps of the move from the surface,
        never inside. The target position is clamped to the workspace box first.
        """
        c = self.config
        cos, sin = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        target_xy = (pose[:, :2] + rotate(motion[:, :2], cos, sin)).clamp(-c.workspace_half_size, c.workspace_half_size)
        delta = torch.cat((target_xy - pose[:, :2], motion[:, 2:3]), dim=-1)

        def at(rows, f):  # poses [R, S, 3] of the given rows at fractions f [R, S]
            return pose[rows, None] + f[..., None] * delta[rows, None]

        def penetrates(rows, f):
            return stalk_clearance(truth[rows, None], at(rows, f), c.gripper).amin(-1) < 0

        B = pose.shape[0]
        every = torch.arange(B, device=self.device)
        fractions = torch.linspace(1.0 / c.motion_samples, 1.0, c.motion_samples, device=self.device).expand(B, -1)
        hit = penetrates(every, fractions)
        f = torch.ones(B, 1, device=self.device)
        rows = hit.any(1).nonzero().flatten()  # only blocked moves are bisected
        if rows.numel():
            first = hit[rows].int().argmax(1, keepdim=True)
            hi = fractions[rows].gather(1, first)
            lo = torch.where(first > 0, fractions[rows].gather(1, (first - 1).clamp_min(0)), 0.0)
            for _ in range(c.bisection_steps):
                mid = 0.5 * (lo + hi)
                inside = penetrates(rows, mid)
                hi, lo = torch.where(inside, mid, hi), torch.where(inside, lo, mid)
            f[rows] = lo
        return at(every, f)[:, 0]

    # ------------------------------------------------------- contact, metrics
    def _contact_label(self, truth: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """[B] int64 labels: torch broad-phase, then pymunk only for envs near the stalk."""
        segments = gripper_segments(pose, self.config.gripper)
        near = capsule_gripper_distance(truth, segments).sub(truth[:, 5:6]).amin(-1) <= self.config.broadphase_margin
        label = torch.full(near.shape, NO_CONTACT, dtype=torch.int64, device=self.device)
        idx = near.nonzero().flatten()
        if idx.numel():
            a0, a1 = capsule_axis(truth[idx].double())
            axes = torch.stack((a0, a1), dim=1).cpu().numpy()
            radii = truth[idx, 5].tolist()
            segs = segments[idx].double().cpu().numpy()
            found = [self._contact_probe.label(a, r, g) for a, r, g in zip(axes, radii, segs)]
            label[idx] = torch.tensor(found, dtype=torch.int64, device=self.device)
        return label

    def _observation(self, deployed: torch.Tensor) -> TensorDictBase:
        B = self.batch_size
        pose, truth = self._pose, self._truth
        metrics = alignment_metrics(truth, pose, deployed, self.config)
        return TensorDict(
            {
                "gripper": torch.stack((pose[:, 0], pose[:, 1], torch.cos(pose[:, 2]), torch.sin(pose[:, 2])), -1),
                "contact": self._contact[:, None].clone(),
                "contacts": self._contacts[:, None].clone(),
                "truth": {"state": truth.clone()},
                "prior": {"estimate": self._estimate.clone(), "std": self._std.clone(), "k": self._k.clone()},
                "metrics": {key: value[:, None] for key, value in metrics.items()},
            },
            batch_size=B,
            device=self.device,
        )

    def place(self, truth_state: torch.Tensor | None = None, pose: torch.Tensor | None = None) -> TensorDictBase:
        """Overwrite the hidden stalk [B, 6] and/or the gripper pose [B, 3] = (x, y, theta).

        For hand-built scenes (tests, figures, expert checks). The contact label is
        recomputed; the contact count and step counter are kept. Returns the observation.
        """
        if truth_state is not None:
            self._truth = (
                torch.as_tensor(truth_state, dtype=torch.float32, device=self.device).expand_as(self._truth).clone()
            )
        if pose is not None:
            self._pose = torch.as_tensor(pose, dtype=torch.float32, device=self.device).expand_as(self._pose).clone()
        self._contact = self._contact_label(self._truth, self._pose)
        return self._observation(torch.zeros(self.batch_size, dtype=torch.bool, device=self.device))

    # ------------------------------------------------------------- rendering
    def render(self, index: int = 0, tensordict: TensorDictBase | None = None, size: int = 400) -> np.ndarray:
        """RGB uint8 [size, size, 3] of env `index`; draws ("particles", ...) if the tensordict has them."""
        from beacon_rl.envs.stalk_render import render_stalk

        particles = weights = None
        if tensordict is not None and ("particles", "states") in tensordict.keys(True):
            particles = tensordict.get(("particles", "states"))[index]
            weights = tensordict.get(("particles", "weights"))[index]
        return render_stalk(
            pose=self._pose[index],
            truth_state=self._truth[index],
            contact=int(self._contact[index]),
            geometry=self.config.gripper,
            estimate=self._estimate[index],
            particles=particles,
            weights=weights,
            size=size,
        )


def alignment_metrics(
    truth: torch.Tensor, pose: torch.Tensor, deployed: torch.Tensor, config: StalkAlignConfig
) -> dict[str, torch.Tensor]:
    """Insertion metrics [...] of grippers at pose [..., 3] for stalks truth [..., 6].

    dist_cm: distance from the stalk midpoint to the insertion axis (palm centre along the
    approach direction u). align_deg: angle between u and the stalk's side normal,
    asin(|u . axis_dir|). inserted: deployed and the ray palm centre + [0, sensor_reach] u
    enters the capsule (within contact_tolerance). success: inserted and both errors
    under the config thresholds.
    """
    u = torch.stack((torch.cos(pose[..., 2]), torch.sin(pose[..., 2])), dim=-1)
    phi = stalk_angle(truth)
    axis_dir = torch.stack((torch.cos(phi), torch.sin(phi)), dim=-1)
    dist = point_line_distance(truth[..., :2], pose[..., :2], u)
    align = torch.rad2deg(torch.asin((u * axis_dir).sum(-1).abs().clamp(max=1.0)))
    a0, a1 = capsule_axis(truth)
    ray_end = pose[..., :2] + config.gripper.sensor_reach * u
    ray_gap, _, _ = closest_points_segments(pose[..., :2], ray_end, a0, a1)
    inserted = deployed & (ray_gap <= truth[..., 5] + config.contact_tolerance)
    success = inserted & (dist < config.success_dist_cm) & (align < config.success_align_deg)
    return {"dist_cm": dist, "align_deg": align, "deployed": deployed, "inserted": inserted, "success": success}
