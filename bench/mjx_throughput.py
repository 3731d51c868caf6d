"""MJX control-step throughput of every registered sim task at several batch sizes.

    python bench/mjx_throughput.py [--tasks foam_stop bottle_press] [--batches 1 64 1024]
                                   [--steps 10] [--repeats 3] [--out bench/mjx_throughput.jsonl]

One jitted program per (task, batch): `vmap` over worlds of a `lax.scan` over `--steps` control
steps (each = the task's physics substeps + servo law), every world holding its start command
(MJX evaluates every candidate contact pair whether or not it touches, so cost does not depend
on contact). Reports compile time and the best of `--repeats` runs as control steps/s and physics
steps/s summed over the batch, with the device, versions and load average. Runs unchanged on
CPU or GPU (needs mujoco + mujoco-mjx importable there).
"""

from __future__ import annotations  # noqa: I001  (sim must be imported before jax runs)

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a checkout, too

import sim  # noqa: E402, F401, I001  (XLA_FLAGS before jax initialises)
import jax  # noqa: E402
import mujoco  # noqa: E402

from sim.tasks import TASKS, make  # noqa: E402


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split(" ")[0]
    except OSError:
        return "n/a"


def bench_one(name: str, batch: int, steps: int, repeats: int) -> dict:
    task = make(name)

    def rollout(keys):
        states = jax.vmap(task.reset)(keys)

        def body(s, _):
            return jax.vmap(task.step)(s, s.info["start_cmd"]), None

        states, _ = jax.lax.scan(body, states, None, length=steps)
        return states.obs["qpos"]

    keys = jax.random.split(jax.random.key(0), batch)
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(keys).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(keys))  # warm
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(keys))
        best = min(best, time.perf_counter() - t0)
    if not bool(jax.numpy.isfinite(out).all()):
        raise RuntimeError(f"{name} batch {batch}: non-finite state in the benchmark rollout")
    dev = jax.devices()[0]
    ctrl = batch * steps / best
    return {"task": name, "batch": batch, "control_steps_per_s": round(ctrl, 1),
            "physics_steps_per_s": round(ctrl * task.n_substeps, 1), "n_substeps": task.n_substeps,
            "sim_seconds_per_wall_second": round(ctrl * task.config.ctrl_dt, 2),
            "compile_s": round(compile_s, 1), "steps": steps,
            "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "cpu_count": os.cpu_count(),
            "loadavg_1min": _loadavg(), "jax": jax.__version__, "mujoco": mujoco.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "host": platform.node()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS), choices=sorted(TASKS))
    p.add_argument("--batches", nargs="+", type=int, default=[1, 64, 1024])
    p.add_argument("--steps", type=int, default=10, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=None, help="append JSON lines here")
    a = p.parse_args(argv)
    rows = []
    for name in a.tasks:
        for b in a.batches:
            row = bench_one(name, b, a.steps, a.repeats)
            rows.append(row)
            print(json.dumps(row), flush=True)
            if a.out is not None:
                a.out.parent.mkdir(parents=True, exist_ok=True)
                with a.out.open("a") as f:
                    f.write(json.dumps(row) + "\n")
    print("\n| task | batch | control steps/s | physics steps/s | sim s per wall s | compile [s] | device | load |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['batch']} | {r['control_steps_per_s']:.0f} | "
              f"{r['physics_steps_per_s']:.0f} | {r['sim_seconds_per_wall_second']} | {r['compile_s']} | "
              f"{r['device']} | {r['loadavg_1min']} |")
    return rows


if __name__ == "__main__":
    main()
