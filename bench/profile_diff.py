"""Kernel by kernel, what one GPU profile spends that another does not.

    python bench/profile_diff.py xplane_float32_b16_flash-hash_dropout.pb.gz \\
        xplane_float32_b16_lerobot_arch-flash-hash_dropout.pb.gz [--steps 3] [--top 40]

Reads two traces that `bench/profile_train.py` wrote (the `xplane_*.pb.gz` that `gpu_suite.sh
profile:D@V` brings back, gzipped or not), groups each GPU's kernels by name (XLA's numbered
fusions, e.g. `loop_add_fusion_78`, fold into one group) and prints the groups whose ms per step
differ most, with calls per step and µs per call. Pallas/Triton kernels keep their full name and
are split by launch grid instead, so the same kernel at two shapes (a decoder's cross-attention and an
encoder's self-attention) shows as two rows. `--steps` is the trace's step count
(profile_train.py's --trace-steps, 3 by default). This is how bench/RESULTS.md found where six
more decoder layers go.
"""
from __future__ import annotations

import argparse
import collections
import gzip
import re
from pathlib import Path

import jax
from rich.console import Console
from rich.table import Table


def _group(name: str, details: str) -> str:
    if name.startswith("act_attention"):  # actjax's Pallas kernels: one row per launch grid
        grid = re.search(r"grid:(\S+)", details)  # (each program numbers its copies: __1, __2)
        family = re.sub(r"__\d+$", "", name)
        return f"{family} grid {grid.group(1) if grid else '?'}"
    return re.sub(r"(_\d+)+$", "", name)[:80]


def kernel_times(path: Path, steps: int) -> tuple[collections.Counter, collections.Counter]:
    """(ms per step, calls per step) by kernel group, over every GPU plane of the trace."""
    raw = path.read_bytes()
    if path.suffix == ".gz":
        raw = gzip.decompress(raw)
    data = jax.profiler.ProfileData.from_serialized_xspace(raw)
    ms, calls = collections.Counter(), collections.Counter()
    for plane in data.planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            for event in line.events:
                key = _group(event.name, dict(event.stats).get("kernel_details", ""))
                ms[key] += event.duration_ns / 1e6 / steps
                calls[key] += 1 / steps
    if not ms:
        raise SystemExit(f"{path}: no GPU kernels in this trace (is it a GPU profile from profile_train.py?)")
    return ms, calls


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path, help="the trace that spends more (the change)")
    p.add_argument("b", type=Path, help="the trace to subtract (the reference)")
    p.add_argument("--steps", type=int, default=3, help="steps in each trace (profile_train.py --trace-steps)")
    p.add_argument("--top", type=int, default=40, help="rows to print, largest difference first")
    args = p.parse_args(argv)
    (a_ms, a_calls), (b_ms, b_calls) = kernel_times(args.a, args.steps), kernel_times(args.b, args.steps)
    console = Console()
    console.print(f"{args.a.name}: {sum(a_ms.values()):.2f} ms of kernels and {sum(a_calls.values()):.0f} "
                  f"kernels a step; {args.b.name}: {sum(b_ms.values()):.2f} ms, {sum(b_calls.values()):.0f}")
    table = Table("kernel", "Δ ms/step", "a ms", "a calls", "a µs/call", "b ms", "b calls", "b µs/call")
    for key in sorted(set(a_ms) | set(b_ms), key=lambda k: -abs(a_ms[k] - b_ms[k]))[:args.top]:
        row = [key, f"{a_ms[key] - b_ms[key]:+.3f}"]
        for ms, calls in ((a_ms, a_calls), (b_ms, b_calls)):
            per_call = f"{1e3 * ms[key] / calls[key]:.1f}" if calls[key] else "-"
            row += [f"{ms[key]:.3f}", f"{calls[key]:.0f}", per_call]
        table.add_row(*row)
    console.print(table)


if __name__ == "__main__":
    main()
