"""The memory floor of the state-only paper-config chunk on this CPU, beside its measured latency.

    python bench/cpu_floor.py                                  # 2 threads, float32 compute
    python bench/cpu_floor.py --compute-dtype bfloat16 --xla-flags=--xla_cpu_experimental_onednn_fusion_type=dot

The case is bench/latency.py's state-only one (`aloha_solo_act_o_tau`, no cameras, one decoder
layer, decoder output "first", a 7-d env-state token: 3 encoder tokens, 100 queries), built the
same way (`latency.build_actjax_config`). With 3 tokens every weight is used for ~3 rows, so a
chunk streams its weights once: floor = bytes of the weights the chunk reads / copy bandwidth.
- weights read: the param leaves the chunk's jaxpr uses (the CVAE encoder is never run at
  inference), at the dtype each storage keeps them in;
- copy bandwidth: numpy copies (STREAM convention: 2 x bytes / time, read + write), best of
  --copy-repeats, on 1 and --threads threads, once with buffers far larger than the last-level
  cache and once with both buffers in half of it (LLC size from /sys, else sysconf). If the
  weights fit the LLC the floor uses the in-cache rate, else the DRAM one; both are printed;
- latency: median of --runs calls of the jitted chunk (numpy obs in, chunk out) per weight
  storage (actjax.model.precision.store_weights: float32, bfloat16, int8 per-output-channel,
  dequantised inside the jitted chunk), with the chunk's max deviation from float32 storage;
- XLA's own "bytes accessed" of each compiled chunk: where it exceeds the weights, XLA
  materialises a dequantised copy instead of streaming the narrow weights.
`--threads 1` pins to the least busy core with XLA's single-thread flags, `--threads 2` to cores
0,1 (bench/latency.py's settings). Timings on a loaded machine are not the floor's; quote a run
whose "other load" is below 0.1. Writes --out JSON.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import statistics
import sys
import time
import types
from pathlib import Path
from typing import Literal

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout, too

import jax  # noqa: E402  (XLA reads XLA_FLAGS when the backend starts, in main, not at import)
import numpy as np  # noqa: E402
import tyro  # noqa: E402
from latency import build_actjax_config, case_env_and_prefix, least_busy_core, machine_description  # noqa: E402
from reference_lerobot import LoadMeter, own_cpu_s, summarize  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from actjax.cli import UserError, entry_point  # noqa: E402
from actjax.model import precision  # noqa: E402
from actjax.policy import Policy, select_obs  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    """Memory floor vs measured latency of the state-only paper-config chunk."""

    config: str = "aloha_solo_act_o_tau"
    """Registered config whose state-only chunk is timed."""
    threads: Literal[1, 2] = 2
    """1: one pinned core, XLA single-threaded; 2: cores 0,1 and XLA's thread pool."""
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    """The Policy's compute dtype."""
    storages: tuple[Literal["float32", "bfloat16", "int8"], ...] = ("float32", "bfloat16", "int8")
    """Weight storages to time (actjax.model.precision.store_weights); the first is the reference."""
    runs: int = 50
    """Timed chunks per storage."""
    warmup: int = 5
    """Untimed chunks before them."""
    xla_flags: str = ""
    """Extra XLA flags (space-separated), e.g. --xla_cpu_experimental_onednn_fusion_type=dot."""
    dram_bytes: int = 512 << 20
    """Bytes per copy buffer for the DRAM figure (two buffers; far above any LLC)."""
    copy_repeats: int = 20
    """Timings per bandwidth figure (the best counts)."""
    freeze: bool = False
    """Weights compiled into the program as constants (Policy(freeze=True), hw.deploy's default)."""
    out: str = "bench/results/cpu_floor.json"
    """JSON file of the rows and bandwidths."""


def last_level_cache() -> tuple[int, str]:
    """(bytes, description) of the largest cache level the kernel reports for cpu0."""
    best = (0, "unknown")
    for d in Path("/sys/devices/system/cpu/cpu0/cache").glob("index*"):
        try:
            level, kind, size = ((d / f).read_text().strip() for f in ("level", "type", "size"))
            shared = (d / "shared_cpu_list").read_text().strip()
        except OSError:
            continue
        if kind == "Instruction":
            continue
        units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
        n = int(size[:-1]) * units[size[-1]] if size[-1] in units else int(size)
        if n > best[0]:
            best = (n, f"L{level} {size}, shared by CPUs {shared}")
    if best[0] == 0 and (n := os.sysconf("SC_LEVEL3_CACHE_SIZE")) > 0:
        best = (n, f"L3 {n >> 20} MiB (sysconf)")
    return best


