"""DETR-style transformer used by ACT: position added to queries and keys only, never values.

Names follow LeRobot's ACT (`self_attn`, `multihead_attn`, `linear1`, `linear2`, `norm1..3`) with
torch's fused `in_proj` split into `q_proj`/`k_proj`/`v_proj`. Post-norm by default (the
original's), pre-norm optional. Dropout (attention probabilities, residual branches, FFN hidden)
draws from a `Keys` stream and is off when `keys is None`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from actjax.config import AttentionKernel, DropoutMasks
from actjax.model import flash_attention, init
from actjax.model.dropout import dropout_keep, fold_in
from actjax.model.precision import dot_output_dtype


class Keys:
    """A deterministic stream of PRNG keys: the n-th call returns fold_in(key, n); `masks` says
    how `dropout` turns a key into a keep mask (ModelConfig.dropout_masks)."""

    def __init__(self, key: jax.Array, masks: DropoutMasks = "threefry"):
        self.key = key
        self.count = 0
        self.masks = masks

    def __call__(self) -> jax.Array:
        self.count += 1
        return fold_in(self.key, self.count)  # = jax.random.fold_in, without a loop on the CPU


def dropout(x, rate: float, keys: Keys | None):
    if keys is None or rate == 0.0:
        return x
    if keys.masks == "hash":  # recomputed where it is read, never stored
        keep = flash_attention.hash_keep(flash_attention.seed_words(keys()), rate, x.shape)
    else:
        keep = dropout_keep(keys(), 1.0 - rate, x.shape) > 0  # jax.random.bernoulli's masks, hashed once
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros((), x.dtype)).astype(x.dtype)


def linear(din: int, dout: int, dtype, rngs: nnx.Rngs, *, xavier: bool = False, zero_bias: bool = False):
    """nnx.Linear with torch's default init, float32 params, `dtype` compute.

    xavier: xavier_uniform kernel, as DETR / LeRobot reset the transformer matrices;
    zero_bias: torch MultiheadAttention's zero projection biases.
    """
    kernel_init = init.xavier_uniform() if xavier else init.torch_linear_kernel()
    bias_init = init.zeros if zero_bias else init.torch_bias(din)
    return nnx.Linear(
        din, dout, dtype=dtype, param_dtype=jnp.float32, kernel_init=kernel_init,
        bias_init=bias_init, rngs=rngs, preferred_element_type=dot_output_dtype(dtype),
    )


def layer_norm(dim: int, rngs: nnx.Rngs):
    # Statistics in float32 even under bfloat16 compute (torch LayerNorm eps).
    return nnx.LayerNorm(dim, epsilon=1e-5, dtype=jnp.float32, param_dtype=jnp.float32, rngs=rngs)


class MultiHeadAttention(nnx.Module):
    def __init__(self, dim: int, n_heads: int, dropout_rate: float, dtype, rngs: nnx.Rngs, *,
                 kernel: AttentionKernel = "xla"):
        """`kernel` (ModelConfig.attention): "xla" `attend`, "flash" `attend_flash`, "cudnn"
        `attend_fused`."""
        self.q_proj = linear(dim, dim, dtype, rngs, xavier=True, zero_bias=True)
        self.k_proj = linear(dim, dim, dtype, rngs, xavier=True, zero_bias=True)
        self.v_proj = linear(dim, dim, dtype, rngs, xavier=True, zero_bias=True)
        self.out_proj = linear(dim, dim, dtype, rngs, xavier=True, zero_bias=True)
        self.n_heads = n_heads
        self.dropout_rate = dropout_rate
        self.kernel = kernel

    def __call__(self, q, k, v, mask=None, keys: Keys | None = None):
        """q (B or 1, Lq, D), k/v (B, Lk, D); mask (B, Lk) True = attend. Queries of batch 1 are
        shared by the batch: projected once, then broadcast."""
        b, _, d = k.shape
        lq, h = q.shape[1], self.n_heads

        def heads(x):
            return x.reshape(x.shape[0], x.shape[1], h, d // h)

        # both attention products in the compute dtype (f32 accumulation); projections may
        # return f32 on CPU (see actjax.model.precision)
        cd = self.q_proj.dtype or jnp.float32
        q, k, v = (heads(p(x)).astype(cd) for p, x in ((self.q_proj, q), (self.k_proj, k), (self.v_proj, v)))
        q = jnp.broadcast_to(q, (b, *q.shape[1:]))
        attend = {"xla": self.attend, "flash": self.attend_flash, "cudnn": self.attend_fused}[self.kernel]
        return self.out_proj(attend(q, k, v, mask, keys).reshape(b, lq, d))

    def of_uniform_values(self, x):
        """What any queries get from keys that all carry the same input `x` (..., D), without
        dropout on the weights: the weights sum to one, so it is the projected value itself,
        whatever the queries and keys (the first decoder layer's self-attention over ACT's zero
        queries, at inference)."""
        cd = self.q_proj.dtype or jnp.float32
        return self.out_proj(self.v_proj(x).astype(cd))

    def attend(self, q, k, v, mask, keys: Keys | None):
        """softmax(q k^T / sqrt(d_head)) v per head, dropout on the weights: (B, L, H, d_head) in and out."""
        cd = q.dtype
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        logits = logits / math.sqrt(q.shape[-1])
        if mask is not None:
            logits = jnp.where(mask[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
        probs = jax.nn.softmax(logits, axis=-1)
        probs = dropout(probs, self.dropout_rate, keys).astype(cd)
        return jnp.einsum("bhqk,bkhd->bqhd", probs, v, preferred_element_type=dot_output_dtype(cd))

    def attend_flash(self, q, k, v, mask, keys: Keys | None):
        """`attend` as one fused pass, dropout on the weights kept: actjax.model.flash_attention's
        Pallas kernels on a GPU (power-of-two head sizes >= 16), elsewhere the same function (the
        same hash masks) in XLA ops, so a config trains the same on every backend. Its masks
        are the kernels' hash, not `dropout`'s draws: the same keep probability, other masks."""
        rate = self.dropout_rate if keys is not None else 0.0
        seed = flash_attention.seed_words(keys()) if rate > 0.0 else None
        if jax.default_backend() == "gpu" and flash_attention.supported(q.shape[-1]):
            out = flash_attention.attention(q, k, v, mask, rate=rate, seed=seed)
        else:
            out = flash_attention.reference(q, k, v, mask, rate=rate, seed=seed)
        return out.astype(dot_output_dtype(q.dtype) or q.dtype)

    def attend_fused(self, q, k, v, mask, keys: Keys | None):
        """`attend` through `jax.nn.dot_product_attention`: cuDNN's fused kernel on a GPU for
        unmasked bf16/fp16 attention with head dim a multiple of 8 up to 128, else XLA's.

        Not `attend` in training: the fused call has no dropout on the attention weights (jax's
        public API takes no key; cuDNN's own dropout takes a Python-int seed, i.e. one mask for
        every step). Its key is still drawn, so residual and FFN dropout keep the default's
        masks. Masked attention (the CVAE encoder's padded actions) goes through XLA: cuDNN wants
        the mask as a full (B, 1, Lq, Lk) bias and always computes its gradient.
        """
        if keys is not None and self.dropout_rate > 0.0:
            keys()  # the draw `attend` makes, unused
        cd = q.dtype
        head_dim = q.shape[-1]
        cudnn = (jax.default_backend() == "gpu" and mask is None and cd in (jnp.bfloat16, jnp.float16)
                 and head_dim % 8 == 0 and head_dim <= 128)
        mask = None if mask is None else mask[:, None, None, :]
        out = jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="cudnn" if cudnn else "xla")
        return out.astype(dot_output_dtype(cd) or cd)


def _with_pos(x, pos):
    return x if pos is None else x + pos


class EncoderLayer(nnx.Module):
    def __init__(self, dim, ff_dim, n_heads, dropout_rate, pre_norm, dtype, rngs: nnx.Rngs, *,
                 attention: AttentionKernel = "xla"):
        self.self_attn = MultiHeadAttention(dim, n_heads, dropout_rate, dtype, rngs, kernel=attention)
        self.linear1 = linear(dim, ff_dim, dtype, rngs, xavier=True)
        self.linear2 = linear(ff_dim, dim, dtype, rngs, xavier=True)
        self.norm1 = layer_norm(dim, rngs)
        self.norm2 = layer_norm(dim, rngs)
        self.dropout_rate = dropout_rate
        self.pre_norm = pre_norm

    def _ff(self, x, keys):
        hidden = dropout(jax.nn.relu(self.linear1(x)), self.dropout_rate, keys)
        return self.linear2(hidden)

    def __call__(self, x, pos, mask=None, keys: Keys | None = None):
        r = self.dropout_rate
        if self.pre_norm:
            y = self.norm1(x)
            qk = _with_pos(y, pos)
            x = x + dropout(self.self_attn(qk, qk, y, mask, keys), r, keys)
            x = x + dropout(self._ff(self.norm2(x), keys), r, keys)
            return x
        qk = _with_pos(x, pos)
        x = self.norm1(x + dropout(self.self_attn(qk, qk, x, mask, keys), r, keys))
        x = self.norm2(x + dropout(self._ff(x, keys), r, keys))
        return x


class DecoderLayer(nnx.Module):
    def __init__(self, dim, ff_dim, n_heads, dropout_rate, pre_norm, dtype, rngs: nnx.Rngs, *,
                 attention: AttentionKernel = "xla"):
        self.self_attn = MultiHeadAttention(dim, n_heads, dropout_rate, dtype, rngs, kernel=attention)
        self.multihead_attn = MultiHeadAttention(dim, n_heads, dropout_rate, dtype, rngs, kernel=attention)
        self.linear1 = linear(dim, ff_dim, dtype, rngs, xavier=True)
        self.linear2 = linear(ff_dim, dim, dtype, rngs, xavier=True)
        self.norm1 = layer_norm(dim, rngs)
        self.norm2 = layer_norm(dim, rngs)
        self.norm3 = layer_norm(dim, rngs)
        self.dropout_rate = dropout_rate
        self.pre_norm = pre_norm

    def _ff(self, x, keys):
        hidden = dropout(jax.nn.relu(self.linear1(x)), self.dropout_rate, keys)
        return self.linear2(hidden)

    def _self_attention(self, x, query_pos, keys):
        if x.shape[:2] == (1, 1) and keys is None:  # one input for every query (see __call__)
            return self.self_attn.of_uniform_values(x)
        qk = _with_pos(x, query_pos)
        return self.self_attn(qk, qk, x, None, keys)

    def __call__(self, x, memory, query_pos, memory_pos, keys: Keys | None = None):
        """x (B, Lq, D) or, without dropout (`keys` None), (1, 1, D): the same input at every
        query and batch element, as ACT's zero queries are in the first layer at inference. Then
        the self-attention attends over equal values and is their projection: computed once
        instead of per query and batch element (≈ a fifth of a state-only chunk's FLOPs), the
        same function to rounding. query_pos (B or 1, Lq, D)."""
        r = self.dropout_rate
        if self.pre_norm:
            y = self.norm1(x)
            x = x + dropout(self._self_attention(y, query_pos, keys), r, keys)
            y = self.norm2(x)
            x = x + dropout(
                self.multihead_attn(_with_pos(y, query_pos), _with_pos(memory, memory_pos), memory, None, keys),
                r, keys,
            )
            x = x + dropout(self._ff(self.norm3(x), keys), r, keys)
            return x
        x = self.norm1(x + dropout(self._self_attention(x, query_pos, keys), r, keys))
        cross = self.multihead_attn(_with_pos(x, query_pos), _with_pos(memory, memory_pos), memory, None, keys)
        x = self.norm2(x + dropout(cross, r, keys))
        x = self.norm3(x + dropout(self._ff(x, keys), r, keys))
        return x


class Encoder(nnx.Module):
    """Stack of encoder layers; a final LayerNorm only with pre-norm (as DETR / LeRobot)."""

    def __init__(self, n_layers, dim, ff_dim, n_heads, dropout_rate, pre_norm, dtype, rngs: nnx.Rngs, *,
                 attention: AttentionKernel = "xla"):
        self.layers = nnx.List(
            [EncoderLayer(dim, ff_dim, n_heads, dropout_rate, pre_norm, dtype, rngs, attention=attention)
             for _ in range(n_layers)]
        )
        self.norm = layer_norm(dim, rngs) if pre_norm else None

    def __call__(self, x, pos, mask=None, keys: Keys | None = None):
        for layer in self.layers:
            x = layer(x, pos, mask, keys)
        return self.norm(x) if self.norm is not None else x


class Decoder(nnx.Module):
    """Stack of decoder layers followed by a LayerNorm (always, as DETR / LeRobot).

    `n_effective` < len(layers) reproduces the original ACT, which feeds only the first layer's
    (normed) output to the action head: the later layers cannot affect the output, so they are
    not run (their parameters exist, get no gradient, and keep checkpoints interchangeable).
    """

    def __init__(self, n_layers, dim, ff_dim, n_heads, dropout_rate, pre_norm, dtype, rngs: nnx.Rngs, *,
                 attention: AttentionKernel = "xla"):
        self.layers = nnx.List(
            [DecoderLayer(dim, ff_dim, n_heads, dropout_rate, pre_norm, dtype, rngs, attention=attention)
             for _ in range(n_layers)]
        )
        self.norm = layer_norm(dim, rngs)

    def __call__(self, x, memory, query_pos, memory_pos, n_effective: int, keys: Keys | None = None):
        for layer in list(self.layers)[:n_effective]:
            x = layer(x, memory, query_pos, memory_pos, keys)
        return self.norm(x)
