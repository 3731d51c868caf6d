"""Attention with dropout on the attention weights, fused into Pallas kernels (Triton on a GPU).

Why: ACT (like DETR and torch's MultiheadAttention) drops 10 % of the attention weights in
training. XLA's path writes the (B, H, Lq, Lk) logits, softmax, mask and their gradients to
memory: over the paper config's 902 image tokens that is ≈ 100 M elements per layer and per
pass. cuDNN's fused kernel (`jax.nn.dot_product_attention`) keeps them on chip but has no dropout
that changes from step to step (jax's API takes no key; cuDNN's own takes a Python-int seed), so
`ModelConfig.attention` "cudnn" drops the weight dropout altogether. This module keeps it:
FlashAttention-2's tiling (Dao 2023, arXiv:2307.08691, algorithms 1-2), with the weights'
dropout applied inside the tiles as in FlashAttention (Dao et al. 2022, arXiv:2205.14135, §3.1,
algorithm 2 lines 11-14 and the backward's lines 14-20): the softmax normaliser sums the
undropped weights, the output sums the dropped ones, and the backward recomputes both from the
saved log-sum-exp.

The masks come from a counter-based hash of the weight's index (h, i, j) within its batch
element, keyed by two words of the call's PRNG key (the first mixed with the batch index), so
the forward and both backward kernels recompute the same mask without storing it. The hash is two keyed rounds of "lowbias32" (C. Wellons, "Hash function
prospector", 2018: two multiply-xorshift steps, bias 0.17 on his avalanche measure): 16 integer
operations per weight, where Threefry-2x32's 20 rounds cost ≈ 120 and would cost more than the
attention's matmuls. The masks are therefore not `jax.random.bernoulli`'s: the same keep
probability (to 2**-32) and independent across elements and steps, but not the same draws as
`actjax.model.transformer.dropout`. `dropout_mask` is that hash in plain jax, for tests and
references.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu


class Tiling(NamedTuple):
    """How the kernels cut the work. `rows`: query rows (forward, dq) or key rows (dkdv) per
    program; `inner`: rows per step of the loop over the other sequence; both powers of two,
    and sequences pad to the larger. `warps`, `stages`: Triton's num_warps and num_stages."""

    rows: int = 64
    inner: int = 64
    warps: int = 4
    stages: int = 2

    @classmethod
    def parse(cls, text: str) -> Tiling:
        """From "R,I,W,S" or "R_I_W_S" (the benchmarks' spellings); ValueError if not 4 ints."""
        parts = text.replace("_", ",").split(",")
        if len(parts) != len(cls._fields):
            raise ValueError(f"a tiling is {len(cls._fields)} integers R,I,W,S, got {text!r}")
        return cls(*map(int, parts))


# Per dtype; swept on an H100 (bench/attention_kernels.py --tilings, bench/RESULTS.md): the
# defaults were the fastest in both dtypes.
TILINGS = {jnp.dtype(jnp.bfloat16): Tiling(), jnp.dtype(jnp.float32): Tiling()}


def default_tiling(dtype) -> Tiling:
    return TILINGS.get(jnp.dtype(dtype), Tiling())


_LOG2E = math.log2(math.e)  # the kernels use exp2: e^x = 2^(x log2 e)
_MASKED = -0.7 * float(np.finfo(np.float32).max)  # finite, so a masked max still subtracts cleanly
_M1, _M2 = np.uint32(0x7FEB352D), np.uint32(0x846CA68B)  # lowbias32's multipliers (Wellons 2018)


def _lowbias32(x):
    x = x ^ (x >> np.uint32(16))
    x = x * _M1
    x = x ^ (x >> np.uint32(15))
    x = x * _M2
    return x ^ (x >> np.uint32(16))


_GOLDEN = np.uint32(0x9E3779B9)  # 2**32 / golden ratio: spreads consecutive batch indices


