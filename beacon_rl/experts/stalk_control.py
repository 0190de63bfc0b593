"""Controller pieces shared by the stalk demonstrators: frames, pose tracking and the final insertion.

An insertion is aligned when the approach direction u is a side normal of the stalk (the
gripper's local +y then runs along the stalk axis) and the insertion line passes through the
midpoint. Every function works on [B] batches of torch tensors; units cm and radians.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from beacon_rl.envs.geometry import rotate
from beacon_rl.envs.stalk_align import StalkAlignConfig

INIT_KEY = "is_init"
# The final approach stops with the palm this far in front of the estimated surface (cm): well inside the
# sensor reach, and contact stops the gripper anyway if the surface is nearer.
INSERT_GAP = 0.3
# Standoff of the pre-approach pose beyond the finger tips (cm): rotating there cannot sweep a finger into the stalk.
PRE_APPROACH_CLEARANCE = 1.5
# Heading and lateral tolerances under which a pose counts as on the insertion line (rad, cm).
ALIGNED_ANGLE = 0.03
ALIGNED_LATERAL = 0.3


def gripper_pose(gripper: torch.Tensor) -> torch.Tensor:
    """(x, y, theta) [B, 3] from the observation "gripper" [B, 4] = (x, y, cos theta, sin theta)."""
    return torch.stack((gripper[..., 0], gripper[..., 1], torch.atan2(gripper[..., 3], gripper[..., 2])), dim=-1)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """angle mapped to (-pi, pi]."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def contact_label(td: TensorDictBase) -> torch.Tensor:
    """[B] int64 contact label; the stacks cast "contact" to float for the policy input."""
    return td.get("contact").reshape(-1).round().long()


def episode_starts(td: TensorDictBase) -> torch.Tensor:
    """[B] bool: rows whose episode starts at this step (torchrl's InitTracker writes "is_init")."""
    if INIT_KEY not in td.keys():
        raise ValueError(
            "stalk expert needs the 'is_init' key to reset its per-env state: add torchrl's InitTracker() to the env"
        )
    return td.get(INIT_KEY).reshape(-1).bool()


def facing_frame(centre: torch.Tensor, phi: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(u, axis) [B, 2]: the side normal of a stalk (centre [B, 2], angle phi [B]) that points from the gripper
    towards the stalk, and the axis direction that is the aligned gripper's local +y (u rotated by +90 deg)."""
    normal = torch.stack((-torch.sin(phi), torch.cos(phi)), dim=-1)
    towards = ((centre - pose[:, :2]) * normal).sum(-1, keepdim=True)
    u = torch.where(towards >= 0, normal, -normal)
    return u, torch.stack((-u[:, 1], u[:, 0]), dim=-1)


def pose_on_line(centre: torch.Tensor, u: torch.Tensor, axis: torch.Tensor, lateral, depth) -> torch.Tensor:
    """Pose [B, 3] facing u whose palm centre sits `lateral` along the axis from the midpoint and `depth` before it."""
    lateral = torch.as_tensor(lateral, dtype=centre.dtype, device=centre.device)
    depth = torch.as_tensor(depth, dtype=centre.dtype, device=centre.device)
    xy = centre + lateral[..., None] * axis - depth[..., None] * u
    theta = torch.atan2(u[:, 1], u[:, 0])
    return torch.cat((xy, theta[:, None]), dim=-1)


def move_towards(pose: torch.Tensor, target: torch.Tensor, config: StalkAlignConfig) -> torch.Tensor:
    """Local motion (dx, dy, dtheta) [B, 3] towards the target pose [B, 3], within one step's limits.

    The translation keeps its direction (scaled to max_translation), the rotation is clipped.
    """
    delta = target[:, :2] - pose[:, :2]
    local = rotate(delta, torch.cos(pose[:, 2]), -torch.sin(pose[:, 2]))
    scale = (config.max_translation / local.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
    turn = wrap_angle(target[:, 2] - pose[:, 2]).clamp(-config.max_rotation, config.max_rotation)
    return torch.cat((local * scale, turn[:, None]), dim=-1)


def insertion_action(
    pose: torch.Tensor,
    contact: torch.Tensor,
    centre: torch.Tensor,
    phi: torch.Tensor,
    radius: torch.Tensor,
    config: StalkAlignConfig,
) -> torch.Tensor:
    """Action [B, 4] of the straight insertion on a stalk estimate: no exploration, acts as if the estimate were true.

    Off the insertion line the gripper goes to the pre-approach pose (finger tips
    PRE_APPROACH_CLEARANCE before the surface, facing the normal through the midpoint); on it,
    it advances to INSERT_GAP before the surface and deploys there or at the first contact.
    A contact met while still turning makes it back off along its heading instead.
    """
    u, axis = facing_frame(centre, phi, pose)
    rel = pose[:, :2] - centre
    lateral, depth = (rel * axis).sum(-1), -(rel * u).sum(-1)
    heading = wrap_angle(torch.atan2(u[:, 1], u[:, 0]) - pose[:, 2]).abs()
    on_line = (heading < ALIGNED_ANGLE) & (lateral.abs() < ALIGNED_LATERAL)
    pre = pose_on_line(centre, u, axis, 0.0, radius + config.gripper.finger_length + PRE_APPROACH_CLEARANCE)
    final = pose_on_line(centre, u, axis, 0.0, radius + INSERT_GAP)
    in_front = depth > radius + INSERT_GAP - 1e-3  # not yet past the final pose (e.g. after a retreat)
    motion = torch.where(
        (on_line & in_front)[:, None], move_towards(pose, final, config), move_towards(pose, pre, config)
    )
    touching = contact >= 0
    back_off = torch.zeros_like(motion)
    back_off[:, 0] = -config.max_translation
    back_off[:, 2] = motion[:, 2]
    motion = torch.where((touching & ~(heading < ALIGNED_ANGLE))[:, None], back_off, motion)
    arrived = on_line & (depth - radius <= INSERT_GAP + 0.05)
    deploy = (touching & (heading < ALIGNED_ANGLE)) | arrived
    motion = torch.where(deploy[:, None], torch.zeros_like(motion), motion)
    return torch.cat((motion, deploy[:, None].to(motion.dtype)), dim=-1)
