"""Latched door opening (paper Sec. IV-B): a batched TorchRL env with a hidden two-stage lock.

Front view of the door, units cm and degrees, positive angles counter-clockwise (CCW),
negative clockwise (CW). Per episode two hidden thresholds are drawn, theta_L for the latch
and theta_H for the handle, each with magnitude uniform in [60, 90] and a random sign.

Mechanism (one step applies, in order, grip, translation, rotation, pull):

- grip: a command > 0 closes the gripper. Closing (open -> closed) grasps the latch or the
  handle when the end effector is within `grasp_radius` of it (the end effector then snaps
  onto the part); each such event counts in n_grasp. A gripper closed on nothing stays
  empty until it is opened again. Opening releases the part.
- translation: (dx, dy) moves the end effector only while it holds nothing.
- rotation: dpsi rotates the held part. The latch always turns (within +-part_limit) and
  HOLDS its angle when released. The handle turns only while the latch is unlocked and
  SPRINGS BACK to 0 when released. Rotating the held handle by |dpsi| >= rotation_attempt
  is a handle attempt: it succeeds (o_H = 1, the handle moves) iff the latch is unlocked
  and the grasp does not slip (probability epsilon); otherwise the handle does not move
  and o_H = 0. A smaller dpsi is below static friction: no attempt, no motion.
- pull: a command > 0.5 while holding the handle is a pull attempt: it succeeds
  (o_D = 1, the door opens by door_pull_step) iff latch and handle are both unlocked and
  the grasp does not slip (probability epsilon).

A part is unlocked iff its angle has the threshold's sign and at least its magnitude
(`past_threshold`). The handle only moves while the latch is unlocked, so o_H reveals the
latch state at the latch angle and o_D the handle state at the handle angle (eq. 3-4,
false negatives only). The door opening past door_open ends the episode (terminated,
reward 1); `max_steps` steps truncate it.

Keys (all [B, ...]):
  action            float [5] = (dx cm, dy cm, dpsi deg, grip, pull), Bounded, clamped
  proprio           float [4] = (x cm, y cm, wrist deg, gripper closed 0/1); the wrist
                    angle is the held part's angle (sensed through the grasp), 0 when free
  grasp             int64 [1] in {0: nothing, 1: latch, 2: handle}
  attempt_H, o_H    bool [1]: a handle attempt happened this step / it succeeded
  attempt_D, o_D    bool [1]: a pull attempt happened this step / it succeeded
  latch_angle       float [1] deg: the latch angle the robot has set (it holds)
  handle_angle      float [1] deg: the handle angle the robot holds (0 when released)
  ("truth", "thresholds")  float [2] = (theta_L, theta_H), signed degrees
  ("metrics", ...)  each [1], running values, final at done: success (bool), steps
                    (int64, T_exec), dtheta_L and dtheta_H (float, the unlock error: degrees
                    the farthest turn of the episode in the threshold's direction fell short
                    of it, 0 once passed, even after a released handle sprang back), n_grasp
                    (int64)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from beacon_rl.seeding import Seeds, counter_uniform, env_keys, fold_in

NONE, LATCH, HANDLE = 0, 1, 2


@dataclass(frozen=True)
class LatchedDoorConfig:
    """Geometry, rates and noise of the latched door; every length in cm, angle in degrees."""

    threshold_min: float = 60.0
    threshold_max: float = 90.0
    epsilon: float = 0.1
    max_steps: int = 500
    door_open: float = 20.0
    door_pull_step: float = 10.0
    latch_pos: tuple[float, float] = (8.0, 8.0)
    handle_pos: tuple[float, float] = (8.0, -6.0)
    grasp_radius: float = 2.0
    max_move: float = 2.0
    max_rotation: float = 7.5
    rotation_attempt: float = 1.0
    part_limit: float = 100.0
    workspace: float = 20.0
    start_box: tuple[float, float, float, float] = (-16.0, -8.0, -6.0, 6.0)

    def __post_init__(self):
        if not 0.0 <= self.epsilon < 1.0:
            raise ValueError(f"epsilon (slip probability) must be in [0, 1), got {self.epsilon}")
        if not 0.0 < self.threshold_min < self.threshold_max < self.part_limit:
            raise ValueError(
                "thresholds need 0 < threshold_min < threshold_max < part_limit, got "
                f"{self.threshold_min}, {self.threshold_max}, {self.part_limit}"
            )
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.door_pull_step <= 0 or self.door_open <= 0:
            raise ValueError(f"door_open and door_pull_step must be > 0, got {self.door_open}, {self.door_pull_step}")


def past_threshold(angle: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
    """U(angle, threshold): angle has the threshold's sign and reaches its magnitude (broadcasts)."""
    return angle * torch.sign(threshold) >= threshold.abs()


