"""Candidate speed-ups of the GPU train step, timed one after another in one process, with MFU.

    python bench/train_variants.py --variants baseline maxpool_vjp s2d_conv1 --batch 16 --dtype bfloat16

Each variant changes one implementation detail of the same function and is compiled and timed on
its own: median wall time of `--steps` steps (each synchronised) after 2 warm-up steps, and the
mean of the same number of steps issued back to back (what a training loop gets). XLA caches its
conv autotuning per shape within the process, so variants after the first compile faster (the
paper-config step compiles ≈ 100 s on an H100 and ≈ 60 s on an H200 the first time, ≈ 60 % of
that after). Variants (join with + to combine, e.g. maxpool_vjp+s2d_conv1):
  baseline          the code as it is
  maxpool_vjp       the stem's max-pool gradient from an equality mask (custom VJP,
                    resnet.max_pool_3x3_s2_mask_grad) instead of XLA's select-and-scatter; the
                    same gradient bit for bit, ties included (tests/actjax/test_model.py)
  s2d_conv1         conv1 (7x7, stride 2, 3 channels) as a 4x4 stride-1 conv on the 2x2
                    space-to-depth image (12 channels, resnet.conv1_space_to_depth): the same
                    sums, a tensor-core friendlier shape
  pool_first        the stem's frozen BN and ReLU after the max-pool (resnet.norm_relu_then_pool:
                    a per-channel monotone map commutes with max, as min where the scale is
                    negative): the same output, a quarter of the elements; the same gradient but
                    where two window elements round to one normalised value. Measured no gain
                    on an H100
  sdpa              the config option model.attention "cudnn": attention through
                    jax.nn.dot_product_attention, cuDNN's fused kernel where it applies (bf16,
                    unmasked), XLA's otherwise (MultiHeadAttention.attend_fused). NOT exact in
                    training: no dropout on the attention weights (the fused call takes no
                    per-step key); residual and FFN dropout unchanged
  bf16_params       the config option train.bf16_params: bf16 kernels in the train state, float32
                    master weights in the optimizer (precision.bf16_kernels,
                    precision.master_weights); bfloat16 only. The same forward as the default's
                    in-step cast; gradients leave the step in bf16
  strided_maxpool   max-pool as 9 strided maxima (the CPU path); measured slower on the H200
  fold_bn           frozen BatchNorm folded into the conv kernel; measured slower on the H200
  flash             the config option model.attention "flash": actjax.model.flash_attention's
                    Pallas kernels (Triton), fused like sdpa's, with the attention-weight dropout
                    kept (hash masks: the same keep probability, not the default's draws)
  lerobot_arch      LeRobot's own architecture: one decoder layer (LeRobot's n_decoder_layers=1,
                    the original ACT's effective depth), where the paper config runs 7. Another
                    model, not a speed-up: the like-for-like row beside reference_lerobot.py;
                    its MFU counts its own FLOPs
  tileR_I_W_S       flash attention's kernels cut another way (flash_attention.Tiling(R, I, W, S):
                    rows per program, rows per loop step, Triton warps, stages), for both dtypes;
                    with flash, e.g. lerobot_arch+flash+tile128_64_8_2. The same sums in
                    another order
  dkdv_keys_first   with flash: the dk/dv kernel that holds every tile keys × queries
                    (flash_attention._dkdv_kernel_keys_first: no transposed register tiles) at
                    every length; flash's default takes it in float32 from 512 queries on (the
                    encoder's 902; alone it was slower for the decoder's 100 on one H100; bf16 steps gained
                    nothing). The same sums
  dkdv_queries_first with flash: the queries × keys dk/dv kernel at every length (flash's
                    default before 2026-12-25). The same sums
  rbg               dropout bits from XLA's RngBitGenerator (`jax_default_prng_impl=rbg`)
                    instead of threefry
Dropout on the CPU (the small sim configs: --config foam_stop_act_o_tau --batch 32 --dtype float32);
the first three give the same masks, so the same loss:
  bernoulli_dropout the previous dropout: jax.random.bernoulli and jax.random.fold_in, which jax
                    lowers on the CPU to rolled while loops (5 passes over each mask)
  fused_every_use   the unrolled threefry (actjax.model.dropout) without the exp that stops XLA
                    from re-hashing a mask inside each fusion that reads it
  hash_dropout      the config option model.dropout_masks "hash": every dropout mask from flash
                    attention's 16-operation hash (flash_attention.hash_keep) instead of threefry,
                    recomputed inside each fusion that reads it, never written to memory. The
                    same keep probability, other masks (like flash's)
  no_dropout        dropout off: what dropout costs at most (another loss)
MFU = model FLOPs / pipelined step time / the card's dense peak (`card_peaks`; float32 against both
its non-tensor and its TF32 peak). Model FLOPs are those of the model the variant trains (`model_of`:
the baseline's, or lerobot_arch's for lerobot_arch+flash; the variant's own when that did not run
in the process) two ways: XLA's cost analysis of the compiled step (`mfu_*`, counts elementwise ops
and converts too) and the dots/convs of the traced step (`mfu_matmul_*`, `matmul_flops`). A variant that fails
to trace or compile (e.g. cuDNN refusing a shape) is recorded with its error and the run goes on.
Writes one JSON line per variant to --out as soon as it is measured.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from unittest import mock

import jax
import numpy as np
from jax.extend import core as jcore

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_throughput import append_row, build_step, machine  # noqa: E402

from actjax import train_state  # noqa: E402
from actjax.model import dropout, flash_attention, resnet, transformer  # noqa: E402

# Dense (no sparsity) peaks in TFLOP/s from NVIDIA's data sheets: bf16 tensor cores, TF32 tensor
# cores (what XLA uses for float32 dots and convs on these cards by default) and float32 without
# tensor cores. The H200 has the H100 SXM's compute.
_PEAKS = (  # (substring of device_kind, peaks), first match wins
    ("H200", {"bfloat16": 989.4, "tf32": 494.7, "float32": 66.9}),
    ("H100 PCIe", {"bfloat16": 756.5, "tf32": 378.0, "float32": 51.2}),
    ("H100 NVL", {"bfloat16": 835.5, "tf32": 417.6, "float32": 59.8}),
    ("H100", {"bfloat16": 989.4, "tf32": 494.7, "float32": 66.9}),  # SXM ("H100 80GB HBM3")
    ("A100", {"bfloat16": 312.0, "tf32": 156.0, "float32": 19.5}),
)


def card_peaks(device_kind: str) -> dict[str, float] | None:
    """The card's dense peaks in TFLOP/s by kind of arithmetic, or None for a card not listed."""
    return next((peaks for name, peaks in _PEAKS if name in device_kind), None)


