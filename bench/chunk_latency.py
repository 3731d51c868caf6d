"""Compile time and chunk latency of the compiled policy, in-process, on whatever jax runs on.

    python bench/chunk_latency.py --config aloha_solo_act_o_tau [--cameras 0 1 3] [--batch 1]
    python bench/chunk_latency.py --run-dir RUN_DIR          # a trained run, its own cameras

Times `Policy.infer_chunk` (numpy observation in, normalisation, ACT forward with z = 0,
unnormalisation, numpy chunk out) for a registered config with random weights at several camera
counts, or for a trained run. "compile" is jit tracing + XLA compile + the first call; latencies
are over `--runs` calls after it. bench/latency.py is the CPU comparison with LeRobot (one
pinned subprocess per case and thread count); this one runs the config as it is, CPU or GPU.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import sys
from pathlib import Path
from typing import Literal

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout, too

import jax  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.progress import track  # noqa: E402
from rich.table import Table  # noqa: E402

from actjax.cli import UserError, entry_point  # noqa: E402
from actjax.config import Config, get_config  # noqa: E402
from actjax.policy import Policy  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Args:
    """Compile time and chunk latency of the compiled policy."""

    # Registered config to benchmark (random weights unless --run-dir is given).
    config: str = "aloha_solo_act_o_tau"
    # Camera counts to time (taken in order from the config's cameras, else cam0, cam1, ...).
    cameras: tuple[int, ...] = (0, 1, 3)
    # Image (height, width) of every camera.
    image_size: tuple[int, int] = (480, 640)
    # Timed runs per setting (after warm-up).
    runs: int = 20
    batch: int = 1
    # Override the config's compute dtype.
    compute_dtype: Literal["float32", "bfloat16"] | None = None
    # The weights compiled into the program (Policy(freeze=True), hw.deploy's default).
    freeze: bool = False
    # Benchmark a trained run instead (its config decides cameras; --cameras is ignored).
    run_dir: str | None = None
    # Also write the rows (and machine, load) as JSON here.
    out: str | None = None


def camera_config(config: Config, n: int, image_size, compute_dtype) -> Config:
    """`config` with `n` cameras of `image_size` (its own names first) and the compute dtype."""
    names = tuple(config.model.camera_names[:n])
    names += tuple(f"cam{i}" for i in range(len(names), n))
    model = dataclasses.replace(config.model, camera_names=names, image_size=tuple(image_size))
    if compute_dtype:
        model = dataclasses.replace(model, compute_dtype=compute_dtype)
    return dataclasses.replace(config, model=model)


def bench(args: Args) -> list[dict]:
    console = Console()
    load_before = loadavg()
    if args.run_dir:
        policies = [("run", lambda: Policy.load(args.run_dir, warmup_batch=args.batch, freeze=args.freeze))]
    else:
        base = get_config(args.config)
        policies = [
            (n, lambda n=n: Policy.random_init(camera_config(base, n, args.image_size, args.compute_dtype),
                                                  warmup_batch=args.batch, freeze=args.freeze))
            for n in args.cameras
        ]
    rows = []
    for label, make in policies:
        console.print(f"[bold]{args.config}[/]: building and compiling ({label} cameras) ...")
        policy = make()
        obs = policy.config.model.fake_obs(args.batch, seed=1)
        times = []
        for _ in track(range(args.runs), description=f"  timing {label} cameras", console=console):
            policy.infer_chunk(obs)
            times.append(policy.infer_ms)
        times.sort()
        rows.append(
            {
                "cameras": len(policy.config.model.camera_names),
                "tokens": policy.config.model.encoder_seq_len,
                "compile_s": policy.compile_s,
                "median_ms": statistics.median(times),
                "p90_ms": float(np.percentile(times, 90)),
                "min_ms": times[0],
            }
        )
    table = Table(title=f"{args.config}: batch-{args.batch} chunk latency on {jax.devices()[0].device_kind} "
                        f"({jax.default_backend()}){', weights compiled in' if args.freeze else ''}")
    for col in ("cameras", "encoder tokens", "compile+first call (s)", "median (ms)", "p90 (ms)", "min (ms)"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            str(r["cameras"]), str(r["tokens"]), f"{r['compile_s']:.1f}", f"{r['median_ms']:.1f}",
            f"{r['p90_ms']:.1f}", f"{r['min_ms']:.1f}",
        )
    console.print(table)
    console.print(f"runs per setting: {args.runs}; jax {jax.__version__}; devices {jax.devices()}; {machine()}")
    load_after = loadavg()
    console.print(f"load average (1/5/15 min) before: {load_before}, after: {load_after}")
    if args.out:
        report = {
            "config": args.config, "batch": args.batch, "runs": args.runs, "rows": rows,
            "backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
            "machine": machine(), "load_before": load_before, "load_after": load_after,
            "jax": jax.__version__, "compute_dtype": args.compute_dtype or "config default", "freeze": args.freeze,
        }
        Path(args.out).write_text(json.dumps(report, indent=2))
    return rows


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def machine() -> str:
    name = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            name = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{name}, {os.cpu_count()} CPUs"


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(Args, args=argv, prog="python bench/chunk_latency.py")
    if args.runs < 1:
        raise UserError(f"--runs {args.runs}: time at least one call (--runs 20 is the default)")
    bench(args)


if __name__ == "__main__":
    entry_point(main)
