"""The fast twins: code that gives the numbers of a plain reference elsewhere in beacon_rl, faster on CPU.

Each module names the reference it mirrors and the test that compares the two: the particle filter's
C++ kernels (fused_filter, fused_draws). A layer between envs and transforms: it may read the envs'
geometry, and the references above it call into it.
"""