def compiled_flops(compiled) -> float | None:
    """FLOPs of one call of a compiled executable by XLA's cost analysis (None where it has none)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):  # older jax: one dict per computation
        cost = cost[0] if cost else None
    flops = (cost or {}).get("flops")
    return float(flops) if flops and flops > 0 else None


def _valid_pairs(n_in, n_k, n_out, stride, pad_lo, lhs_dil, rhs_dil) -> int:
    """(output, kernel tap) pairs of one spatial dim of a conv that read a real input element
    (not padding, not a hole of the input dilation that a strided conv's input gradient has)."""
    span = (n_in - 1) * lhs_dil + 1
    return sum(0 <= (i := o * stride + t * rhs_dil - pad_lo) < span and i % lhs_dil == 0
               for o in range(n_out) for t in range(n_k))


def _eqn_flops(e) -> int:
    if e.primitive.name == "dot_general":
        (lc, rc), (lb, rb) = e.params["dimension_numbers"]
        ls, rs = e.invars[0].aval.shape, e.invars[1].aval.shape
        lfree = math.prod(s for d, s in enumerate(ls) if d not in (*lc, *lb))
        rfree = math.prod(s for d, s in enumerate(rs) if d not in (*rc, *rb))
        return 2 * math.prod(ls[d] for d in (*lb, *lc)) * lfree * rfree
    if e.primitive.name == "conv_general_dilated":
        dn, p = e.params["dimension_numbers"], e.params
        ls, rs, out = e.invars[0].aval.shape, e.invars[1].aval.shape, e.outvars[0].aval.shape
        pairs = math.prod(
            _valid_pairs(ls[ld], rs[rd], out[od], p["window_strides"][j], p["padding"][j][0],
                         p["lhs_dilation"][j], p["rhs_dilation"][j])
            for j, (ld, rd, od) in enumerate(zip(dn.lhs_spec[2:], dn.rhs_spec[2:], dn.out_spec[2:], strict=True)))
        return 2 * out[dn.out_spec[0]] * out[dn.out_spec[1]] * rs[dn.rhs_spec[1]] * pairs
    return 0


def matmul_flops(jaxpr) -> int:
    """FLOPs of the dots and convolutions in a jaxpr (2 per multiply-add, the forward and backward
    that a traced train step spells out), the usual numerator of MFU; XLA's cost analysis also
    counts every elementwise op and dtype convert."""
    total = 0
    for e in jaxpr.eqns:
        subs = [x for v in e.params.values() for x in (v if isinstance(v, list | tuple) else (v,))
                if isinstance(x, jcore.ClosedJaxpr | jcore.Jaxpr)]
        inner = [matmul_flops(x.jaxpr if isinstance(x, jcore.ClosedJaxpr) else x) for x in subs]
        total += _eqn_flops(e) + (max(inner, default=0) if e.primitive.name == "cond"
                                  else sum(inner) * e.params.get("length", 1))
    return total


def mfu(flops: float | None, seconds: float, dtype: str, device_kind: str, tag: str = "") -> dict:
    """Achieved TFLOP/s and its share of the card's peak: bf16 against the bf16 tensor peak; float32
    against the fp32 peak without tensor cores and against TF32 (XLA's default path on the GPU)."""
    peaks = card_peaks(device_kind)
    tflops = flops / seconds / 1e12 if flops else None
    out = {f"tflop_per_s{tag}": round(tflops, 1) if tflops else None}
    for kind in ("bfloat16",) if dtype == "bfloat16" else ("float32", "tf32"):
        out[f"mfu{tag}_{kind}"] = round(tflops / peaks[kind], 4) if tflops and peaks else None
    return out


# ----------------------------------------------------------------------------------------------
# variants: a patch (context manager) active while the step is traced, or config field overrides
# (the candidates that became config options)


def strided_maxpool():
    return mock.patch.object(resnet.ResNet18, "pool", lambda self, x: resnet.max_pool_3x3_s2(x))


def maxpool_vjp():
    return mock.patch.object(resnet.ResNet18, "pool", lambda self, x: resnet.max_pool_3x3_s2_mask_grad(x))


def _conv_folded(conv, bn, x, stride, pad, matmul_dtype):
    scale = bn.weight[...] * jax.lax.rsqrt(bn.running_var[...] + resnet.BN_EPS)
    shift = bn.bias[...] - bn.running_mean[...] * scale
    kernel = conv.kernel[...] * scale
    if matmul_dtype is not None and resnet.uses_matmul_conv(kernel.shape[-2]):
        y = resnet.conv_as_matmuls(x, kernel, stride, pad, matmul_dtype).astype(x.dtype)
    else:
        dt = conv.dtype or x.dtype
        y = jax.lax.conv_general_dilated(
            x.astype(dt), kernel.astype(dt), (stride, stride), ((pad, pad), (pad, pad)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + shift.astype(y.dtype)


def _folded_block(self, x):
    y = jax.nn.relu(_conv_folded(self.conv1, self.bn1, x, self.stride, 1, self.matmul_dtype))
    y = _conv_folded(self.conv2, self.bn2, y, 1, 1, self.matmul_dtype)
    if self.downsample is not None:
        conv, bn = self.downsample
        x = _conv_folded(conv, bn, x, self.stride, 0, self.matmul_dtype)
    return jax.nn.relu(y + x)


def _folded_stem(self, x):
    return jax.nn.relu(_conv_folded(self.conv1, self.bn1, x.astype(self.dtype), 2, 3, None))


def fold_bn():
    stack = contextlib.ExitStack()
    stack.enter_context(mock.patch.object(resnet.BasicBlock, "__call__", _folded_block))
    stack.enter_context(mock.patch.object(resnet.ResNet18, "stem", _folded_stem))
    return stack


def s2d_stem_conv(self, x):
    """ResNet18.stem_conv as the space-to-depth conv."""
    x = x.astype(self.dtype)
    return resnet.conv1_space_to_depth(x, self.conv1.kernel[...], self.conv1.dtype or x.dtype)


def s2d_conv1():
    return mock.patch.object(resnet.ResNet18, "stem_conv", s2d_stem_conv)


def _pool_first_stem(self, x):
    if not isinstance(self.bn1, resnet.FrozenBatchNorm):  # GroupNorm's statistics need every element
        return self.pool(self.stem(x))
    return resnet.norm_relu_then_pool(self.stem_conv(x), self.bn1, self.pool)


def pool_first():
    return mock.patch.object(resnet.ResNet18, "stem_pooled", _pool_first_stem)


@contextlib.contextmanager
def rbg():
    saved = jax.config.jax_default_prng_impl
    jax.config.update("jax_default_prng_impl", "rbg")
    try:
        yield
    finally:
        jax.config.update("jax_default_prng_impl", saved)


def _bernoulli_dropout(x, rate, keys):
    if keys is None or rate == 0.0:
        return x
    keep = jax.random.bernoulli(jax.random.fold_in(keys.key, keys.count + 1), 1.0 - rate, x.shape)
    keys.count += 1
    return jax.numpy.where(keep, x / (1.0 - rate), jax.numpy.zeros((), x.dtype)).astype(x.dtype)


def bernoulli_dropout():
    return mock.patch.object(transformer, "dropout", _bernoulli_dropout)


def fused_every_use():
    return mock.patch.object(transformer, "dropout_keep",
                             lambda key, p, shape: dropout.keep_mask(key, p, shape).astype(np.float32))


def dkdv_keys_first():
    return mock.patch.dict(flash_attention.BACKWARD, {"dkdv": flash_attention._dkdv_kernel_keys_first})


def dkdv_queries_first():
    return mock.patch.dict(flash_attention.BACKWARD, {"dkdv": flash_attention._dkdv_kernel})


def no_dropout():
    return mock.patch.object(transformer, "dropout", lambda x, rate, keys: x)


@dataclasses.dataclass(frozen=True)
class Variant:
    patch: Callable[[], contextlib.AbstractContextManager]
    exact: bool  # the same loss and gradients as the default, up to rounding
    dtypes: tuple[str, ...] = ("float32", "bfloat16")
    # config field overrides: a variant that is a config option sets it instead of patching
    model: dict = dataclasses.field(default_factory=dict)
    train: dict = dataclasses.field(default_factory=dict)
    own_flops: bool = False  # another model: MFU from its own FLOPs, not the baseline's


VARIANTS = {
    "baseline": Variant(contextlib.nullcontext, True),
    "maxpool_vjp": Variant(maxpool_vjp, True),
    "s2d_conv1": Variant(s2d_conv1, True),
    "pool_first": Variant(pool_first, True),
    "sdpa": Variant(contextlib.nullcontext, False, model={"attention": "cudnn"}),
    "bf16_params": Variant(contextlib.nullcontext, True, dtypes=("bfloat16",), train={"bf16_params": True}),
    "strided_maxpool": Variant(strided_maxpool, True),
    "fold_bn": Variant(fold_bn, True),
    "flash": Variant(contextlib.nullcontext, False, model={"attention": "flash"}),
    "lerobot_arch": Variant(contextlib.nullcontext, False, model={"n_decoder_layers": 1}, own_flops=True),
    "dkdv_keys_first": Variant(dkdv_keys_first, True),
    "dkdv_queries_first": Variant(dkdv_queries_first, True),
    "rbg": Variant(rbg, False),
    "bernoulli_dropout": Variant(bernoulli_dropout, True),  # the same masks as the default
    "fused_every_use": Variant(fused_every_use, True),
    "hash_dropout": Variant(contextlib.nullcontext, False, model={"dropout_masks": "hash"}),
    "no_dropout": Variant(no_dropout, False),
}


def variant(part: str) -> Variant:
    """VARIANTS[part], or the flash tiling that `tileR_I_W_S` names (KeyError if neither)."""
    if part.startswith("tile") and part not in VARIANTS:
        try:
            tiling = flash_attention.Tiling.parse(part.removeprefix("tile"))
        except ValueError:
            raise KeyError(part) from None
        return Variant(lambda: mock.patch.dict(flash_attention.TILINGS, dict.fromkeys(flash_attention.TILINGS, tiling)),
                       True)
    return VARIANTS[part]


def check_variant(name: str, dtype: str) -> str | None:
    """Why `name` (parts joined by +) cannot run in `dtype`, or None."""
    for part in name.split("+"):
        try:
            v = variant(part)
        except KeyError:
            return f"unknown variant {part!r}; choose from {', '.join(VARIANTS)}, tileR_I_W_S"
        if dtype not in v.dtypes:
            return f"variant {part!r} needs --dtype {' or '.join(v.dtypes)}"
    return None


@contextlib.contextmanager
def variant_step(name: str, config: str, batch: int, dtype: str):
    """(step function, key, state, batch) of variant `name`, its patches active until exit (trace
    and compile inside)."""
    parts = [variant(p) for p in name.split("+")]
    with contextlib.ExitStack() as stack:
        for v in parts:
            stack.enter_context(v.patch())
        train_state.compiled_steps.cache_clear()  # a fresh trace under the patched code
        model = {k: x for v in parts for k, x in v.model.items()}
        train = {k: x for v in parts for k, x in v.train.items()}
        yield build_step(config, batch, dtype, model, train)


def _dot_flops(traced) -> int | None:
    try:
        return matmul_flops(traced.jaxpr.jaxpr)
    except Exception as e:  # a jaxpr this walker does not know costs the figure, not the run
        print(f"(no dot/conv FLOP count: {type(e).__name__}: {e})", flush=True)
        return None


def traced_dot_flops(name: str, config: str, batch: int, dtype: str) -> int | None:
    """The dots and convolutions of variant `name`'s step, traced only (seconds, no compile)."""
    with variant_step(name, config, batch, dtype) as (step_fn, key, state, data):
        return _dot_flops(step_fn.trace(key, state, data))


def build_variant(name: str, config: str, batch: int, dtype: str):
    """(compiled step, key, state, batch, compile seconds, dot/conv FLOPs) for variant `name`."""
    with variant_step(name, config, batch, dtype) as (step_fn, key, state, data):
        t0 = time.perf_counter()
        traced = step_fn.trace(key, state, data)
        step = traced.lower().compile()
        compile_s = time.perf_counter() - t0
    return step, key, state, data, compile_s, _dot_flops(traced)


def time_variant(name: str, config: str, batch: int, dtype: str, steps: int) -> dict:
    step, key, state, data, compile_s, dot_flops = build_variant(name, config, batch, dtype)
    state, metrics = step(key, state, data)
    first = {k: float(metrics[k]) for k in ("loss", "grad_norm")}  # same start for every variant
    state, metrics = step(key, state, data)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        state, metrics = step(key, state, data)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = step(key, state, data)
    jax.block_until_ready((state, metrics))
    pipelined_s = (time.perf_counter() - t0) / steps
    loss = float(metrics["loss"])
    if not np.isfinite(loss):
        raise FloatingPointError(f"{name}: non-finite loss {loss}")
    ms = 1e3 * float(np.median(times))
    return {"variant": name, "exact": all(variant(p).exact for p in name.split("+")),
            "machine": machine(), "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
            "config": config, "batch": batch, "dtype": dtype,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "compile_s": round(compile_s, 1),
            "ms_per_step": round(ms, 2), "ms_p90": round(1e3 * float(np.percentile(times, 90)), 2),
            "ms_per_step_pipelined": round(1e3 * pipelined_s, 2),
            "samples_per_s": round(batch / pipelined_s, 1), "hlo_flops": compiled_flops(step),
            "matmul_flops": dot_flops,
            "first_loss": first["loss"], "first_grad_norm": first["grad_norm"], "loss": loss}


def model_of(name: str) -> str:
    """The variant that defines `name`'s model: its parts that change the model (own_flops),
    else the baseline (lerobot_arch+flash -> lerobot_arch, flash -> baseline)."""
    return "+".join(p for p in name.split("+") if variant(p).own_flops) or "baseline"


def add_mfu(row: dict, measured: dict[str, dict], traced: dict[str, int | None]) -> dict:
    """`row` with MFU from its model's FLOPs, those of `model_of` its variant (a variant's own
    program may count more, e.g. s2d_conv1's zero taps, or less, e.g. a fused attention whose dots
    XLA and the jaxpr walker cannot see into): both counts where that variant ran in this process,
    else the dots/convs of its trace in `traced` (XLA's count needs a compile: None)."""
    model = model_of(row["variant"])
    if model in measured or model not in traced:
        ref = measured.get(model, row)
        hlo, dots, source = ref["hlo_flops"], ref["matmul_flops"], ref["variant"]
    else:
        hlo, dots, source = None, traced[model], f"{model} (traced)"
    s, dtype, kind = row["ms_per_step_pipelined"] / 1e3, row["dtype"], row["device_kind"]
    return {**row, "model_flops": hlo, "model_matmul_flops": dots, "model_flops_from": source,
            **mfu(hlo, s, dtype, kind), **mfu(dots, s, dtype, kind, tag="_matmul")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=["baseline", "maxpool_vjp", "s2d_conv1"],
                   help="names from the list above; join with + to combine (maxpool_vjp+s2d_conv1)")
    p.add_argument("--config", default="aloha_solo_act_o_tau")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--steps", type=int, default=15)
    p.add_argument("--out", type=Path, default=Path("bench/results/train_variants.jsonl"))
    args = p.parse_args()
    for v in args.variants:
        if problem := check_variant(v, args.dtype):
            p.error(problem)
    kind = jax.devices()[0].device_kind
    print(f"{machine()}, jax {jax.__version__}: {args.config} batch {args.batch} {args.dtype}; "
          f"peaks {card_peaks(kind) or 'unknown for ' + kind} TFLOP/s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    base_ms = None
    measured: dict[str, dict] = {}
    traced: dict[str, int | None] = {}  # dot/conv FLOPs of models that did not run here
    for v in args.variants:
        try:
            r = time_variant(v, args.config, args.batch, args.dtype, args.steps)
        except Exception as e:  # one broken candidate must not cost the call the others
            traceback.print_exc()
            r = {"variant": v, "dtype": args.dtype, "batch": args.batch, "config": args.config,
                 "machine": machine(), "error": f"{type(e).__name__}: {e}"[:2000]}
            print(f"{v:40s} FAILED: {r['error'][:300]}", flush=True)
        else:
            measured[v] = r
            model = model_of(v)
            if model not in measured and model not in traced:
                traced[model] = traced_dot_flops(model, args.config, args.batch, args.dtype)
            r = add_mfu(r, measured, traced)
            base_ms = base_ms or r["ms_per_step_pipelined"]
            share = r.get("mfu_bfloat16") or r.get("mfu_tf32")
            share_mm = r.get("mfu_matmul_bfloat16") or r.get("mfu_matmul_tf32")
            print(f"{v:40s} compile {r['compile_s']:6.1f} s  {r['ms_per_step']:7.2f} ms/step (p90 "
                  f"{r['ms_p90']:.2f}, pipelined {r['ms_per_step_pipelined']:.2f})  {r['samples_per_s']:7.1f} "
                  f"samples/s  x{base_ms / r['ms_per_step_pipelined']:.2f} vs first  "
                  f"{r['tflop_per_s_matmul'] or float('nan'):.0f} TFLOP/s  MFU {share_mm or float('nan'):.1%} "
                  f"(dots/convs of {r['model_flops_from']}; XLA's cost analysis, blind to cuDNN's convs: "
                  f"{share or float('nan'):.1%})  "
                  f"first loss {r['first_loss']:.5f} grad norm {r['first_grad_norm']:.5f}", flush=True)
        append_row(args.out, r)


if __name__ == "__main__":
    main()
