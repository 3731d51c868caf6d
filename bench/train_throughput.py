"""Training throughput of actjax: samples/s of the jitted, data-parallel train step.

    python bench/train_throughput.py                       # debug + paper config, batch 8/16, fp32/bf16
    python bench/train_throughput.py --configs debug --batch-sizes 16 --dtypes float32
    python bench/train_throughput.py --append-results      # add the rows to bench/RESULTS.md

Synthetic batches (random images/joints from the config's specs) are placed on the devices
once, so this measures the train step itself (the step `python -m actjax.train` runs), not the
data loader. Runs unchanged on CPU and GPU; uses every visible device (batch split).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from actjax import sharding  # noqa: E402
from actjax.config import get_config  # noqa: E402
from actjax.normalize import NormStats  # noqa: E402
from actjax.train_state import build_model, compiled_steps, init_train_state, step_config  # noqa: E402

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


def loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "n/a"


def build_step(name: str, batch: int, dtype: str):
    """(jitted train step, key, state, batch on the devices) for config `name` at `batch`/`dtype`."""
    base = get_config(name)
    cfg = dataclasses.replace(
        base, model=dataclasses.replace(base.model, compute_dtype=dtype),
        train=dataclasses.replace(base.train, batch_size=batch))
    mesh = sharding.make_mesh()
    sharding.check_batch_size(batch, mesh)
    rep = sharding.replicated(mesh)
    m = cfg.model
    keys = {"qpos": m.joint_dim, "action": m.action_dim}
    if m.effort_dim:
        keys["effort"] = m.effort_dim
    if m.env_state_dim:
        keys["env_state"] = m.env_state_dim
    stats = NormStats({k: (np.zeros(d), np.ones(d)) for k, d in keys.items()})
    state = jax.device_put(init_train_state(cfg, build_model(cfg), stats), rep)
    action, is_pad = m.fake_action(batch)
    batch_np = {"obs": m.fake_obs(batch), "action": action, "action_is_pad": is_pad}
    data = sharding.to_global(batch_np, mesh, batch)
    step_fn, _ = compiled_steps(step_config(cfg), mesh)
    return step_fn, jax.random.PRNGKey(0), state, data


def bench_one(name: str, batch: int, dtype: str, steps: int, warmup: int) -> dict:
    step_fn, key, state, data = build_step(name, batch, dtype)
    t0 = time.perf_counter()
    state, metrics = step_fn(key, state, data)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        state, metrics = step_fn(key, state, data)
    jax.block_until_ready(metrics)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = step_fn(key, state, data)
    jax.block_until_ready((state, metrics))
    dt = time.perf_counter() - t0
    loss = float(metrics["loss"])
    assert np.isfinite(loss), f"{name} {dtype}: non-finite loss {loss}"
    return {"config": name, "batch": batch, "dtype": dtype, "compile_s": compile_s,
            "steps_per_s": steps / dt, "samples_per_s": steps * batch / dt, "load": loadavg()}


def append_results(rows: list[dict], note: str) -> None:
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M")
    lines = "".join(
        f"| {now} | {machine()}{(' ' + note) if note else ''} | {r['config']} | {r['batch']} | {r['dtype']} | "
        f"{r['compile_s']:.1f} | {r['steps_per_s']:.3g} | {r['samples_per_s']:.3g} | {r['load']} |\n"
        for r in rows)
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    if BEGIN not in text:
        text = text.rstrip("\n") + (
            "\n\n## Training throughput (`bench/train_throughput.py`)\n\n"
            "Jitted train step (forward, backward, AdamW) on synthetic batches already on the device; "
            "samples/s = steps/s × batch. `load` is the 1-minute load average when measured "
            "(CPU figures on a shared machine are noisy).\n\n"
            f"{BEGIN}\n{HEADER}{END}\n")
    head, rest = text.split(BEGIN, 1)
    table, tail = rest.split(END, 1)
    RESULTS.write_text(head + BEGIN + table + lines + END + tail)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["debug", "aloha_solo_act_o_tau"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[8, 16])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--steps", type=int, default=None, help="timed steps (default: 50 debug, 10 others on CPU, 50 on GPU)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--append-results", action="store_true", help=f"append rows to {RESULTS}")
    p.add_argument("--note", default="", help="text added to the machine column (e.g. the card)")
    args = p.parse_args()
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
