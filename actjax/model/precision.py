"""Which parts of ACT compute in bfloat16 on which backend, and the one-time weight cast for inference.

Measured on XLA:CPU (jax 0.10, Xeon with AMX; bench/RESULTS.md): a bf16 dot is fast (YNNPACK /
oneDNN) only as bf16 x bf16 -> f32; a dot with a bf16 *output*, and every bf16 convolution, is
upcast to f32 with converts around it, which makes bf16 slower than f32. So on CPU, with
compute_dtype "bfloat16", dots return f32 and the ResNet runs in f32 except its wide convs
(>= 128 input channels), which run as bf16 shifted matmuls; other backends are unchanged. Params stay float32 in training and checkpoints; casting them to bf16 inside every
jitted call re-reads and re-writes all weights (≈ 90 MB) per call, so inference casts the matmul
kernels once (`cast_for_inference`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def on_cpu() -> bool:
    """True when arrays are placed on the CPU backend (decided when the model is built)."""
    return jax.default_backend() == "cpu"


def dot_output_dtype(dtype):
    """`preferred_element_type` of a dot computing in `dtype`: f32 for bf16 on CPU, else None."""
    return jnp.float32 if dtype == jnp.bfloat16 and on_cpu() else None


def backbone_dtype(dtype):
    """The ResNet's compute dtype: float32 on CPU (bf16 convs gain nothing there), else `dtype`."""
    return jnp.float32 if on_cpu() else dtype


# Input channels from which a conv runs faster as bf16 shifted matmuls than as an f32 convolution
# on CPU (measured per ResNet stage: 64 ch 0.7x, 128 ch 1.15x, 256 ch 2.5x, 512 ch 2.1x).
MATMUL_CONV_MIN_CHANNELS = 128


def uses_matmul_conv(in_channels: int) -> bool:
    return in_channels >= MATMUL_CONV_MIN_CHANNELS


def backbone_matmul_dtype(dtype):
    """bf16 for the ResNet's wide convs on CPU with bf16 compute (as shifted matmuls), else None."""
    return jnp.bfloat16 if dtype == jnp.bfloat16 and on_cpu() else None


def cast_for_inference(state, model_config):
    """`state` with the kernels of bf16-computing layers cast to bf16 (a no-op for float32).

    Only for inference: the result is not a training state (its kernels lose precision).
    """
    if model_config.compute_dtype != "bfloat16":
        return state
    keep_backbone_f32 = backbone_dtype(jnp.bfloat16) == jnp.float32

    def cast(path, x):
        names = jax.tree_util.keystr(path)
        if getattr(x, "ndim", 0) < 2 or "kernel" not in names:
            return x
        if keep_backbone_f32 and "backbone" in names and not (x.ndim == 4 and uses_matmul_conv(x.shape[-2])):
            return x
        return x.astype(jnp.bfloat16)

    return jax.tree_util.tree_map_with_path(cast, state)
