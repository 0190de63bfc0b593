"""The privileged stalk demonstrator: reads a stalk state and inserts straight away, never explores.

With source="truth" it reads ("truth", "state") (the paper's privileged operator, Table 1
row 5); with source="estimate" it reads the never-updated initial estimate ("prior",
"estimate") and commits on it, which is the calibration check of the env's prior (row 6).
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from beacon_rl.envs.geometry import stalk_params
from beacon_rl.envs.stalk_align import StalkAlignConfig
from beacon_rl.experts.stalk_control import contact_label, gripper_pose, insertion_action

SOURCES = {"truth": ("truth", "state"), "estimate": ("prior", "estimate")}


class PrivilegedStalkExpert(TensorDictModuleBase):
    """Batched scripted policy: writes "action" [B, 4] from "gripper", "contact" and the chosen stalk state.

    Stateless (each action is a function of the current observation), hence deterministic
    and indifferent to episode starts.
    """

    def __init__(self, config: StalkAlignConfig, source: str = "truth"):
        super().__init__()
        if source not in SOURCES:
            raise ValueError(f"PrivilegedStalkExpert source must be one of {sorted(SOURCES)}, got {source!r}")
        self.config = config
        self.source = source
        self.in_keys = ["gripper", "contact", SOURCES[source]]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pose = gripper_pose(tensordict.get("gripper").reshape(-1, 4))
        params = stalk_params(tensordict.get(SOURCES[self.source]).reshape(-1, 6).to(pose.dtype))
        action = insertion_action(
            pose, contact_label(tensordict), params[:, :2], params[:, 3], params[:, 4], self.config
        )
        tensordict.set("action", action.reshape(*tensordict.batch_size, 4))
        return tensordict
