"""50 Hz control-loop rate on the emulated ViperX-300s bus, through the real dynamixel-sdk.

Runs the hw control loop (sync read -> state-only policy -> safety filter -> sync write) against
the pty servo emulator (1 Mbps wire model + USB latency timer) for `--seconds` (10 min default)
and reports the achieved rate, the period error |period - 20 ms| p50/p99/max, missed deadlines,
and the sync-read time (in the loop, and back-to-back on an idle bus). The policy is the actjax
`debug` config (state only: qpos + effort, random weights) through its jitted controller step,
or `--policy hold` (no model).

    python bench/loop_rate.py --seconds 120 --json bench/loop_rate.json --plot bench/loop_rate.png
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import threading
import time
from pathlib import Path

import numpy as np
import tyro


@dataclasses.dataclass
class Args:
    seconds: float = 600.0
    hz: float = 50.0
    latency_ms: float = 1.0  # emulated USB latency timer (the U2D2 set to 1 ms)
    policy: str = "debug"  # "debug" (actjax state-only policy) or "hold"
    read_samples: int = 500  # back-to-back sync reads for the idle read-time figure
    max_read_failures: int = 1_000_000  # consecutive failures before the loop gives up
    # SCHED_FIFO priority for the loop thread and the emulator (needs CAP_SYS_NICE); the real
    # servos answer on their own hardware, a real-time emulator keeps host load out of their replies
    rt_priority: int | None = None
    json: Path | None = None  # write the summary figures to this JSON file
    plot: Path | None = None  # PNG: period error over the run and its histogram


def loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split(" ")[:3].__str__()
    except OSError:
        return "n/a"


def machine() -> str:
    return f"{platform.machine()} {os.cpu_count()} CPUs, {platform.python_implementation()} {platform.python_version()}"


def make_policy(name: str):
    from hw.loop import ControllerPolicy, HoldPolicy

    if name == "hold":
        return HoldPolicy(), "HoldPolicy (no model)"
    from actjax.config import get_config
    from actjax.policy import Policy

    cfg = get_config(name)
    if cfg.model.camera_names:
        raise SystemExit(f"config {name!r} reads cameras; this bench wants a state-only policy")
    return ControllerPolicy(Policy.random_init(cfg)), f"actjax '{name}' config, jitted controller step"


def main(args: Args) -> dict:
    from rich.progress import Progress

    from hw.arms import VX300S_FOLLOWER
    from hw.bus import DynamixelBus
    from hw.emulator import EmulatorProcess
    from hw.emulator.process import follower_bus
    from hw.loop import ControlLoop

    load_start = loadavg()
    policy, policy_desc = make_policy(args.policy)
    with EmulatorProcess([follower_bus()], latency_ms=args.latency_ms, rt_priority=args.rt_priority) as emu:
        bus = DynamixelBus(emu.ports["follower"], VX300S_FOLLOWER).open()
        bus.configure()
        reads = []
        for _ in range(args.read_samples):
            t = time.perf_counter()
            try:
                bus.read_state()
            except Exception:  # noqa: BLE001 - counted below as missing samples
                continue
            reads.append((time.perf_counter() - t) * 1e3)
            time.sleep(0.002)
        bus.reset_freshness()
        # a bench counts read failures instead of stopping on them (the loop's default stops
        # after 5 in a row, which a heavily shared host can produce)
        loop = ControlLoop(bus, policy, hz=args.hz, park=False, watchdog_20ms=25,
                           max_read_failures=args.max_read_failures, rt_priority=args.rt_priority)
        if hasattr(policy, "warmup"):
            policy.warmup(loop.observation(bus.read_state()))
        box = {}
        th = threading.Thread(target=lambda: box.setdefault("r", loop.run(duration_s=args.seconds)))
        th.start()
        with Progress() as progress:
            task = progress.add_task(f"{args.hz:.0f} Hz loop", total=args.seconds)
            t0 = time.perf_counter()
            while th.is_alive():
                th.join(timeout=1.0)
                progress.update(task, completed=min(args.seconds, time.perf_counter() - t0))
        report = box["r"]
        bus.close()
    s = report.stats
    result = {
        "machine": machine(), "load_start": load_start, "load_end": loadavg(),
        "policy": policy_desc, "seconds": args.seconds, "hz": args.hz, "latency_ms": args.latency_ms,
        "scheduling": loop.rt_status, "loop_end": report.reason, "measured_s": float(np.ptp(loop.stats.starts)) if loop.stats.starts else 0.0,
        **s,
        "idle_sync_read_ms_p50": float(np.percentile(reads, 50)), "idle_sync_read_ms_p99": float(np.percentile(reads, 99)),
        "idle_sync_read_failures": args.read_samples - len(reads),
    }
    print(report.describe())
    print(markdown(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    if args.plot:
        plot(loop.stats, args, args.plot)
    return result


def markdown(r: dict) -> str:
    return (
        "| duration | policy | achieved Hz | period err p50 / p99 / max (ms) | missed deadlines | "
        "sync read in loop p50 / p99 (ms) | idle sync read p50 / p99 (ms) | policy p50 / p99 (ms) | load (start → end) |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
        f"| {r['measured_s']:.0f} s ({r['loop_end']}) | {r['policy']}; {r['scheduling']} | {r['achieved_hz']:.3f} | {r['period_err_ms_p50']:.2f} / "
        f"{r['period_err_ms_p99']:.2f} / {r['period_err_ms_max']:.2f} | {r['missed_deadlines']} of {r['ticks']} | "
        f"{r['read_ms_p50']:.2f} / {r['read_ms_p99']:.2f} | {r['idle_sync_read_ms_p50']:.2f} / "
        f"{r['idle_sync_read_ms_p99']:.2f} | {r['policy_ms_p50']:.2f} / {r['policy_ms_p99']:.2f} | "
        f"{r['load_start']} → {r['load_end']} |"
    )


def plot(stats, args: Args, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    starts = np.asarray(stats.starts)
    err = np.diff(starts) * 1e3 - 1e3 / args.hz
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    ax[0].plot(starts[1:] - starts[0], err, lw=0.5)
    ax[0].set(xlabel="time (s)", ylabel="period - 20 ms (ms)", title="period error over the run")
    ax[1].hist(np.abs(err), bins=100, log=True)
    ax[1].set(xlabel="|period error| (ms)", ylabel="ticks", title=f"{len(err)} periods")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main(tyro.cli(Args))
