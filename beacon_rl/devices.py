"""The one place a device name becomes a torch.device: `--device {auto,cpu,cuda}` and the facade's `device=`.

auto is cuda when torch sees a GPU, else cpu. Asking for cuda without one is a user error (one line,
exit 2), raised before anything runs. Random streams stay on the CPU on every device (the filter's
per-env generators, the trainer's, the envs' counter-based hashes are device-free): a run on a GPU
draws the numbers the CPU run draws and moves them, so a seed means the same episodes everywhere.
"""

from __future__ import annotations

import torch

from beacon_rl.files import UserError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """The torch.device of `name` (one of DEVICES, a torch.device or a device string such as "cuda:1";
    None: auto)."""
    if isinstance(name, torch.device):
        device = name
    else:
        name = "auto" if name is None else str(name)
        if name == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        try:
            device = torch.device(name)
        except RuntimeError:
            raise UserError(f"unknown device {name!r}; choose one of {', '.join(DEVICES)}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {str(device)!r} asked for, but torch sees no CUDA GPU here (use --device cpu or auto)")
    return device
