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


def attention_weights(q, k, mask):
    """softmax(q k^T / sqrt(d_head)) over the unmasked keys: (B, L, H, d_head) in, (B, H, Lq, Lk)
    float32 out; mask (B, Lk) True = attend."""
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) / math.sqrt(q.shape[-1])
    if mask is not None:
        logits = jnp.where(mask[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
    return jax.nn.softmax(logits, axis=-1)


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
        b, lq, d = k.shape[0], q.shape[1], k.shape[2]
        q, k, v = self._heads(q, k, v)
        attend = {"xla": self.attend, "flash": self.attend_flash, "cudnn": self.attend_fused}[self.kernel]
        return self.out_proj(attend(q, k, v, mask, keys).reshape(b, lq, d))

    def _heads(self, q, k, v):
        """The three projections split into heads, (B, L, H, d_head) in the compute dtype; queries
        of batch 1 broadcast to k's batch."""
        b, _, d = k.shape
        h = self.n_heads
        # both attention products in the compute dtype (f32 accumulation); projections may
        # return f32 on CPU (see actjax.model.precision)
        cd = self.q_proj.dtype or jnp.float32
        q, k, v = (p(x).reshape(x.shape[0], x.shape[1], h, d // h).astype(cd)
                   for p, x in ((self.q_proj, q), (self.k_proj, k), (self.v_proj, v)))
        return jnp.broadcast_to(q, (b, *q.shape[1:])), k, v

    def of_uniform_values(self, x):
        """What any queries get from keys that all carry the same input `x` (..., D), without
        dropout on the weights: the weights sum to one, so it is the projected value itself,
        whatever the queries and keys (the first decoder layer's self-attention over ACT's zero
        queries, at inference)."""
        cd = self.q_proj.dtype or jnp.float32
        return self.out_proj(self.v_proj(x).astype(cd))

    def span(self, q, k, v, mask=None):
        """`__call__` without dropout, as `coef @ basis + out_proj.bias`: `coef` (B, Lq, H·Lk) the
        attention weights, `basis` (B, H·Lk, D) each key's value through its head's rows of
        out_proj. The same function reassociated; for a short memory (a state-only chunk's 3
        tokens) the basis has fewer rows than there are queries, so out_proj runs on H·Lk rows
        instead of Lq, and every output lies in their span (what `DecoderLayer` exploits)."""
        b, lk, d = k.shape
        lq, h = q.shape[1], self.n_heads
        q, k, v = self._heads(q, k, v)
        coef = attention_weights(q, k, mask).transpose(0, 2, 1, 3).reshape(b, lq, h * lk)
        # in float32: H·Lk rows cost nothing, and XLA:CPU's fallback dot (without YNNPACK) has no
        # bf16 x bf16 -> f32 batched kernel
        w_out = self.out_proj.kernel[...].astype(jnp.float32).reshape(h, d // h, d)
        basis = jnp.einsum("bkhe,hed->bhkd", v.astype(jnp.float32), w_out)
        return coef, basis.reshape(b, h * lk, d)

    def attend(self, q, k, v, mask, keys: Keys | None):
        """softmax(q k^T / sqrt(d_head)) v per head, dropout on the weights: (B, L, H, d_head) in and out."""
        cd = q.dtype
        probs = dropout(attention_weights(q, k, mask), self.dropout_rate, keys).astype(cd)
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

    def _spans(self, x, memory, query_pos, keys) -> bool:
        """Whether the cross-attention's outputs lie in a span smaller than the queries: at
        inference (no dropout) with one input for every query (the zero queries' first layer) and
        a short memory, 1 + H·Lk < Lq."""
        return (keys is None and x.shape[:2] == (1, 1)
                and 1 + self.multihead_attn.n_heads * memory.shape[1] < query_pos.shape[1])

    def _cross_in_span(self, residual, queries, norm, memory, query_pos, memory_pos):
        """(y = residual + cross-attention of `queries`, linear1(norm(y))) for inputs (1, 1, D)
        shared by every query, computed in the span of the cross-attention's basis.

        Every query's sum y = x + bias + coef·basis is one combination A·R of the 1 + H·Lk rows R =
        [x + bias, basis] (A = [1, coef]); centring is linear, so y - mean(y) = A·(R - mean(R)),
        and LayerNorm's only per-query term is 1/σ(y). So linear1(norm(y)) =
        (A·((R - mean(R))·γ)·W1) / σ(y) + β·W1 + b1: W1 multiplies 1 + H·Lk rows instead of Lq (25
        against 100 in a state-only paper chunk, where linear1 was a third of the FLOPs). The same
        function to rounding (tests/actjax/test_model.py)."""
        coef, basis = self.multihead_attn.span(_with_pos(queries, query_pos), _with_pos(memory, memory_pos), memory)
        b = basis.shape[0]
        bias = self.multihead_attn.out_proj.bias[...]
        rows = jnp.concatenate([jnp.broadcast_to((residual + bias).astype(jnp.float32), (b, 1, basis.shape[-1])),
                                basis], 1)
        mix = jnp.concatenate([jnp.ones((*coef.shape[:2], 1), coef.dtype), coef], -1)
        y = jnp.einsum("bqm,bmd->bqd", mix, rows)
        mean = y.mean(-1, keepdims=True)
        inv_sigma = jax.lax.rsqrt(jnp.maximum((y * y).mean(-1, keepdims=True) - mean * mean, 0.0) + norm.epsilon)
        centred = (rows - rows.mean(-1, keepdims=True)) * norm.scale[...]
        lin = self.linear1
        cd = lin.dtype or jnp.float32
        w1 = lin.kernel[...].astype(cd)
        products = jnp.dot(centred.astype(cd), w1, preferred_element_type=jnp.float32)
        offset = jnp.dot(norm.bias[...].astype(cd), w1, preferred_element_type=jnp.float32) + lin.bias[...]
        hidden = jnp.einsum("bqm,bmf->bqf", mix, products) * inv_sigma + offset
        return y, hidden.astype(dot_output_dtype(cd) or cd)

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
        same function to rounding; with a short memory the cross-attention and linear1 then run
        in the span of a few rows (`_cross_in_span`). query_pos (B or 1, Lq, D)."""
        r = self.dropout_rate
        if self.pre_norm:
            y = self.norm1(x)
            x = x + dropout(self._self_attention(y, query_pos, keys), r, keys)
            if self._spans(x, memory, query_pos, keys):
                x, hidden = self._cross_in_span(x, self.norm2(x), self.norm3, memory, query_pos, memory_pos)
                return x + self.linear2(jax.nn.relu(hidden))
            y = self.norm2(x)
            x = x + dropout(
                self.multihead_attn(_with_pos(y, query_pos), _with_pos(memory, memory_pos), memory, None, keys),
                r, keys,
            )
            x = x + dropout(self._ff(self.norm3(x), keys), r, keys)
            return x
        x = self.norm1(x + dropout(self._self_attention(x, query_pos, keys), r, keys))
        if self._spans(x, memory, query_pos, keys):
            y, hidden = self._cross_in_span(x, x, self.norm2, memory, query_pos, memory_pos)
            x = self.norm2(y)
            return self.norm3(x + self.linear2(jax.nn.relu(hidden)))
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
