"""MuJoCo/MJX simulation of the ALOHA Solo follower (ViperX-300s) and the paper's contact tasks.

Importing `sim` sets `XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` unless the user already set
XLA_FLAGS: with jaxlib's default CPU fusion emitters a vmapped `mjx.kinematics` costs about 1 ms per
world, which makes batched MJX on CPU ~10x slower (see docs and bench/RESULTS.md). The flag must be
in the environment before jax initialises its backend, so import `sim` before running any jax code.
"""

import os

_XLA_FLAG = "--xla_cpu_use_fusion_emitters=false"
if "XLA_FLAGS" not in os.environ:
    os.environ["XLA_FLAGS"] = _XLA_FLAG
