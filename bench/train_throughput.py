"""Training throughput of actjax: samples/s of the jitted, data-parallel train step.

    python bench/train_throughput.py                       # debug + paper config, batch 8/16, fp32/bf16
    python bench/train_throughput.py --configs debug --batch-sizes 16 --dtypes float32
    python bench/train_throughput.py --append-results      # add the rows to bench/RESULTS.md

Synthetic batches (random images/joints from the config's specs) are placed on the devices
once, so this measures the train step itself (the step `python -m actjax.train` runs), not the
data loader. Runs unchanged on CPU and GPU; uses every visible device (batch split).

Several runs (`--runs 1 3 6 12`, actjax.job): for each R, R runs (seeds 0..R-1, each its own
batch) as one program, the step vmapped over the run axis, beside R separate processes each
training one run at the same time (started together once all have compiled; on a GPU they share
the card). Each row gives steps/s per run and run-steps/s in total (R × per run); R = 1 is the
plain single-run step. The machine, device and load average before and after each case are
printed and written to --out (JSON lines):

    python bench/train_throughput.py --configs foam_stop_act_o_tau --batch-sizes 32 \
        --dtypes float32 --runs 1 3 6 12 --append-results
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from actjax import sharding  # noqa: E402
from actjax.config import get_config  # noqa: E402
from actjax.normalize import NormStats  # noqa: E402
from actjax.train_state import (  # noqa: E402
    build_model,
    compiled_run_steps,
    compiled_steps,
    init_train_state,
    stack_runs,
    step_config,
)

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
BEGIN, END = "<!-- train_throughput:begin -->", "<!-- train_throughput:end -->"
HEADER = ("| date (UTC) | machine | config | batch | dtype | compile s | steps/s | samples/s | load |\n"
          "|---|---|---|---|---|---|---|---|---|\n")


def machine() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        model = platform.machine()
        with contextlib.suppress(OSError):
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
        return f"{model}, {os.cpu_count()} cores, CPU only"
    return f"{jax.device_count()}x {d.device_kind}"


def append_row(path: Path, row: dict) -> None:
    """One JSON line, written as soon as it is measured (a later case that crashes keeps it)."""
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "n/a"


def bench_config(name: str, batch: int, dtype: str, model: dict | None = None, train: dict | None = None):
    """Config `name` at `batch` and `dtype`, with further `model` / `train` field overrides."""
    base = get_config(name)
    return dataclasses.replace(
        base, model=dataclasses.replace(base.model, compute_dtype=dtype, **(model or {})),
        train=dataclasses.replace(base.train, batch_size=batch, **(train or {})))


def fake_stats(cfg) -> NormStats:
    m = cfg.model
    keys = {"qpos": m.joint_dim, "action": m.action_dim}
    if m.effort_dim:
        keys["effort"] = m.effort_dim
    if m.env_state_dim:
        keys["env_state"] = m.env_state_dim
    return NormStats({k: (np.zeros(d), np.ones(d)) for k, d in keys.items()})


def fake_batch(cfg, batch: int, seed: int = 0) -> dict:
    action, is_pad = cfg.model.fake_action(batch, seed)
    return {"obs": cfg.model.fake_obs(batch, seed), "action": action, "action_is_pad": is_pad}


def build_step(name: str, batch: int, dtype: str, model: dict | None = None, train: dict | None = None):
    """(jitted train step, key, state, batch on the devices) for config `name` at `batch`/`dtype`
    (`model` / `train`: field overrides, as `bench_config`)."""
    cfg = bench_config(name, batch, dtype, model, train)
    mesh = sharding.make_mesh()
    sharding.check_batch_size(batch, mesh)
    rep = sharding.replicated(mesh)
    state = jax.device_put(init_train_state(cfg, build_model(cfg), fake_stats(cfg)), rep)
    data = sharding.to_global(fake_batch(cfg, batch), mesh, batch)
    step_fn, _ = compiled_steps(step_config(cfg), mesh)
    return step_fn, jax.random.PRNGKey(0), state, data


def build_run_step(name: str, batch: int, dtype: str, n_runs: int):
    """The same for `n_runs` runs in one program (seeds 0.., each its own batch), as actjax.job."""
    cfg = bench_config(name, batch, dtype)
    mesh = sharding.make_run_mesh(n_runs)
    sharding.check_batch_size(batch, mesh)
    runs = [dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=r)) for r in range(n_runs)]
    on_runs = sharding.run_sharding(mesh)
    state = jax.device_put(stack_runs([init_train_state(c, build_model(c), fake_stats(c)) for c in runs]),
                           on_runs)
    keys = jax.device_put(np.stack([np.asarray(jax.random.PRNGKey(r)) for r in range(n_runs)]), on_runs)
    data = jax.device_put(stack_runs([fake_batch(cfg, batch, r) for r in range(n_runs)]),
                          sharding.run_batch_sharding(mesh, shared=False))
    step_fn, _ = compiled_run_steps(step_config(cfg), mesh, False)
    return step_fn, keys, state, data


def time_steps(step_fn, key, state, data, steps: int, warmup: int, before_timing=None) -> dict:
    """Compile (first call), `warmup` calls, then `steps` timed calls."""
    t0 = time.perf_counter()
    state, metrics = step_fn(key, state, data)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        state, metrics = step_fn(key, state, data)
    jax.block_until_ready(metrics)
    if before_timing is not None:
        before_timing()
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = step_fn(key, state, data)
    jax.block_until_ready((state, metrics))
    dt = time.perf_counter() - t0
    loss = np.asarray(metrics["loss"])
    assert np.isfinite(loss).all(), f"non-finite loss {loss}"
    return {"compile_s": compile_s, "steps_per_s": steps / dt, "loss": float(loss.mean())}


def bench_one(name: str, batch: int, dtype: str, steps: int, warmup: int) -> dict:
    r = time_steps(*build_step(name, batch, dtype), steps, warmup)
    return {"config": name, "batch": batch, "dtype": dtype, "compile_s": r["compile_s"],
            "steps_per_s": r["steps_per_s"], "samples_per_s": r["steps_per_s"] * batch, "load": loadavg()}


# ------------------------------------------------------------------------------ several runs


def bench_runs_one_program(name: str, batch: int, dtype: str, n_runs: int, steps: int, warmup: int) -> dict:
    load_before = loadavg()
    built = build_step(name, batch, dtype) if n_runs == 1 else build_run_step(name, batch, dtype, n_runs)
    r = time_steps(*built, steps, warmup)
    return {"mode": "one program", "runs": n_runs, "compile_s": r["compile_s"],
            "steps_per_s_per_run": r["steps_per_s"], "run_steps_per_s": n_runs * r["steps_per_s"],
            "load_before": load_before, "load_after": loadavg()}


def worker(args) -> None:
    """One of R separate processes: compile, say ready, wait for the go, time, write the result."""
    sync = Path(args.worker_sync)
    step = build_step(args.configs[0], args.batch_sizes[0], args.dtypes[0])

    def wait_for_go():
        (sync / f"ready-{args.worker_index}").touch()
        while not (sync / "go").exists():
            time.sleep(0.01)

    r = time_steps(*step, args.steps, args.warmup, before_timing=wait_for_go)
    (sync / f"result-{args.worker_index}.json").write_text(json.dumps(r))


def bench_runs_processes(name: str, batch: int, dtype: str, n_runs: int, steps: int, warmup: int,
                         cache_dir: str) -> dict:
    """R processes, one run each, timed over the same window (all start once all have compiled)."""
    sync = Path(tempfile.mkdtemp(prefix="train_throughput_sync_"))
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache_dir,
               XLA_PYTHON_CLIENT_PREALLOCATE="false")  # R processes on one GPU
    cmd = [sys.executable, __file__, "--configs", name, "--batch-sizes", str(batch), "--dtypes", dtype,
           "--steps", str(steps), "--warmup", str(warmup), "--worker-sync", str(sync)]
    load_before = loadavg()
    procs = [subprocess.Popen(cmd + ["--worker-index", str(i)], env=env) for i in range(n_runs)]
    try:
        while len(list(sync.glob("ready-*"))) < n_runs:
            if any(p.poll() not in (None, 0) for p in procs):
                raise RuntimeError(f"a worker failed: {[p.returncode for p in procs]}")
            time.sleep(0.05)
        (sync / "go").touch()
        for p in procs:
            if p.wait() != 0:
                raise RuntimeError(f"a worker failed with exit code {p.returncode}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    rates = [json.loads((sync / f"result-{i}.json").read_text())["steps_per_s"] for i in range(n_runs)]
    return {"mode": f"{n_runs} processes", "runs": n_runs, "compile_s": None,
            "steps_per_s_per_run": float(np.mean(rates)), "run_steps_per_s": float(np.sum(rates)),
            "steps_per_s_min_max": [min(rates), max(rates)],
            "load_before": load_before, "load_after": loadavg()}


RUNS_BEGIN, RUNS_END = "<!-- train_runs:begin -->", "<!-- train_runs:end -->"
RUNS_HEADER = ("| date (UTC) | machine | config | batch | dtype | R | how | compile s | steps/s per run | "
               "run-steps/s | load before/after |\n|---|---|---|---|---|---|---|---|---|---|---|\n")


def append_run_rows(rows: list[dict], note: str) -> None:
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
    lines = "".join(
        f"| {now} | {r['machine']}{(' ' + note) if note else ''} | {r['config']} | {r['batch']} | "
        f"{r['dtype']} | {r['runs']} | {r['mode']} | "
        + (f"{r['compile_s']:.1f}" if r["compile_s"] is not None else "-")
        + f" | {r['steps_per_s_per_run']:.3g} | {r['run_steps_per_s']:.3g} | "
        f"{r['load_before']} / {r['load_after']} |\n" for r in rows)
    add_table_rows(RUNS_BEGIN, RUNS_END, lines, (
        "## Several runs in one program (`bench/train_throughput.py --runs`)\n\n"
        "R runs of one config (seeds 0..R-1, each its own synthetic batch): one program with the "
        "step vmapped over the run axis (what `python -m actjax.train --seeds` and sim.experiment "
        "run) beside R separate processes training one run each at the same time. "
        "run-steps/s = R × steps/s per run.\n\n"), RUNS_HEADER)


def main_runs(args) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    cpu = jax.devices()[0].platform == "cpu"
    where = machine()
    console.print(f"[bold]{where}[/bold], jax {jax.__version__}, load {loadavg()}")
    # the separate processes load the single-run step from this cache (compiled by R = 1 here)
    cache_dir = tempfile.mkdtemp(prefix="train_throughput_cache_")
    jax.config.update("jax_compilation_cache_dir", cache_dir)
    table = Table("config", "batch", "dtype", "R", "how", "compile s", "steps/s per run", "run-steps/s",
                  "load", title="actjax: several runs")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name in args.configs:
        for batch in args.batch_sizes:
            for dtype in args.dtypes:
                steps = args.steps or (20 if cpu else 100)
                for n_runs in sorted(set(args.runs) | {1}):
                    case = (name, batch, dtype, n_runs, steps, args.warmup)
                    modes = [(bench_runs_one_program, case)]
                    if n_runs > 1 and not args.no_processes:
                        modes.append((bench_runs_processes, (*case, cache_dir)))
                    for bench, bench_args in modes:
                        console.print(f"{name} batch {batch} {dtype}, R = {n_runs} ...")
                        r = {"machine": where, "jax": jax.__version__, "config": name, "batch": batch,
                             "dtype": dtype, "timed_steps": steps, **bench(*bench_args)}
                        append_row(args.out, r)
                        if args.append_results:
                            append_run_rows([r], args.note)
                        compile_s = "-" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
                        table.add_row(name, str(batch), dtype, str(n_runs), r["mode"], compile_s,
                                      f"{r['steps_per_s_per_run']:.3g}", f"{r['run_steps_per_s']:.3g}",
                                      f"{r['load_before']} / {r['load_after']}")
                        console.print(f"  {r['mode']}: {r['steps_per_s_per_run']:.3g} steps/s per run, "
                                      f"{r['run_steps_per_s']:.3g} run-steps/s")
    console.print(table)


def append_results(rows: list[dict], note: str) -> None:
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
    lines = "".join(
        f"| {now} | {machine()}{(' ' + note) if note else ''} | {r['config']} | {r['batch']} | {r['dtype']} | "
        f"{r['compile_s']:.1f} | {r['steps_per_s']:.3g} | {r['samples_per_s']:.3g} | {r['load']} |\n"
        for r in rows)
    add_table_rows(BEGIN, END, lines, (
        "## Training throughput (`bench/train_throughput.py`)\n\n"
        "Jitted train step (forward, backward, AdamW) on synthetic batches already on the device; "
        "samples/s = steps/s × batch. `load` is the 1-minute load average when measured "
        "(CPU figures on a shared machine are noisy).\n\n"), HEADER)


def add_table_rows(begin: str, end: str, lines: str, intro: str, header: str) -> None:
    """Append table rows between RESULTS.md's `begin`/`end` markers (section and header made if new)."""
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    if begin not in text:
        text = text.rstrip("\n") + f"\n\n{intro}{begin}\n{header}{end}\n"
    head, rest = text.split(begin, 1)
    table, tail = rest.split(end, 1)
    RESULTS.write_text(head + begin + table + lines + end + tail)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["debug", "aloha_solo_act_o_tau"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[8, 16])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--steps", type=int, default=None, help="timed steps (default: 50 debug, 10 others on CPU, 50 on GPU)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--append-results", action="store_true", help=f"append rows to {RESULTS}")
    p.add_argument("--note", default="", help="text added to the machine column (e.g. the card)")
    p.add_argument("--runs", nargs="+", type=int, default=None,
                   help="numbers of runs R: one program vmapped over R runs beside R processes")
    p.add_argument("--no-processes", action="store_true", help="with --runs: skip the R separate processes")
    p.add_argument("--out", type=Path, default=Path("bench/results/train_runs.jsonl"),
                   help="with --runs: JSON lines written here")
    p.add_argument("--worker-sync", default=None, help=argparse.SUPPRESS)
    p.add_argument("--worker-index", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker_sync:
        return worker(args)
    if args.runs:
        return main_runs(args)
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(f"[bold]{machine()}[/bold], jax {jax.__version__}, load {loadavg()}")
    table = Table("config", "batch", "dtype", "compile s", "steps/s", "samples/s", "load",
                  title="actjax training throughput")
    rows = []
    for name in args.configs:
        for batch in args.batch_sizes:
            for dtype in args.dtypes:
                cpu = jax.devices()[0].platform == "cpu"
                steps = args.steps or (50 if name == "debug" or not cpu else 5)
                console.print(f"{name} batch {batch} {dtype}: compiling + {steps} steps ...")
                r = bench_one(name, batch, dtype, steps, args.warmup if name == "debug" or not cpu else 1)
                rows.append(r)
                table.add_row(r["config"], str(r["batch"]), r["dtype"], f"{r['compile_s']:.1f}",
                              f"{r['steps_per_s']:.3g}", f"{r['samples_per_s']:.3g}", r["load"])
                # Each row as soon as it is measured: a long sweep cut off by a time limit keeps
                # what it finished.
                console.print(f"  compile {r['compile_s']:.1f} s, {r['steps_per_s']:.3g} steps/s, "
                              f"{r['samples_per_s']:.3g} samples/s")
                if args.append_results:
                    append_results([r], args.note)
    console.print(table)
    if args.append_results:
        console.print(f"appended {len(rows)} rows to {RESULTS}")


if __name__ == "__main__":
    main()
