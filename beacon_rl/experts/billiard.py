"""The billiard-like random search baseline of the paper's entropy figure: it never reads the belief.

Each env moves its gripper in a straight line at `speed` cm per step, without turning, and
never deploys, so an episode runs to the env's step cap. The heading starts towards the
initial estimate's centre, deflected by a uniform angle in [-deflect, deflect]; on every
step in contact (the env stops a move at first contact) it reverses and is deflected by
another such angle; when the gripper leaves the disc of `search_radius` cm around the
estimate's centre while heading outwards it turns back towards the centre, deflected.
This is the "reverse or deflect on contact" search the belief-reading policy is compared with.
The per-env heading is carried in the TensorDict under ("expert", "heading") (policy_state.py).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded

from beacon_rl.experts.policy_state import STATE, PolicyState

ESTIMATE = ("prior", "estimate")


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def _turn(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack((c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]), -1)


class BilliardSearch(PolicyState, TensorDictModuleBase):
    """Batched billiard search policy over a [B] stalk env; reads gripper, contact, the estimate, is_init and
    its state, the world-frame unit heading [2] of each env."""

    state_spec = {"heading": Unbounded(shape=(2,))}
    in_keys = ["gripper", "contact", ESTIMATE, "is_init", (STATE, "heading")]
    out_keys = ["action", ("next", STATE, "heading")]

    def __init__(self, speed: float = 1.0, deflect_deg: float = 45.0, search_radius: float = 15.0, seed: int = 0):
        super().__init__()
        if not speed > 0:
            raise ValueError(f"billiard speed must be > 0 cm per step, got {speed}")
        if not 0 <= deflect_deg < 90:
            raise ValueError(
                f"billiard deflect_deg must lie in [0, 90) so a reversed heading leaves the contact, got {deflect_deg}"
            )
        if not search_radius > 0:
            raise ValueError(f"billiard search_radius must be > 0 cm, got {search_radius}")
        self.speed, self.deflect, self.search_radius = speed, math.radians(deflect_deg), search_radius
        self.generator = torch.Generator().manual_seed(seed)

    def _deflection(self, tensordict: TensorDictBase, like: torch.Tensor) -> torch.Tensor:
        u = self.draw_uniform(tensordict, 1, stream=0)[:, 0].to(like)
        return (2 * u - 1) * self.deflect

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        gripper = tensordict.get("gripper")
        xy, cos, sin = gripper[:, :2], gripper[:, 2], gripper[:, 3]
        centre = tensordict.get(ESTIMATE)[:, :2].to(xy)
        is_init = tensordict.get("is_init").reshape(-1)
        in_contact = tensordict.get("contact").reshape(-1) >= 0
        b = xy.shape[0]
        previous = self.read_state(tensordict, is_init)["heading"].to(xy)
        to_centre = _unit(centre - xy)
        outside = ((xy - centre).norm(dim=-1) > self.search_radius) & ((previous * (xy - centre)).sum(-1) > 0)
        heading = torch.where(in_contact[:, None], -previous, previous)
        heading = torch.where((is_init | outside)[:, None], to_centre, heading)
        turned = is_init | outside | in_contact
        heading = torch.where(turned[:, None], _turn(heading, self._deflection(tensordict, xy)), heading)
        self.write_state(tensordict, {"heading": heading})
        # world heading -> the gripper frame of the action (no rotation, never deploys)
        local = torch.stack((cos * heading[:, 0] + sin * heading[:, 1], -sin * heading[:, 0] + cos * heading[:, 1]), -1)
        zeros = torch.zeros(b, 2, dtype=xy.dtype, device=xy.device)
        tensordict.set("action", torch.cat((self.speed * local, zeros), -1))
        return tensordict
