"""beacon_rl: BEACON (Belief-Enabled Adaptive CONtrol) as a TorchRL pipeline."""

__version__ = "0.1.0"
