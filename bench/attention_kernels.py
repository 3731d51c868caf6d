"""ACT's attention forward + backward at the paper config's shapes, one implementation after another.

    python bench/attention_kernels.py --dtypes bfloat16 float32 --out bench/results/attention.jsonl

Implementations (each timed as jit(grad) of sum(attention(q, k, v) * w), median of --steps calls):
  xla           MultiHeadAttention.attend, the default: XLA's einsums and softmax, jax.random's
                dropout masks on the weights (rate 0.1)
  xla_nodrop    the same without dropout
  cudnn         jax.nn.dot_product_attention(implementation="cudnn"): no dropout; bf16, unmasked
  pallas        actjax.model.flash_attention with dropout 0.1 (its hash masks)
  pallas_nodrop the same kernels without dropout
  pallas_kf     pallas with the dk/dv kernel that holds its tiles keys × queries
                (flash_attention._dkdv_kernel_keys_first) at every length
  pallas_qf     pallas with the queries × keys dk/dv kernel at every length (pallas takes the
                keys-first one in float32 from flash_attention.KEYS_FIRST_MIN_QUERIES queries on)
  pallas@R,I,W,S the pallas row with another tiling (flash_attention.Tiling: rows per program,
                rows per loop step, Triton warps, pipeline stages), one per --tilings entry:
    python bench/attention_kernels.py --shapes encoder --impls pallas --tilings 64,64,4,2 128,64,8,2
Shapes (batch 16, 8 heads of 64): encoder self-attention over 902 tokens (3 cameras of 15×20
features + latent + state), decoder cross-attention (100 queries on 902), decoder
self-attention (100), CVAE encoder self-attention (102 tokens, padded actions masked).
Each pallas row also checks the kernels against XLA computing the same masked, dropped softmax in
float32 (`err`: the largest over dq, dk, dv of max |difference| / max |reference|; beside it
`xla err`, the same measure for XLA's ops with the same masks in the row's dtype: rounding alone).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import types
from pathlib import Path
from unittest import mock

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


def implementations(dtype, tilings=()):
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

    def tiled(tiling):
        return lambda q, k, v, mask, key: fa.attention(q, k, v, mask, rate=RATE, seed=fa.seed_words(key),
                                                      tiling=tiling)

    return {"xla": xla, "xla_nodrop": xla_nodrop, "cudnn": cudnn, "pallas": pallas,
            "pallas_nodrop": pallas_nodrop, "pallas_kf": pallas, "pallas_qf": pallas,  # under KERNEL_SWAPS
            **{f"pallas@{','.join(map(str, t))}": tiled(t) for t in tilings}}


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


# Rows that are another impl's function traced with one of flash_attention's kernels swapped (the
# backward reads fa.BACKWARD when jit traces it).
KERNEL_SWAPS = {"pallas_kf": {"dkdv": fa._dkdv_kernel_keys_first}, "pallas_qf": {"dkdv": fa._dkdv_kernel}}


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


def errors(name: str, fn, call, dtype, cache: dict) -> dict:
    """The pallas row's errors against float32 (and, with dropout, XLA's in `dtype` beside them);
    `cache` keeps the references of this call's inputs for the next row."""
    rate = 0.0 if name == "pallas_nodrop" else RATE
    if rate not in cache:
        want = loss_and_grads(reference(rate))(*call)
        xla = max(relative_errors(loss_and_grads(reference(rate, dtype))(*call), want)) if rate > 0.0 else None
        cache[rate] = want, xla
    want, xla = cache[rate]
    row = {"err_dq_dk_dv": relative_errors(fn(*call), want)}
    row["err"] = max(row["err_dq_dk_dv"])
    if xla is not None:
        row["err_xla_same_masks"] = xla
    return row


def tiling_name(impl: str) -> str:
    """train_variants.py's name for a pallas row's tiling (pallas -> the default's)."""
    tiling = fa.Tiling.parse(impl.split("@")[1]) if "@" in impl else None
    return "tile" + "_".join(map(str, tiling or fa.Tiling()))


