"""MuJoCo/MJX simulation of the ALOHA Solo follower (ViperX-300s) and the paper's contact tasks.

Importing `sim` sets `XLA_FLAGS=--xla_cpu_use_fusion_emitters=false` unless the user already set
XLA_FLAGS or the machine has an NVIDIA GPU (the flag only concerns the CPU backend): with jaxlib's
default CPU fusion emitters a vmapped `mjx.kinematics` costs about 1 ms per world, which makes
batched MJX on CPU ~10x slower (bench/RESULTS.md). XLA reads the flag when jax initialises its
backend, so import `sim` before running any jax computation.
"""

import os

_XLA_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _has_gpu() -> bool:
    platforms = os.environ.get("JAX_PLATFORMS", "").lower()
    if platforms:
        return "cuda" in platforms or "gpu" in platforms
    return os.path.exists("/dev/nvidiactl")


if "XLA_FLAGS" not in os.environ and not _has_gpu():
    os.environ["XLA_FLAGS"] = _XLA_FLAG
