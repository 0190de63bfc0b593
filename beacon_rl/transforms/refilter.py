"""Re-running a belief transform over recorded steps, as the env stack ran it (the transforms' `forward`)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import Transform


def refilter(transform: Transform, tensordict: TensorDictBase) -> TensorDictBase:
    """Writes transform.out_keys at the root and under "next" of recorded steps [..., T], in place.

    The steps are a rollout in TorchRL's layout (root keys at t, "next" keys at t + 1), the
    last batch dim being time. The transform's own hooks run in the env stack's order: a full
    `_reset` at t = 0, `_step` on every step, and after a ("next", "done") a `_reset` masked to
    the rows that ended (the rows a rollout with auto-reset restarted), so an unchanged
    transform in its initial state gives back the beliefs the env stack recorded.
    """
    if tensordict.ndim < 1:
        raise ValueError("refilter needs recorded steps with time as the last batch dim, got a tensordict of shape []")
    keys = list(transform.out_keys)
    time_dim = tensordict.ndim - 1
    done = tensordict.get(("next", "done"), None)
    roots, nexts, previous = [], [], None
    for t, step in enumerate(tensordict.unbind(time_dim)):
        root = step.exclude("next", *keys)
        if previous is None:
            root = transform._reset(TensorDict(batch_size=root.batch_size, device=root.device), root)
        elif done is not None and bool(done[..., t - 1, :].any()):
            root = transform._reset(previous.clone(False).set("_reset", done[..., t - 1, :]), root)
        else:
            root.update(previous.select(*keys))
        previous = transform._step(root, step.get("next").exclude(*keys))
        roots.append(root.select(*keys))
        nexts.append(previous.select(*keys))
    tensordict.update(torch.stack(roots, time_dim))
    tensordict.get("next").update(torch.stack(nexts, time_dim))
    return tensordict
