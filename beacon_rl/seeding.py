"""Seeds of independent random streams, derived from one user seed, and how an env seeds its generator."""

from __future__ import annotations

import numpy as np
import torch


def derive_seed(seed: int, batch: int, stream: int) -> int:
    """Independent 32-bit seed for one stream of one batch (collect: 0 env, 1 filter, 2 demonstrator)."""
    return int(np.random.SeedSequence([seed, batch, stream]).generate_state(1)[0])


def seed_generator(generator: torch.Generator, seed: int | None) -> None:
    """Seed an env's own generator: an int seeds it and leaves torch's global RNG alone; None draws its seed
    from torch's global RNG, so `torch.manual_seed(s)` before construction reproduces the episodes."""
    generator.manual_seed(int(torch.randint(0, 2**62, ())) if seed is None else int(seed))
