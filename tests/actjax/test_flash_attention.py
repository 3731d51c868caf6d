"""The Pallas attention kernels (run by Pallas's interpreter here) against the attention they fuse."""

import types
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from actjax.model import flash_attention as fa
from actjax.model import transformer


def _inputs(b=2, lq=70, lk=90, h=2, d=16, masked=True, seed=0):
    ks = jax.random.split(jax.random.key(seed), 5)
    q, k, v = (jax.random.normal(kk, (b, n, h, d)) for kk, n in zip(ks[:3], (lq, lk, lk), strict=True))
    mask = (jnp.arange(lk)[None, :] < jax.random.randint(ks[3], (b, 1), 1, lk + 1)) if masked else None
    return q, k, v, mask, fa.seed_words(ks[4])


def _value_and_grads(f, q, k, v):
    w = jax.random.normal(jax.random.key(7), q.shape)
    return jax.value_and_grad(lambda q, k, v: (f(q, k, v) * w).sum(), argnums=(0, 1, 2))(q, k, v)


@pytest.mark.parametrize("dkdv", [fa._dkdv_kernel, fa._dkdv_kernel_keys_first])  # (BACKWARD picks by length)
@pytest.mark.parametrize(("rate", "tiling"), [(0.0, None), (0.3, None), (0.3, fa.Tiling(32, 16, 8, 3))])
def test_kernels_match_the_same_masked_dropped_softmax(rate, tiling, dkdv, monkeypatch):
    """Lengths that are no multiple of the tiles (70 queries on 90 keys), padded keys masked per
    batch row, dropout on, the default tiling or programs and loop steps of other sizes, either
    dk/dv kernel: output and all three gradients are XLA's to rounding."""
    monkeypatch.setitem(fa.BACKWARD, "dkdv", dkdv)
    q, k, v, mask, seed = _inputs()
    out = fa.attention(q, k, v, mask, rate=rate, seed=seed, interpret=True, tiling=tiling)
    ref = fa.reference(q, k, v, mask, rate=rate, seed=seed)
    np.testing.assert_allclose(out, ref, atol=2e-6)
    (lo, go), (lr, gr) = (_value_and_grads(lambda q, k, v, f=f: f(q, k, v, mask, rate=rate, seed=seed), q, k, v)
                          for f in (lambda *a, **kw: fa.attention(*a, **kw, interpret=True, tiling=tiling),
                                    fa.reference))
    np.testing.assert_allclose(lo, lr, rtol=1e-5)
    for a, r in zip(go, gr, strict=True):
        np.testing.assert_allclose(a, r, atol=2e-5 * float(jnp.abs(r).max()))


def test_long_query_sequences_take_the_keys_first_dkdv_kernel():
    """In float32, from KEYS_FIRST_MIN_QUERIES queries on (the encoder's 902 tokens), the default
    backward computes dk and dv keys × queries; the gradients are still XLA's."""
    calls, keys_first = [], fa._dkdv_kernel_keys_first

    def spy(*refs, **static):
        calls.append(refs[1].shape[0])
        return keys_first(*refs, **static)

    long = fa.KEYS_FIRST_MIN_QUERIES[jnp.dtype(jnp.float32)]
    q, k, v, mask, seed = _inputs(b=1, lq=long + 8, lk=20, h=1)
    with mock.patch.object(fa, "_dkdv_kernel_keys_first", spy):
        (_, got), (_, want) = (_value_and_grads(lambda q, k, v, f=f: f(q, k, v, mask, rate=0.3, seed=seed), q, k, v)
                               for f in (lambda *a, **kw: fa.attention(*a, **kw, interpret=True), fa.reference))
    assert calls and min(calls) >= long
    for a, r in zip(got, want, strict=True):
        np.testing.assert_allclose(a, r, atol=2e-5 * float(jnp.abs(r).max()))


def test_without_dropout_it_is_the_models_attention():
    """With no dropout the kernels compute MultiHeadAttention.attend, the default path."""
    q, k, v, mask, _ = _inputs(masked=True)
    xla = transformer.MultiHeadAttention.attend(types.SimpleNamespace(dropout_rate=0.1), q, k, v, mask, None)
    np.testing.assert_allclose(fa.attention(q, k, v, mask, interpret=True), xla, atol=2e-6)


def test_dropout_masks_keep_the_rate_and_change_with_the_key():
    rate, shape = 0.1, (4, 8, 100, 1000)
    a = fa.dropout_mask(fa.seed_words(jax.random.key(0)), rate, *shape)
    b = fa.dropout_mask(fa.seed_words(jax.random.key(1)), rate, *shape)
    n = a.size
    assert abs(float(1 - a.mean()) - rate) < 4 * np.sqrt(rate * (1 - rate) / n)  # 4 sigma
    both = float((~a & ~b).mean())  # independent masks drop the same weight with p rate**2
    assert abs(both - rate**2) < 4 * np.sqrt(rate**2 / n)
    # batch elements share counters but not keys: their masks are independent too
    across = float((~a[0] & ~a[1]).mean())
    assert abs(across - rate**2) < 4 * np.sqrt(rate**2 / a[0].size)
    # neighbouring weights are not correlated (a counter hash's usual failure)
    assert abs(float(jnp.corrcoef(a[..., 1:].ravel(), a[..., :-1].ravel())[0, 1])) < 0.01


def test_hash_keep_masks_any_shape_at_the_rate_and_changes_with_the_key():
    rate, shape = 0.1, (16, 902, 64)
    a, b = (fa.hash_keep(fa.seed_words(jax.random.key(i)), rate, shape) for i in (0, 1))
    assert a.shape == shape
    n = a.size
    assert abs(float(1 - a.mean()) - rate) < 4 * np.sqrt(rate * (1 - rate) / n)
    assert abs(float((~a & ~b).mean()) - rate**2) < 4 * np.sqrt(rate**2 / n)


def test_bad_calls_name_the_problem():
    q, k, v, _, _ = _inputs(d=24, masked=False)
    with pytest.raises(ValueError, match="power-of-two head size"):
        fa.attention(q, k, v)
    q, k, v, _, _ = _inputs(masked=False)
    with pytest.raises(ValueError, match="seed"):
        fa.attention(q, k, v, rate=0.1)
    with pytest.raises(ValueError, match="powers of two"):
        fa.attention(q, k, v, tiling=fa.Tiling(rows=48))