def unlock_error(angle_min: torch.Tensor, angle_max: torch.Tensor, threshold: torch.Tensor) -> torch.Tensor:
    """max(0, |threshold| - the farthest turn in its direction), from the extreme angles reached so far."""
    farthest = torch.where(threshold >= 0, angle_max, -angle_min)
    return (threshold.abs() - farthest).clamp_min(0.0)


class LatchedDoorEnv(EnvBase):
    """Batched latched door: B independent doors, state in torch tensors, seeded generator."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    batch_locked = True

    def __init__(self, config: LatchedDoorConfig | None = None, *, num_envs: int = 1, seed: Seeds = None, device=None):
        """B = `num_envs` doors; `seed`: one per env or an int, as seeding.env_seeds (None: drawn from torch's
        global RNG). Door b's episodes depend on its own seed only: its scene (at position 0) and its slips
        (at position t + 1 of step t) come from a counter-based stream keyed by (seed_b, episode number)."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config = config or LatchedDoorConfig()
        self._make_specs()
        self._init_state()
        self._set_seed(seed)
        self._latch_xy = torch.tensor(self.config.latch_pos, device=self.device)
        self._handle_xy = torch.tensor(self.config.handle_pos, device=self.device)

    # ---------------------------------------------------------------- specs and state
    def _make_specs(self) -> None:
        c, B, dev = self.config, self.batch_size, self.device
        one = (*B, 1)
        flag = lambda: Binary(n=1, shape=one, dtype=torch.bool, device=dev)  # noqa: E731
        limit = c.part_limit
        self.action_spec = Bounded(
            low=torch.tensor([-c.max_move, -c.max_move, -c.max_rotation, -1.0, 0.0], device=dev).expand(*B, 5),
            high=torch.tensor([c.max_move, c.max_move, c.max_rotation, 1.0, 1.0], device=dev).expand(*B, 5),
            shape=(*B, 5),
            device=dev,
        )
        w = c.workspace
        self.observation_spec = Composite(
            proprio=Bounded(
                low=torch.tensor([-w, -w, -limit, 0.0], device=dev).expand(*B, 4),
                high=torch.tensor([w, w, limit, 1.0], device=dev).expand(*B, 4),
                shape=(*B, 4),
                device=dev,
            ),
            grasp=Categorical(3, shape=one, dtype=torch.int64, device=dev),
            attempt_H=flag(),
            o_H=flag(),
            attempt_D=flag(),
            o_D=flag(),
            latch_angle=Bounded(-limit, limit, shape=one, device=dev),
            handle_angle=Bounded(-limit, limit, shape=one, device=dev),
            truth=Composite(thresholds=Bounded(-c.threshold_max, c.threshold_max, shape=(*B, 2), device=dev), shape=B),
            metrics=Composite(
                success=flag(),
                steps=Bounded(0, c.max_steps, shape=one, dtype=torch.int64, device=dev),
                dtheta_L=Unbounded(shape=one, device=dev),
                dtheta_H=Unbounded(shape=one, device=dev),
                n_grasp=Unbounded(shape=one, dtype=torch.int64, device=dev),
                shape=B,
            ),
            shape=B,
        )
        self.reward_spec = Unbounded(shape=one, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=one, dtype=torch.bool, device=dev),
            shape=B,
        )

    def _init_state(self) -> None:
        B, dev = self.batch_size[0], self.device
        zeros = lambda *s, dtype=torch.float32: torch.zeros(B, *s, dtype=dtype, device=dev)  # noqa: E731
        self.ee = zeros(2)
        self.gripper_closed = zeros(dtype=torch.bool)
        self.held = zeros(dtype=torch.int64)
        self.latch_angle = zeros()
        self.handle_angle = zeros()
        self.door_angle = zeros()
        self.angle_min, self.angle_max = zeros(2), zeros(2)  # extreme (latch, handle) angles of the episode
        self.thresholds = zeros(2)
        self.steps = zeros(dtype=torch.int64)
        self.n_grasp = zeros(dtype=torch.int64)
        self._flags = zeros(4, dtype=torch.bool)  # attempt_H, o_H, attempt_D, o_D of the last step

    def _set_seed(self, seed: Seeds) -> None:
        B = self.batch_size[0]
        self._keys = env_keys(seed, B, self.device)
        self._episodes = torch.zeros(B, dtype=torch.int64, device=self.device)
        self._episode_key = torch.zeros_like(self._keys)  # set at each reset

    # ---------------------------------------------------------------- reset / step
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        c, B = self.config, self.batch_size[0]
        mask = torch.ones(B, dtype=torch.bool, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B)
        self._episode_key = torch.where(mask, fold_in(self._keys, self._episodes), self._episode_key)
        self._episodes = self._episodes + mask.long()
        u = counter_uniform(self._episode_key, 0, 6, self.ee.dtype)
        magnitude = c.threshold_min + (c.threshold_max - c.threshold_min) * u[:, :2]
        sign = torch.where(u[:, 2:4] < 0.5, -1.0, 1.0)
        x0, x1, y0, y1 = c.start_box
        start = torch.stack((x0 + (x1 - x0) * u[:, 4], y0 + (y1 - y0) * u[:, 5]), dim=-1)
        m1 = mask[:, None]
        self.thresholds = torch.where(m1, magnitude * sign, self.thresholds)
        self.ee = torch.where(m1, start, self.ee)
        self.gripper_closed = self.gripper_closed & ~mask
        self.held = torch.where(mask, NONE, self.held)
        self.latch_angle = torch.where(mask, 0.0, self.latch_angle)
        self.handle_angle = torch.where(mask, 0.0, self.handle_angle)
        self.door_angle = torch.where(mask, 0.0, self.door_angle)
        self.angle_min = torch.where(m1, 0.0, self.angle_min)
        self.angle_max = torch.where(m1, 0.0, self.angle_max)
        self.steps = torch.where(mask, 0, self.steps)
        self.n_grasp = torch.where(mask, 0, self.n_grasp)
        self._flags = self._flags & ~m1
        done = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        out = self._observation()
        out.update({"done": done, "terminated": done.clone(), "truncated": done.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.config
        action = self._checked_action(tensordict.get("action"))
        dxy, dpsi, grip_cmd, pull_cmd = action[:, :2], action[:, 2], action[:, 3] > 0, action[:, 4] > 0.5

        # grip: close -> grasp a part in reach, open -> release (the handle springs back)
        closing = grip_cmd & ~self.gripper_closed
        d_latch = (self.ee - self._latch_xy).norm(dim=-1)
        d_handle = (self.ee - self._handle_xy).norm(dim=-1)
        reach = torch.where(
            d_latch <= d_handle,
            torch.where(d_latch <= c.grasp_radius, LATCH, NONE),
            torch.where(d_handle <= c.grasp_radius, HANDLE, NONE),
        )
        grasped = closing & (reach != NONE)
        self.held = torch.where(grasped, reach, torch.where(grip_cmd, self.held, NONE))
        self.gripper_closed = grip_cmd
        self.n_grasp = self.n_grasp + grasped.long()
        self.ee = torch.where((grasped & (reach == LATCH))[:, None], self._latch_xy, self.ee)
        self.ee = torch.where((grasped & (reach == HANDLE))[:, None], self._handle_xy, self.ee)
        holds_latch, holds_handle = self.held == LATCH, self.held == HANDLE
        self.handle_angle = torch.where(holds_handle, self.handle_angle, 0.0)

        # translation: only a free end effector moves
        free = (self.held == NONE)[:, None]
        self.ee = torch.where(free, (self.ee + dxy).clamp(-c.workspace, c.workspace), self.ee)

        # rotation: the latch always turns; the handle only while the latch is unlocked, unless it slips
        self.latch_angle = torch.where(
            holds_latch, (self.latch_angle + dpsi).clamp(-c.part_limit, c.part_limit), self.latch_angle
        )
        latch_unlocked = past_threshold(self.latch_angle, self.thresholds[:, 0])
        attempt_h = holds_handle & (dpsi.abs() >= c.rotation_attempt)
        slip = counter_uniform(self._episode_key, self.steps + 1, 2, self.ee.dtype)  # this step's two draws
        o_h = attempt_h & latch_unlocked & (slip[:, 0] >= c.epsilon)
        self.handle_angle = torch.where(
            o_h, (self.handle_angle + dpsi).clamp(-c.part_limit, c.part_limit), self.handle_angle
        )

        # pull: opens the door only with both parts unlocked, unless it slips
        handle_unlocked = past_threshold(self.handle_angle, self.thresholds[:, 1])
        attempt_d = holds_handle & pull_cmd
        o_d = attempt_d & latch_unlocked & handle_unlocked & (slip[:, 1] >= c.epsilon)
        self.door_angle = self.door_angle + o_d.float() * c.door_pull_step
        self._flags = torch.stack((attempt_h, o_h, attempt_d, o_d), dim=-1)
        angles = torch.stack((self.latch_angle, self.handle_angle), dim=-1)
        self.angle_min, self.angle_max = self.angle_min.minimum(angles), self.angle_max.maximum(angles)

        self.steps = self.steps + 1
        terminated = (self.door_angle >= c.door_open)[:, None]
        truncated = (self.steps >= c.max_steps)[:, None] & ~terminated
        out = self._observation()
        out.update(
            {
                "reward": terminated.float(),
                "done": terminated | truncated,
                "terminated": terminated,
                "truncated": truncated,
            }
        )
        return out

    def _checked_action(self, action: torch.Tensor) -> torch.Tensor:
        """The action clamped to its bounds; a wrong shape or a non-finite entry is an error."""
        expected = (*self.batch_size, 5)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"LatchedDoorEnv action must have shape {expected} = (dx, dy, dpsi, grip, pull), "
                f"got {tuple(action.shape)}"
            )
        if not torch.isfinite(action).all():
            raise ValueError("LatchedDoorEnv action contains NaN or inf")
        return action.clamp(self.action_spec.space.low, self.action_spec.space.high)

    def _observation(self) -> TensorDict:
        c = self.config
        wrist = torch.where(
            self.held == LATCH, self.latch_angle, torch.where(self.held == HANDLE, self.handle_angle, 0.0)
        )
        proprio = torch.cat((self.ee, wrist[:, None], self.gripper_closed[:, None].float()), dim=-1)
        flags = self._flags[:, :, None].clone()
        success = (self.door_angle >= c.door_open)[:, None]
        unlock_error_ = unlock_error(self.angle_min, self.angle_max, self.thresholds)
        return TensorDict(
            {
                "proprio": proprio,
                "grasp": self.held[:, None].clone(),
                "attempt_H": flags[:, 0],
                "o_H": flags[:, 1],
                "attempt_D": flags[:, 2],
                "o_D": flags[:, 3],
                "latch_angle": self.latch_angle[:, None].clone(),
                "handle_angle": self.handle_angle[:, None].clone(),
                "truth": {"thresholds": self.thresholds.clone()},
                "metrics": {
                    "success": success,
                    "steps": self.steps[:, None].clone(),
                    "dtheta_L": unlock_error_[:, :1],
                    "dtheta_H": unlock_error_[:, 1:],
                    "n_grasp": self.n_grasp[:, None].clone(),
                },
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # ---------------------------------------------------------------- rendering
    def render(self, index: int = 0, size: int = 256) -> np.ndarray:
        """RGB uint8 [size, size, 3] front view of door `index`: door, latch, handle, gripper."""
        from beacon_rl.envs.door_render import render_door

        return render_door(
            config=self.config,
            ee=self.ee[index].tolist(),
            gripper_closed=bool(self.gripper_closed[index]),
            held=int(self.held[index]),
            latch_angle=float(self.latch_angle[index]),
            handle_angle=float(self.handle_angle[index]),
            door_angle=float(self.door_angle[index]),
            latch_unlocked=bool(past_threshold(self.latch_angle[index], self.thresholds[index, 0])),
            size=size,
        )
