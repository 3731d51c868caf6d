"""Parameter initialisers that draw on the host when called eagerly.

XLA compiles a separate random-number program for every parameter shape (eagerly) or one huge
program (under jit): tens of seconds for ACT on a small CPU. Drawn with numpy from a generator
seeded by the key's bits, eager construction takes well under a second, stays deterministic
per key, and still goes through `nnx.Rngs`. Under a trace (`jax.jit`, `nnx.eval_shape`) the
same distributions come from `jax.random`.

Distributions mirror PyTorch's defaults, which the reference implementations train with.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np


def _host_rng(key) -> np.random.Generator | None:
    if isinstance(key, jax.core.Tracer):
        return None
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(data, np.uint32).ravel().tolist())


def _uniform(bound_of_shape):
    def init(key, shape, dtype=jnp.float32):
        bound = bound_of_shape(shape)
        rng = _host_rng(key)
        if rng is None:
            return jax.random.uniform(key, shape, dtype, -bound, bound)
        return jnp.asarray(rng.uniform(-bound, bound, shape), dtype)

    return init


def _normal(std_of_shape):
    def init(key, shape, dtype=jnp.float32):
        std = std_of_shape(shape)
        rng = _host_rng(key)
        if rng is None:
            return std * jax.random.normal(key, shape, dtype)
        return jnp.asarray(rng.normal(0.0, std, shape), dtype)

    return init


def torch_linear_kernel():
    """nn.Linear weight: kaiming_uniform(a=√5) = U(±1/sqrt(fan_in)); Flax kernel is (in, out)."""
    return _uniform(lambda shape: 1.0 / math.sqrt(shape[0]))


def torch_bias(fan_in: int):
    """nn.Linear bias: U(±1/sqrt(fan_in))."""
    return _uniform(lambda shape: 1.0 / math.sqrt(fan_in))


def xavier_uniform():
    """For (in, out) matrices: U(±sqrt(6 / (in + out)))."""
    return _uniform(lambda shape: math.sqrt(6.0 / (shape[0] + shape[1])))


def kaiming_normal_fan_out():
    """torchvision ResNet convs: N(0, 2 / fan_out) with fan_out = kh·kw·out (HWIO kernels)."""
    return _normal(lambda shape: math.sqrt(2.0 / (shape[0] * shape[1] * shape[3])))


def standard_normal():
    """nn.Embedding: N(0, 1)."""
    return _normal(lambda shape: 1.0)


def zeros(key, shape, dtype=jnp.float32):
    return jnp.zeros(shape, dtype)
