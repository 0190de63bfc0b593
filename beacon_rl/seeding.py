"""Seeds of independent random streams, derived from one user seed."""

from __future__ import annotations

import numpy as np


def derive_seed(seed: int, batch: int, stream: int) -> int:
    """Independent 32-bit seed for one stream of one batch (collect: 0 env, 1 filter, 2 demonstrator)."""
    return int(np.random.SeedSequence([seed, batch, stream]).generate_state(1)[0])