def _batch_seed(seed0, b):
    """The first key word for batch element `b`, so that counters only need to span one
    element's (H, Lq, Lk) weights and any batch size keeps distinct masks."""
    return _lowbias32(seed0 + jnp.asarray(b).astype(jnp.uint32) * _GOLDEN)


def _keep(seed0, seed1, counter, threshold):
    """True where the weight with flat index `counter` (uint32) is kept."""
    return _lowbias32(_lowbias32(counter ^ seed0) ^ seed1) >= threshold


def _threshold(rate: float) -> np.uint32:
    """Hash values below this are dropped: P(drop) = rate to 2**-32."""
    return np.uint32(min(round(rate * 2**32), 2**32 - 1))


def seed_words(key: jax.Array) -> jax.Array:
    """The two uint32 words that key one call's masks, from a typed or raw PRNG key."""
    return jax.random.bits(key, (2,), jnp.uint32)


def hash_keep(seed: jax.Array, rate: float, shape: tuple[int, ...]) -> jax.Array:
    """The kernels' hash as a keep mask of any `shape` (one flat counter over the whole array):
    a dropout mask that XLA can recompute inside every fusion that reads it, 16 integer
    operations an element, instead of storing it (bench/train_variants.py's hash_dropout)."""
    n = math.prod(shape)
    if n >= 2**32:
        raise ValueError(f"hash_keep: {n} elements exceed the uint32 counter")
    counter = jnp.arange(n, dtype=jnp.uint32).reshape(shape)
    return _keep(seed[0], seed[1], counter, _threshold(rate))


def dropout_mask(seed: jax.Array, rate: float, b: int, h: int, lq: int, lk: int) -> jax.Array:
    """The kernels' keep mask as a (b, h, lq, lk) bool array, for tests and references."""
    counter = jnp.arange(h * lq * lk, dtype=jnp.uint32).reshape(1, h, lq, lk)
    seed0 = _batch_seed(seed[0], jnp.arange(b)).reshape(b, 1, 1, 1)
    return _keep(seed0, seed[1], counter, _threshold(rate))


def reference(q, k, v, key_mask=None, *, rate: float = 0.0, seed: jax.Array | None = None) -> jax.Array:
    """What the kernels compute, in XLA ops: the same masks, softmax over the unmasked keys, both
    products in q's dtype with float32 accumulation (MultiHeadAttention.attend's precision)."""
    b, lq, h, d = q.shape
    s = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) / math.sqrt(d)
    if key_mask is not None:
        s = jnp.where(key_mask[:, None, None, :], s, -jnp.inf)
    p = jax.nn.softmax(s, axis=-1)
    if rate > 0.0:
        p = jnp.where(dropout_mask(seed, rate, b, h, lq, k.shape[1]), p / (1.0 - rate), 0.0)
    out = jnp.einsum("bhqk,bkhd->bqhd", p.astype(q.dtype), v, preferred_element_type=jnp.float32)
    return out.astype(q.dtype)


def _program_keys(seed_ref, lq: int):
    """(first key word of this program's batch element, flat index of its head's row 0). Read
    at the kernel's top level, where Pallas's interpreter can substitute program ids (not
    inside a loop body)."""
    return _batch_seed(seed_ref[0], pl.program_id(1)), (pl.program_id(2) * lq).astype(jnp.uint32)


def _row_counters(head_offset, lk: int, rows):
    """Flat mask index of element (h, row, 0) for rows `rows` of the head at `head_offset`."""
    return (head_offset + rows.astype(jnp.uint32)) * np.uint32(lk)


def _tile_keep(seed0, seed1, row_counters, cols, rate: float, keys_first: bool = False):
    """Keep mask of one tile (None without dropout): rows' flat counters (`_row_counters`)
    plus the tile's column indices, the same in the forward and all backward kernels; rows ×
    columns, or columns × rows with `keys_first`."""
    if rate == 0.0:
        return None
    rows, cols = row_counters, cols.astype(jnp.uint32)
    counters = cols[:, None] + rows[None, :] if keys_first else rows[:, None] + cols[None, :]
    return _keep(seed0, seed1, counters, _threshold(rate))