def copy_gbps(nbytes: int, threads: int, repeats: int, passes: int = 1) -> float:
    """Best STREAM-style copy rate (2 x bytes / s, in GB/s) of `nbytes` split over `threads`, each
    timing `passes` copies per thread (enough to dwarf the thread pool's overhead on small buffers)."""
    n = nbytes // 8 // threads
    src = [np.ones(n) for _ in range(threads)]
    dst = [np.empty(n) for _ in range(threads)]

    def work(i):
        for _ in range(passes):
            np.copyto(dst[i], src[i])

    best = float("inf")
    with concurrent.futures.ThreadPoolExecutor(threads) as pool:  # numpy copies release the GIL
        for _ in range(repeats):
            t0 = time.perf_counter()
            list(pool.map(work, range(threads)))
            best = min(best, time.perf_counter() - t0)
    return 2 * n * 8 * threads * passes / best / 1e9


def bandwidths(args: Args, llc_bytes: int) -> dict[str, float]:
    """Copy GB/s from DRAM and, with both buffers in half the LLC, from the LLC, on 1 and --threads."""
    out = {}
    for threads in sorted({1, args.threads}):
        out[f"dram_{threads}t_gbps"] = copy_gbps(args.dram_bytes, threads, args.copy_repeats)
        if llc_bytes:
            small = llc_bytes // 4
            out[f"llc_{threads}t_gbps"] = copy_gbps(small, threads, args.copy_repeats, passes=max(1, (256 << 20) // small))
    return out


def weights_read(fn, params, obs) -> int:
    """Bytes of the leaves of `params` that the traced `fn(params, obs)` needs for its output
    (a liveness pass: the dequantisation of a kernel nobody reads does not count)."""
    jaxpr = fn.trace(params, obs).jaxpr.jaxpr
    used = {id(v) for v in jaxpr.outvars}
    for e in reversed(jaxpr.eqns):
        if any(id(v) in used for v in e.outvars):
            used |= {id(v) for v in e.invars}
    leaves = jax.tree.leaves(params)
    return sum(leaf.nbytes for leaf, var in zip(leaves, jaxpr.invars[: len(leaves)], strict=True) if id(var) in used)


def time_chunk(fn, params, obs, args: Args) -> dict:
    for _ in range(args.warmup):
        np.asarray(fn(params, obs))
    times, cpu = [], []
    with LoadMeter() as load:
        for _ in range(args.runs):
            c0, t0 = own_cpu_s(), time.perf_counter()
            np.asarray(fn(params, obs))
            times.append(time.perf_counter() - t0)
            cpu.append(own_cpu_s() - c0)
    return {**summarize(times), "cpu_median_ms": round(1e3 * statistics.median(cpu), 3), "load": load.result}


def cpu_flags() -> str:
    flags = precision.cpu_flags()
    if not flags:
        return "unknown"
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_int8", "avx512_vnni", "avx_vnni")
    return " ".join(f for f in wanted if f in flags) or "none of " + " ".join(wanted)


def bench(args: Args) -> dict:
    console = Console(width=200)
    case = types.SimpleNamespace(config=args.config, cameras=0, height=480, width=640, compute_dtype=args.compute_dtype)
    config = build_actjax_config(case)
    policy = Policy.random_init(config, warmup_batch=None)
    obs = select_obs(config.model, config.model.fake_obs(1, seed=1))
    llc_bytes, llc_desc = last_level_cache()
    rows, reference = [], None
    for storage in args.storages:
        stored = precision.store_weights(policy.params, storage)
        fn = jax.jit(lambda s, o: policy.chunk_fn(precision.load_weights(s), o))
        t0 = time.perf_counter()
        if args.freeze:  # the weights compiled in, as Policy(freeze=True) does
            program = jax.jit(lambda o, s=stored: policy.chunk_fn(precision.load_weights(s), o)).lower(obs).compile()
            call = lambda s, o, f=program: f(o)  # noqa: E731 (time_chunk's call shape)
        else:
            program = call = fn.lower(stored, obs).compile()
        compile_s = time.perf_counter() - t0
        chunk = np.asarray(call(stored, obs))
        reference = chunk if reference is None else reference
        cost = program.cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        row = {"storage": storage, "compile_s": round(compile_s, 2),
               "weights_read_bytes": weights_read(fn, stored, obs),
               "xla_bytes_accessed": float(cost.get("bytes accessed", 0.0)),
               "max_abs_diff_vs_first": float(np.abs(chunk - reference).max()),
               "max_abs_chunk": float(np.abs(reference).max()),
               **time_chunk(call, stored, obs, args)}
        row["fits_llc"] = row["weights_read_bytes"] <= llc_bytes
        rows.append(row)
        console.print(f"{storage}: compiled in {compile_s:.1f} s, median {row['median_ms']:.2f} ms", highlight=False)
    bw = bandwidths(args, llc_bytes)
    t = args.threads
    table = Table(title=f"state-only {args.config} chunk, {t} thread(s), compute {args.compute_dtype}"
                        + (", weights compiled in" if args.freeze else ""))
    for col in ("storage", "weights read (MB)", "fits LLC", "XLA bytes (MB)", "floor DRAM (ms)", "floor LLC (ms)",
                "floor (ms)", "median (ms)", "min (ms)", "median / floor", "max |Δ| vs first", "other load"):
        table.add_column(col, justify="right")
    for r in rows:
        mb = r["weights_read_bytes"] / 1e6
        dram = r["weights_read_bytes"] / (bw[f"dram_{t}t_gbps"] * 1e9) * 1e3
        llc = r["weights_read_bytes"] / (bw[f"llc_{t}t_gbps"] * 1e9) * 1e3 if f"llc_{t}t_gbps" in bw else None
        r["floor_dram_ms"], r["floor_llc_ms"] = dram, llc
        r["floor_ms"] = llc if r["fits_llc"] and llc is not None else dram
        table.add_row(r["storage"], f"{mb:.1f}", "yes" if r["fits_llc"] else "no", f"{r['xla_bytes_accessed'] / 1e6:.1f}",
                      f"{dram:.2f}", f"{llc:.2f}" if llc else "-", f"{r['floor_ms']:.2f}", f"{r['median_ms']:.2f}",
                      f"{r['min_ms']:.2f}", f"{r['median_ms'] / r['floor_ms']:.2f}",
                      f"{r['max_abs_diff_vs_first']:.2e} of {r['max_abs_chunk']:.2f}", f"{r['load']['foreign_cores']:.2f}")
    console.print(table)
    console.print("copy bandwidth (GB/s, 2 x bytes / s): " + ", ".join(f"{k} {v:.1f}" for k, v in bw.items()))
    console.print(f"last-level cache: {llc_desc}; CPU flags: {cpu_flags()}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    console.print("storage float32 = the kernels as the Policy holds them: float32, or bf16 under compute bfloat16 "
                  "(precision.cast_for_inference); weights read counts each leaf the chunk needs once")
    return {"config": args.config, "threads": t, "compute_dtype": args.compute_dtype, "freeze": args.freeze,
            "llc_bytes": llc_bytes,
            "llc": llc_desc, "cpu_flags": cpu_flags(), "machine": machine_description(),
            "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "affinity": sorted(os.sched_getaffinity(0)), "bandwidth_gbps": bw, "rows": rows}


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(Args, args=argv, prog="python bench/cpu_floor.py")
    if args.runs < 1:
        raise UserError(f"--runs {args.runs}: time at least one call (--runs 50 is the default)")
    env, prefix = case_env_and_prefix(args.threads, least_busy_core(), args.xla_flags)
    os.environ["XLA_FLAGS"] = " ".join(filter(None, (os.environ.get("XLA_FLAGS", ""), env["XLA_FLAGS"])))
    os.sched_setaffinity(0, {int(c) for c in prefix[-1].split(",")})  # taskset's CPU list
    report = bench(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    Console().print(f"wrote {args.out}")


if __name__ == "__main__":
    entry_point(main)
