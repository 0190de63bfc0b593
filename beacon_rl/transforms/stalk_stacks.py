"""The stalk env's transform stacks, one per belief type: swapping beliefs changes only this list.

Each stack ends with the contact label cast to float and the policy input
o_t = CatTensors(["gripper", "contact", "belief"]) -> "observation": 32D for the Gaussian
belief, 11D for the initial estimate and the privileged state, 5D (gripper + contact) for
"particles", whose encoder reads ("particles", ...) directly. The source keys stay in the
TensorDict (del_keys=False) so demonstrations record them; the order is the paper's (sort=False).
"""

from __future__ import annotations

import torch
from torchrl.envs.transforms import CatTensors, DTypeCastTransform, Transform

from beacon_rl.transforms.gaussian_summary import GaussianSummary
from beacon_rl.transforms.initial_estimate import InitialEstimate
from beacon_rl.transforms.particle_belief import ParticleBelief
from beacon_rl.transforms.privileged_state import PrivilegedState

BELIEF_KINDS = ("init_estimate", "gaussian", "privileged", "particles")


def stalk_belief_transforms(kind: str, **filter_params) -> list[Transform]:
    """The transform list for belief `kind` in BELIEF_KINDS; filter_params go to ParticleBelief."""
    if kind not in BELIEF_KINDS:
        raise ValueError(f"unknown stalk belief kind {kind!r}; choose one of {', '.join(BELIEF_KINDS)}")
    if filter_params and kind not in ("gaussian", "particles"):
        raise ValueError(f"belief kind {kind!r} has no particle filter; got filter parameters {sorted(filter_params)}")
    beliefs = {
        "init_estimate": lambda: [InitialEstimate()],
        "gaussian": lambda: [ParticleBelief(**filter_params), GaussianSummary()],
        "privileged": lambda: [PrivilegedState()],
        "particles": lambda: [ParticleBelief(**filter_params)],
    }[kind]()
    parts = ["gripper", "contact"] if kind == "particles" else ["gripper", "contact", "belief"]
    return [
        *beliefs,
        DTypeCastTransform(torch.int64, torch.float32, in_keys=["contact"]),
        CatTensors(parts, "observation", del_keys=False, sort=False),
    ]
