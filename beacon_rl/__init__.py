"""beacon_rl: BEACON (Belief-Enabled Adaptive CONtrol) as a TorchRL pipeline."""

from beacon_rl.heap import keep_freed_memory  # the caller's choice, never applied at import (heap.py)

__version__ = "0.1.0"
__all__ = ["keep_freed_memory"]
