"""ACT's attention forward + backward at the paper config's shapes, one implementation after another.

    python bench/attention_kernels.py --dtypes bfloat16 float32 --out bench/results/attention.jsonl

Implementations (each timed as jit(grad) of sum(attention(q, k, v) * w), median of --steps calls):
  xla           MultiHeadAttention.attend, the default: XLA's einsums and softmax, jax.random's
                dropout masks on the weights (rate 0.1)
  xla_nodrop    the same without dropout
  cudnn         jax.nn.dot_product_attention(implementation="cudnn"): no dropout; bf16, unmasked
  pallas        actjax.model.flash_attention with dropout 0.1 (its hash masks)
  pallas_nodrop the same kernels without dropout
Shapes (batch 16, 8 heads of 64): encoder self-attention over 902 tokens (3 cameras of 15×20
features + latent + state), decoder cross-attention (100 queries on 902), decoder
self-attention (100), CVAE encoder self-attention (102 tokens, padded actions masked).
Each pallas row also checks the kernels against XLA computing the same masked, dropped softmax in
float32 (`err`: the largest over dq, dk, dv of max |difference| / max |reference|; beside it
`xla err`, the same measure for XLA's ops with the same masks in the row's dtype: rounding alone).
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_throughput import append_row, machine  # noqa: E402

from actjax.model import flash_attention as fa  # noqa: E402
from actjax.model import transformer  # noqa: E402

RATE = 0.1  # ACT's dropout (act-implementations.md)
SHAPES = {  # name: (Lq, Lk, masked)
    "encoder": (902, 902, False),
    "cross": (100, 902, False),
    "decoder": (100, 100, False),
    "cvae": (102, 102, True),
}


def implementations(dtype):
    xla_self = types.SimpleNamespace(dropout_rate=RATE)

    def xla(q, k, v, mask, key):
        return transformer.MultiHeadAttention.attend(xla_self, q, k, v, mask, transformer.Keys(key))

    def xla_nodrop(q, k, v, mask, key):
        return transformer.MultiHeadAttention.attend(xla_self, q, k, v, mask, None)

    def cudnn(q, k, v, mask, key):
        return jax.nn.dot_product_attention(q, k, v, implementation="cudnn")

    def pallas(q, k, v, mask, key):
        return fa.attention(q, k, v, mask, rate=RATE, seed=fa.seed_words(key))

    def pallas_nodrop(q, k, v, mask, key):
        return fa.attention(q, k, v, mask)

    return {"xla": xla, "xla_nodrop": xla_nodrop, "cudnn": cudnn, "pallas": pallas,
            "pallas_nodrop": pallas_nodrop}


def reference(rate: float, dtype=jnp.float32):
    """The pallas kernels' function in XLA ops (same hash masks, softmax over unmasked keys) with
    inputs cast to `dtype`: float32 at full precision is the truth; the row's dtype at XLA's
    default precision is what rounding alone gives."""
    precision = "highest" if dtype == jnp.float32 else None

    def f(q, k, v, mask, key):
        q, k, v = (x.astype(dtype) for x in (q, k, v))
        with jax.default_matmul_precision(precision):
            return fa.reference(q, k, v, mask, rate=rate, seed=fa.seed_words(key))
    return f


def loss_and_grads(f):
    def loss(q, k, v, mask, key, w):
        return (f(q, k, v, mask, key).astype(jnp.float32) * w).sum()
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))


def time_call(fn, args, steps: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def relative_errors(got, want) -> list[float]:
    """Of dq, dk, dv (the loss, a sum of terms of both signs, can be near 0)."""
    got, want = jax.tree.leaves(got[1]), jax.tree.leaves(want[1])
    return [float(jnp.abs(g.astype(jnp.float32) - r).max() / jnp.abs(r).max()) for g, r in zip(got, want, strict=True)]


def errors(name: str, fn, call, dtype) -> dict:
    """The pallas row's errors against float32 (and, with dropout, XLA's in `dtype` beside them)."""
    rate = RATE if name == "pallas" else 0.0
    want = loss_and_grads(reference(rate))(*call)
    row = {"err_dq_dk_dv": relative_errors(fn(*call), want)}
    row["err"] = max(row["err_dq_dk_dv"])
    if rate > 0.0:
        row["err_xla_same_masks"] = max(relative_errors(loss_and_grads(reference(rate, dtype))(*call), want))
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dtypes", nargs="+", default=["bfloat16", "float32"])
    p.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    p.add_argument("--impls", nargs="+", default=["xla", "xla_nodrop", "cudnn", "pallas", "pallas_nodrop"])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", type=Path, default=Path("bench/results/attention_kernels.jsonl"))
    args = p.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"{machine()}, jax {jax.__version__}, batch {args.batch}, 8 heads of 64, dropout {RATE}", flush=True)
    print(f"{'shape':8s} {'dtype':9s} {'impl':14s} {'compile s':>9s} {'ms fwd+bwd':>10s} {'err':>9s} {'xla err':>9s}",
          flush=True)
    for dtype in args.dtypes:
        dt = jnp.dtype(dtype)
        impls = implementations(dt)
        for shape in args.shapes:
            lq, lk, masked = SHAPES[shape]
            ks = jax.random.split(jax.random.key(0), 6)
            q = jax.random.normal(ks[0], (args.batch, lq, 8, 64), dt)
            k = jax.random.normal(ks[1], (args.batch, lk, 8, 64), dt)
            v = jax.random.normal(ks[2], (args.batch, lk, 8, 64), dt)
            w = jax.random.normal(ks[3], (args.batch, lq, 8, 64), jnp.float32)
            mask = (jnp.arange(lk)[None, :] < jax.random.randint(ks[4], (args.batch, 1), 2, lk + 1)) if masked else None
            key = ks[5]
            call = (q, k, v, mask, key, w)
            for name in args.impls:
                row = {"machine": machine(), "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
                       "shape": shape, "lq": lq, "lk": lk, "masked": masked, "batch": args.batch,
                       "dtype": dtype, "impl": name}
                if name == "cudnn" and (masked or dt != jnp.bfloat16 or jax.default_backend() != "gpu"):
                    continue  # the fused cuDNN call wants bf16 without a mask (attend_fused's rule)
                try:
                    fn = loss_and_grads(impls[name])
                    t0 = time.perf_counter()
                    fn = fn.trace(*call).lower().compile()
                    row["compile_s"] = round(time.perf_counter() - t0, 2)
                    row["ms"] = round(time_call(fn, call, args.steps), 3)
                    if name.startswith("pallas"):
                        row.update(errors(name, fn, call, dt))
                except Exception as e:  # one failing kernel must not cost the call the others
                    row["error"] = f"{type(e).__name__}: {e}"[:1500]
                print(f"{shape:8s} {dtype:9s} {name:14s} {row.get('compile_s', float('nan')):9.1f} "
                      f"{row.get('ms', float('nan')):10.3f} {row.get('err', float('nan')):9.2e} "
                      f"{row.get('err_xla_same_masks', float('nan')):9.2e} "
                      f"{row.get('error', '')[:200]}", flush=True)
                append_row(args.out, row)


if __name__ == "__main__":
    main()
