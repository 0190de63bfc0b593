"""Float feature vectors of the door's interaction outcomes: Table 2's T and H inputs.

- `DoorTactile` (T): "tactile" [6] = (o_H, o_D, attempt_H, attempt_D, holds latch, holds
  handle), all 0/1, from the env's boolean outcome flags and grasp contact.
- `DoorAttemptHistory` (H): "attempt_history" [6 * window], the last `window` steps that
  had an attempt, most recent first, each (attempt_H, o_H, attempt_D, o_D, latch angle,
  handle angle) with the angles in degrees; zero rows until that many attempts happened.
  Only attempt steps enter the window: a per-step frame stack (CatFrames) would be
  flushed by the many steps spent moving, and the outcomes are what the history is for.
- `DoorEvents`: REPLAN_EVENT_KEY bool [1], True on a step whose outcome a plan made before it
  could not foresee: the grasp changed (a part grasped or released) or an attempt (handle
  turn, pull) was made; the chunk executor can re-plan on it (modules/action_chunks.py).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import Transform

from beacon_rl.envs.latched_door import HANDLE, LATCH
from beacon_rl.transforms.contact_events import REPLAN_EVENT_KEY

_FLAGS = ("attempt_H", "o_H", "attempt_D", "o_D")
EVENT_SIZE = 6


class DoorTactile(Transform):
    """Writes the 6D tactile vector (outcomes, attempts, grasp contact) as floats."""

    def __init__(self, out_key: str = "tactile"):
        super().__init__(in_keys=["o_H", "o_D", "attempt_H", "attempt_D", "grasp"], out_keys=[out_key])
        self.out_key = out_key

    def _features(self, tensordict: TensorDictBase) -> TensorDictBase:
        grasp = tensordict.get("grasp")
        parts = [tensordict.get(k) for k in ("o_H", "o_D", "attempt_H", "attempt_D")]
        parts += [grasp == LATCH, grasp == HANDLE]
        tensordict.set(self.out_key, torch.cat(parts, dim=-1).float())
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._features(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._features(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_key] = Bounded(
            0.0, 1.0, shape=(*observation_spec.shape, 6), device=observation_spec.device
        )
        return observation_spec


class DoorAttemptHistory(Transform):
    """A window of the last attempts and their outcomes, kept in the TensorDict (batched, no loop)."""

    def __init__(self, window: int = 4, out_key: str = "attempt_history"):
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an integer >= 1, got {window!r}")
        super().__init__(in_keys=[*_FLAGS, "latch_angle", "handle_angle"], out_keys=[out_key])
        self.window, self.out_key = window, out_key

    @property
    def size(self) -> int:
        return EVENT_SIZE * self.window

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        like = tensordict_reset.get("latch_angle")
        empty = torch.zeros(*like.shape[:-1], self.size, dtype=torch.float32, device=like.device)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        previous = tensordict.get(self.out_key, None) if tensordict is not None else None
        if reset is not None and previous is not None:
            empty = torch.where(reset, empty, previous)
        tensordict_reset.set(self.out_key, empty)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        history = tensordict.get(self.out_key)
        flags = [next_tensordict.get(k) for k in _FLAGS]
        event = torch.cat(
            [f.float() for f in flags] + [next_tensordict.get("latch_angle"), next_tensordict.get("handle_angle")],
            dim=-1,
        )
        attempted = flags[0] | flags[2]
        shifted = torch.cat((event, history[..., : self.size - EVENT_SIZE]), dim=-1)
        next_tensordict.set(self.out_key, torch.where(attempted, shifted, history))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_key] = Unbounded(
            shape=(*observation_spec.shape, self.size), device=observation_spec.device
        )
        return observation_spec


class DoorEvents(Transform):
    """Writes `out_key` (bool [1]): the grasp changed or an attempt happened on this step (False at reset)."""

    def __init__(self, out_key: str = REPLAN_EVENT_KEY):
        super().__init__(in_keys=["grasp", "attempt_H", "attempt_D"], out_keys=[out_key])
        self.out_key = out_key

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(self.out_key, torch.zeros_like(tensordict_reset.get("attempt_H")))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        grasp_changed = next_tensordict.get("grasp") != tensordict.get("grasp")
        event = grasp_changed | next_tensordict.get("attempt_H") | next_tensordict.get("attempt_D")
        return next_tensordict.set(self.out_key, event)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, 1)
        observation_spec[self.out_key] = Binary(n=1, shape=shape, dtype=torch.bool, device=observation_spec.device)
        return observation_spec
