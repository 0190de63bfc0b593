"""beacon_rl: BEACON (Belief-Enabled Adaptive CONtrol) as a TorchRL pipeline."""

from beacon_rl.heap import keep_freed_memory

__version__ = "0.1.0"

keep_freed_memory()  # see heap.py: the filter's temporaries would otherwise fault in fresh pages every step