def _scores(q, k, valid, scale):
    """Logits in log2 units, masked keys at a large negative value."""
    s = plgpu.dot(q, k.T) * (scale * _LOG2E)
    return jnp.where(valid[None, :], s, _MASKED)


def _forward_kernel(seed_ref, q_ref, k_ref, v_ref, valid_ref, o_ref, lse_ref, *,
                    scale, rate, lq, lk, inner):
    i = pl.program_id(0)
    bq, d = q_ref.shape
    q = q_ref[...]
    (seed0, head), seed1 = _program_keys(seed_ref, lq), seed_ref[1]
    row0 = _row_counters(head, lk, i * bq + jnp.arange(bq))

    def body(j, carry):
        o, m, norm = carry
        cols = pl.ds(j * inner, inner)
        k, v = k_ref[cols, :], v_ref[cols, :]
        s = _scores(q, k, valid_ref[cols] > 0, scale)
        m_new = jnp.maximum(m, s.max(axis=-1))
        correction = jnp.exp2(m - m_new)
        p = jnp.exp2(s - m_new[:, None])
        norm = norm * correction + p.sum(axis=-1)  # the normaliser sums the undropped weights
        keep = _tile_keep(seed0, seed1, row0, j * inner + jnp.arange(inner), rate)
        if keep is not None:
            p = jnp.where(keep, p, 0.0)
        o = o * correction[:, None] + plgpu.dot(p.astype(v.dtype), v)
        return o, m_new, norm

    init = (jnp.zeros((bq, d), jnp.float32), jnp.full((bq,), -jnp.inf, jnp.float32),
            jnp.zeros((bq,), jnp.float32))
    o, m, norm = jax.lax.fori_loop(0, k_ref.shape[0] // inner, body, init)
    o_ref[...] = (o * (1.0 / ((1.0 - rate) * norm))[:, None]).astype(o_ref.dtype)
    lse_ref[...] = m + jnp.log2(norm)


def _grad_terms(q, k, v, do, lse, delta, valid, keep, scale, rate):
    """(dropped weights, d logits) of one tile, recomputed from the saved log-sum-exp."""
    p = jnp.exp2(_scores(q, k, valid, scale) - lse[:, None])
    return _dropped_and_dlogits(p, plgpu.dot(do, v.T), delta[:, None], keep, scale, rate)


def _dropped_and_dlogits(p, dp, delta, keep, scale, rate):
    """(dropped weights, d logits) of a tile from its weights p, dP = dO·Vᵀ and delta (broadcast
    like them), in either orientation: ds = p (dP_dropped - delta) scale."""
    if keep is not None:
        dp = jnp.where(keep, dp * (1.0 / (1.0 - rate)), 0.0)
        return jnp.where(keep, p * (1.0 / (1.0 - rate)), 0.0), p * (dp - delta) * scale
    return p, p * (dp - delta) * scale


def _dkdv_kernel(seed_ref, q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, dk_ref, dv_ref, *,
                 scale, rate, lq, lk, inner, keys_first: bool = False):
    """dk and dv of one block of keys, looping over the queries. `keys_first` holds every tile
    keys × queries (the scores as k·qᵀ, as in Triton's fused-attention tutorial): dv and dk then
    take the weights and their gradient as the dots produce them instead of transposing
    (rows × inner) register tiles, and the loaded q and dO are the operands transposed."""
    j = pl.program_id(0)
    bk, d = k_ref.shape
    k, v = k_ref[...], v_ref[...]
    valid = valid_ref[...] > 0
    (seed0, head), seed1 = _program_keys(seed_ref, lq), seed_ref[1]
    cols = j * bk + jnp.arange(bk)

    def body(i, carry):
        dk, dv = carry
        rows = pl.ds(i * inner, inner)
        q, do, lse, delta = q_ref[rows, :], do_ref[rows, :], lse_ref[rows], delta_ref[rows]
        keep = _tile_keep(seed0, seed1, _row_counters(head, lk, i * inner + jnp.arange(inner)), cols, rate,
                          keys_first=keys_first)
        if keys_first:
            s = plgpu.dot(k, q, trans_b=True) * (scale * _LOG2E)  # (bk, inner), log2 units
            p = jnp.exp2(jnp.where(valid[:, None], s, _MASKED) - lse[None, :])
            p_dropped, ds = _dropped_and_dlogits(p, plgpu.dot(v, do, trans_b=True), delta[None, :], keep, scale, rate)
            p_dropped, ds = p_dropped.astype(do.dtype), ds.astype(q.dtype)
        else:  # queries × keys tiles, cast then transposed
            p_dropped, ds = _grad_terms(q, k, v, do, lse, delta, valid, keep, scale, rate)
            p_dropped, ds = p_dropped.astype(do.dtype).T, ds.astype(q.dtype).T
        dv = dv + plgpu.dot(p_dropped, do)
        dk = dk + plgpu.dot(ds, q)
        return dk, dv

    zeros = jnp.zeros((bk, d), jnp.float32)
    dk, dv = jax.lax.fori_loop(0, q_ref.shape[0] // inner, body, (zeros, zeros))
    dk_ref[...] = dk.astype(dk_ref.dtype)
    dv_ref[...] = dv.astype(dv_ref.dtype)


_dkdv_kernel_keys_first = functools.partial(_dkdv_kernel, keys_first=True)


# Per dtype, the queries from which the keys-first dk/dv kernel is used (H100s, bench/RESULTS.md):
# alone it was 5-14 % faster over the encoder's 902 tokens in float32 on two machines (bf16 0-11 %),
# and on the shorter shapes faster on one machine, slower on the other; from 512 queries on, the
# float32 train step gains 1.5-2 %, the bf16 one nothing (0.5-0.9 % slower, inside the spread),
# so bf16 keeps the other kernel.
KEYS_FIRST_MIN_QUERIES = {jnp.dtype(jnp.float32): 512}


def _dkdv_by_length(*refs, **static):
    """`_dkdv_kernel_keys_first` over long query sequences, else `_dkdv_kernel` (refs[1] is q, the
    whole padded query sequence of the program's head)."""
    q = refs[1]
    long = q.shape[0] >= KEYS_FIRST_MIN_QUERIES.get(jnp.dtype(q.dtype), math.inf)
    return (_dkdv_kernel_keys_first if long else _dkdv_kernel)(*refs, **static)


# The kernel that computes dk and dv (bench/train_variants.py's dkdv_* variants swap it).
BACKWARD = {"dkdv": _dkdv_by_length}


def _dq_kernel(seed_ref, q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, dq_ref, *,
               scale, rate, lq, lk, inner):
    i = pl.program_id(0)
    bq, d = q_ref.shape
    q, do, lse, delta = q_ref[...], do_ref[...], lse_ref[...], delta_ref[...]
    (seed0, head), seed1 = _program_keys(seed_ref, lq), seed_ref[1]
    row0 = _row_counters(head, lk, i * bq + jnp.arange(bq))

    def body(j, dq):
        cols = pl.ds(j * inner, inner)
        k, v = k_ref[cols, :], v_ref[cols, :]
        keep = _tile_keep(seed0, seed1, row0, j * inner + jnp.arange(inner), rate)
        _, ds = _grad_terms(q, k, v, do, lse, delta, valid_ref[cols] > 0, keep, scale, rate)
        return dq + plgpu.dot(ds.astype(k.dtype), k)

    dq = jax.lax.fori_loop(0, k_ref.shape[0] // inner, body, jnp.zeros((bq, d), jnp.float32))
    dq_ref[...] = dq.astype(dq_ref.dtype)


def _call(kernel, grid, in_specs, out_specs, out_shape, interpret, name, tiling: Tiling, **static):
    return pl.pallas_call(
        functools.partial(kernel, inner=tiling.inner, **static), grid=grid, in_specs=in_specs,
        out_specs=out_specs, out_shape=out_shape, interpret=interpret, name=name,
        compiler_params=plgpu.CompilerParams(num_warps=tiling.warps, num_stages=tiling.stages),
    )


def _seq_spec(rows: int | None, n: int, d: int):
    """(B, L, H, d) arrays: a block of `rows` (all `n` if None) for program (blk, b, h)."""
    if rows is None:
        return pl.BlockSpec((None, n, None, d), lambda blk, b, h: (b, 0, h, 0))
    return pl.BlockSpec((None, rows, None, d), lambda blk, b, h: (b, blk, h, 0))


def _row_spec(rows: int | None, n: int):
    """(B, H, L) per-row statistics (log-sum-exp, delta)."""
    if rows is None:
        return pl.BlockSpec((None, None, n), lambda blk, b, h: (b, h, 0))
    return pl.BlockSpec((None, None, rows), lambda blk, b, h: (b, h, blk))


def _valid_spec(rows: int | None, n: int):
    if rows is None:
        return pl.BlockSpec((None, n), lambda blk, b, h: (b, 0))
    return pl.BlockSpec((None, rows), lambda blk, b, h: (b, blk))


_SEED_SPEC = pl.BlockSpec((2,), lambda blk, b, h: (0,))


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7, 8, 9, 10))
def _attention(q, k, v, valid, seed, scale, rate, lq, lk, interpret, tiling):
    return _forward(q, k, v, valid, seed, scale, rate, lq, lk, interpret, tiling)[0]


def _forward(q, k, v, valid, seed, scale, rate, lq, lk, interpret, tiling):
    b, lq_pad, h, d = q.shape
    lk_pad = k.shape[1]
    static = dict(scale=scale, rate=rate, lq=lq, lk=lk)
    rows = tiling.rows
    o, lse = _call(
        _forward_kernel, (lq_pad // rows, b, h),
        [_SEED_SPEC, _seq_spec(rows, lq_pad, d), _seq_spec(None, lk_pad, d), _seq_spec(None, lk_pad, d),
         _valid_spec(None, lk_pad)],
        [_seq_spec(rows, lq_pad, d), _row_spec(rows, lq_pad)],
        [jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct((b, h, lq_pad), jnp.float32)],
        interpret, "act_attention_forward", tiling, **static,
    )(seed, q, k, v, valid)
    return o, lse


def _attention_fwd(q, k, v, valid, seed, scale, rate, lq, lk, interpret, tiling):
    o, lse = _forward(q, k, v, valid, seed, scale, rate, lq, lk, interpret, tiling)
    return o, (q, k, v, valid, seed, o, lse)


def _attention_bwd(scale, rate, lq, lk, interpret, tiling, residuals, do):
    q, k, v, valid, seed, o, lse = residuals
    b, lq_pad, h, d = q.shape
    lk_pad = k.shape[1]
    # rowsum(dO * O) = sum_j P_ij dP_ij also with dropout (FlashAttention-2 §3.1.2 / Dao 2022 eq. 4)
    delta = jnp.einsum("blhd,blhd->bhl", do.astype(jnp.float32), o.astype(jnp.float32))
    do = do.astype(q.dtype)
    static = dict(scale=scale, rate=rate, lq=lq, lk=lk)
    rows = tiling.rows
    dk, dv = _call(
        BACKWARD["dkdv"], (lk_pad // rows, b, h),
        [_SEED_SPEC, _seq_spec(None, lq_pad, d), _seq_spec(rows, lk_pad, d), _seq_spec(rows, lk_pad, d),
         _valid_spec(rows, lk_pad), _seq_spec(None, lq_pad, d), _row_spec(None, lq_pad), _row_spec(None, lq_pad)],
        [_seq_spec(rows, lk_pad, d), _seq_spec(rows, lk_pad, d)],
        [jax.ShapeDtypeStruct(k.shape, k.dtype), jax.ShapeDtypeStruct(v.shape, v.dtype)],
        interpret, "act_attention_dkdv", tiling, **static,
    )(seed, q, k, v, valid, do, lse, delta)
    dq = _call(
        _dq_kernel, (lq_pad // rows, b, h),
        [_SEED_SPEC, _seq_spec(rows, lq_pad, d), _seq_spec(None, lk_pad, d), _seq_spec(None, lk_pad, d),
         _valid_spec(None, lk_pad), _seq_spec(rows, lq_pad, d), _row_spec(rows, lq_pad), _row_spec(rows, lq_pad)],
        _seq_spec(rows, lq_pad, d),
        jax.ShapeDtypeStruct(q.shape, q.dtype),
        interpret, "act_attention_dq", tiling, **static,
    )(seed, q, k, v, valid, do, lse, delta)
    return dq, dk, dv, None, None


_attention.defvjp(_attention_fwd, _attention_bwd)


def supported(head_dim: int) -> bool:
    """Whether the kernels take this head size: Triton tiles want a power of two, ≥ 16 for its dots."""
    return head_dim >= 16 and head_dim & (head_dim - 1) == 0


def attention(q, k, v, key_mask=None, *, rate: float = 0.0, seed: jax.Array | None = None,
              interpret: bool | None = None, tiling: Tiling | None = None) -> jax.Array:
    """softmax(q k^T / sqrt(d)) v per head with dropout `rate` on the weights, one fused pass.

    q (B, Lq, H, d), k / v (B, Lk, H, d) in one dtype; key_mask (B, Lk) True = attend; seed the
    uint32[2] of `seed_words` (needed when rate > 0). Returns (B, Lq, H, d) in q's dtype.
    `interpret` runs the kernels in Pallas's interpreter (slow, any backend: tests); None = only
    where the default backend is not a GPU. `tiling` None = `default_tiling(q.dtype)`.
    """
    b, lq, h, d = q.shape
    lk = k.shape[1]
    if not supported(d):
        raise ValueError(f"flash attention needs a power-of-two head size >= 16, got {d}")
    if rate > 0.0 and seed is None:
        raise ValueError("flash attention with dropout needs the call's seed words (seed_words(key))")
    if h * lq * lk >= 2**32:  # the uint32 counters of one batch element would wrap
        raise ValueError(f"flash attention: {h} heads x {lq} x {lk} weights exceed 2**32 per batch element")
    seed = jnp.zeros((2,), jnp.uint32) if seed is None else seed.astype(jnp.uint32)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    tiling = default_tiling(q.dtype) if tiling is None else tiling
    if not all(n >= 16 and n & (n - 1) == 0 for n in (tiling.rows, tiling.inner)):
        raise ValueError(f"flash attention tiles need powers of two >= 16 rows, got {tiling}")
    block = max(tiling.rows, tiling.inner)
    lq_pad, lk_pad = -(-lq // block) * block, -(-lk // block) * block
    valid = jnp.arange(lk_pad) < lk
    valid = jnp.broadcast_to(valid, (b, lk_pad))
    if key_mask is not None:
        valid = valid & jnp.pad(key_mask.astype(bool), ((0, 0), (0, lk_pad - lk)))

    def pad(x, n):
        return jnp.pad(x, ((0, 0), (0, n - x.shape[1]), (0, 0), (0, 0)))

    out = _attention(pad(q, lq_pad), pad(k, lk_pad), pad(v, lk_pad), valid.astype(jnp.int32), seed,
                     1.0 / math.sqrt(d), float(rate), lq, lk, interpret, tiling)
    return out[:, :lq]
