"""The fast twins: code that computes what a plain reference elsewhere in beacon_rl does, faster on CPU.

Each module names the reference it mirrors and the test that compares the two (bit for bit, or to
float rounding where it says so): the particle filter's C++ kernels (fused_filter, fused_draws), the
U-Net's dense path (dense_unet) and the trainer's flat parameter buffers (flat_parameters). A layer
between envs and transforms: it may read the envs' geometry, and the references above it call into it.
"""