def write_best(rows: list[dict], folder: Path) -> None:
    """The fastest tiling with dropout per dtype (ms summed over the shapes timed), as
    folder/best_tiling_<dtype>.txt holding its train_variants name; rows with an error or
    an error above 2e-2 do not count."""
    totals: dict[tuple[str, str], float] = {}
    for r in rows:
        if r["impl"] == "pallas" or r["impl"].startswith("pallas@"):
            ok = "ms" in r and r.get("err", 1.0) < 2e-2
            key = (r["dtype"], r["impl"])
            totals[key] = totals.get(key, 0.0) + (r["ms"] if ok else math.inf)
    for dtype in {d for d, _ in totals}:
        impl, ms = min(((i, t) for (d, i), t in totals.items() if d == dtype), key=lambda it: it[1])
        if math.isfinite(ms):
            (folder / f"best_tiling_{dtype}.txt").write_text(tiling_name(impl) + "\n")
            print(f"fastest {dtype} tiling: {impl} ({ms:.3f} ms) -> {tiling_name(impl)}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dtypes", nargs="+", default=["bfloat16", "float32"])
    p.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    p.add_argument("--impls", nargs="+", default=["xla", "xla_nodrop", "cudnn", "pallas", "pallas_nodrop"])
    p.add_argument("--tilings", nargs="*", default=[], metavar="R,I,W,S",
                   help="also time the pallas row with these tilings (adds pallas@R,I,W,S impls)")
    p.add_argument("--best", type=Path, metavar="DIR",
                   help="write the fastest tiling with dropout per dtype to DIR/best_tiling_<dtype>.txt")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", type=Path, default=Path("bench/results/attention_kernels.jsonl"))
    args = p.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"{machine()}, jax {jax.__version__}, batch {args.batch}, 8 heads of 64, dropout {RATE}", flush=True)
    print(f"{'shape':8s} {'dtype':9s} {'impl':18s} {'compile s':>9s} {'ms fwd+bwd':>10s} {'err':>9s} {'xla err':>9s}",
          flush=True)
    rows = []
    for dtype in args.dtypes:
        dt = jnp.dtype(dtype)
        tilings = [fa.Tiling.parse(t) for t in args.tilings]
        impls = implementations(dt, tilings)
        names = args.impls + [n for n in impls if n.startswith("pallas@")]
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
            references: dict = {}
            for name in names:
                row = {"machine": machine(), "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
                       "shape": shape, "lq": lq, "lk": lk, "masked": masked, "batch": args.batch,
                       "dtype": dtype, "impl": name}
                if name == "cudnn" and (masked or dt != jnp.bfloat16 or jax.default_backend() != "gpu"):
                    continue  # the fused cuDNN call wants bf16 without a mask (attend_fused's rule)
                try:
                    fn = loss_and_grads(impls[name])
                    t0 = time.perf_counter()
                    with mock.patch.dict(fa.BACKWARD, KERNEL_SWAPS.get(name, {})):
                        fn = fn.trace(*call).lower().compile()
                    row["compile_s"] = round(time.perf_counter() - t0, 2)
                    row["ms"] = round(time_call(fn, call, args.steps), 3)
                    if name.startswith("pallas"):
                        row.update(errors(name, fn, call, dt, references))
                except Exception as e:  # one failing kernel must not cost the call the others
                    row["error"] = f"{type(e).__name__}: {e}"[:1500]
                print(f"{shape:8s} {dtype:9s} {name:18s} {row.get('compile_s', float('nan')):9.1f} "
                      f"{row.get('ms', float('nan')):10.3f} {row.get('err', float('nan')):9.2e} "
                      f"{row.get('err_xla_same_masks', float('nan')):9.2e} "
                      f"{row.get('error', '')[:200]}", flush=True)
                append_row(args.out, row)
                rows.append(row)
    if args.best:
        args.best.mkdir(parents=True, exist_ok=True)
        write_best(rows, args.best)


if __name__ == "__main__":
    main()
