"""A module's parameters, and their gradients, as consecutive views of one flat buffer each.

On CPU a per-parameter update (gradient clipping, the EMA) costs a kernel call per tensor, and the
`_foreach` ops fall back to the same per-tensor loop; over one flat buffer each is a single call.
The parameters stay the same Parameter objects (same state_dict keys, shapes and values; the
optimizer keeps its per-parameter state), only their storage moves.

The twin of the per-parameter loops of DiffusionTrainer(fast=False): clip_grad_norm_ and the EMA's
update (trainers/ema.py, `flat`); tests/trainers/test_trainer.py compares them
(test_flat_ema_update_is_bit_identical_to_the_loop, test_fast_trainer_steps_like_the_reference_trainer).
"""

from __future__ import annotations

import torch
from torch import nn


def flatten_parameters(module: nn.Module, grads: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Re-seat `module`'s parameters as consecutive views of one flat buffer (values unchanged) and,
    with `grads`, their .grad as views of a zero buffer that backward accumulates into in place.
    Returns (values, gradients): zero the gradient buffer between steps instead of `zero_grad`,
    which would drop the views."""
    params = list(module.parameters())
    sizes = [p.numel() for p in params]
    values = torch.cat([p.detach().reshape(-1) for p in params])
    for p, value in zip(params, values.split(sizes)):
        p.data = value.view_as(p)
    if not grads:
        return values, None
    gradients = torch.zeros_like(values)
    for p, grad in zip(params, gradients.split(sizes)):
        p.grad = grad.view_as(p)
    return values, gradients


def flat_view(tensors: list[torch.Tensor]) -> torch.Tensor | None:
    """One 1-D view over `tensors` when they are consecutive contiguous slices of one storage (as
    `flatten_parameters` lays them out), else None."""
    first = tensors[0]
    storage, start = first.untyped_storage(), first.storage_offset()
    end = start
    for t in tensors:
        if not t.is_contiguous() or t.untyped_storage().data_ptr() != storage.data_ptr() or t.storage_offset() != end:
            return None
        end += t.numel()
    return first.new_empty(0).set_(storage, start, (end - start,))


def clip_flat_gradients_(gradients: torch.Tensor, max_norm: float) -> None:
    """torch.nn.utils.clip_grad_norm_'s scaling, in place, of the flat gradient buffer of `flatten_parameters`:
    one norm and one multiply over all the gradients."""
    norm = torch.linalg.vector_norm(gradients)
    gradients.mul_((max_norm / (norm + 1e-6)).clamp_(max=1.0))
