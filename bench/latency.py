"""CPU chunk-inference latency: actjax vs LeRobot's ACT, side by side, in one run.

For the paper config (ACT-o+τ, `aloha_solo_act_o_tau`, with decoder_output "first" and one decoder
layer, as the original ACT and LeRobot effectively run) at batch 1, this times one 100-step chunk
with 0, 1 and 3 cameras at 480×640 and 240×320, on 1 and 2 threads. Every case runs in its own
subprocess (so thread flags take effect before JAX / torch start) and the cases alternate:
actjax case, LeRobot case, next actjax case, ... Both sides use random weights.

    python bench/latency.py --reference-python /work/venvs/lerobot/bin/python
    # actjax's fast CPU settings, with the float32 default path timed beside them:
    python bench/latency.py --reference-python /work/venvs/lerobot/bin/python \
        --compute-dtype bfloat16 --xla-flags=--xla_cpu_experimental_onednn_fusion_type=dot \
        --baseline-threads 1 2

Each case reports compile time (actjax: jit lower + compile; LeRobot: model build and the first
call), then median / p90 / max over >= --runs calls after warm-up, the ratio actjax/LeRobot of the
medians, and how busy the machine was with *other* work while the case ran (from /proc/stat minus
the worker's own CPU time: 0 = quiet, 1.0 = another process took a whole core). Results go to a
rich table, a JSON file and a markdown section of bench/RESULTS.md (replaced between markers).

Threads. 1 thread: `taskset -c <least busy core>`, XLA_FLAGS `--xla_cpu_multi_thread_eigen=false
intra_op_parallelism_threads=1`, OMP/MKL threads 1 and `torch.set_num_threads(1)`. 2 threads:
`taskset -c 0,1`, XLA's default thread pool and `torch.set_num_threads(2)`.

The state-only case: LeRobot's ACT refuses a policy without images unless it has an environment
state, so both sides get a 7-d env-state token (tokens: latent, joint state, env state).

The reference interpreter (never a project dependency; LeRobot needs Python >= 3.12):

    /root/.pyenv/versions/3.12.1/bin/python -m venv /work/venvs/lerobot
    /work/venvs/lerobot/bin/pip install torch==2.14.1 torchvision==0.29.1
    /work/venvs/lerobot/bin/pip install --no-deps lerobot==0.6.1
    /work/venvs/lerobot/bin/pip install 'huggingface-hub>=1.6,<2' 'draccus>=0.11.6,<0.12' \
        'einops>=0.8,<0.9' 'safetensors>=0.4.3,<1' 'packaging>=24.2,<26' 'termcolor>=2.4,<4' \
        'gymnasium>=1.1.1,<2' 'numpy>=2,<2.3' 'requests>=2.32,<3' 'opencv-python-headless>=4.9,<4.14'

Without --reference-python only the actjax side runs (ratios are then left out).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
from reference_lerobot import LoadMeter, own_cpu_s, read_proc_stat, summarize  # noqa: E402

SIZES = {"480x640": (480, 640), "240x320": (240, 320)}
MD_BEGIN = "<!-- bench/latency.py:begin -->"
MD_END = "<!-- bench/latency.py:end -->"
ENV_STATE_DIM = 7  # the state-only case's env-state token (see the module docstring)


# ----------------------------------------------------------------------------------------------
# actjax worker (runs in a subprocess with the case's thread settings)


def build_actjax_config(args):
    """The paper config with the benchmark's camera set, image size and parity settings."""
    import dataclasses

    from actjax.config import get_config

    base = get_config(args.config)
    cams = base.model.camera_names
    if args.cameras > len(cams):
        raise SystemExit(f"config {args.config!r} has {len(cams)} cameras; --cameras {args.cameras} is too many")
    model = dataclasses.replace(
        base.model,
        camera_names=tuple(cams[: args.cameras]),
        image_size=(args.height, args.width),
        decoder_output="first",
        n_decoder_layers=1,
        env_state_dim=ENV_STATE_DIM if args.cameras == 0 else 0,
        compute_dtype=args.compute_dtype,
    )
    return base.replace(model=model)


def run_actjax_worker(args) -> dict:
    """Time `Policy.infer_chunk` (numpy in, numpy out, normalisation included) at batch 1."""
    import jax
    import numpy as np

    from actjax.policy import Policy

    if args.compilation_cache:
        jax.config.update("jax_compilation_cache_dir", args.compilation_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    config = build_actjax_config(args)
    t0 = time.perf_counter()
    policy = Policy.random_init(config, seed=args.seed, warmup_batch=None, freeze=args.freeze)
    build_s = time.perf_counter() - t0
    obs = config.model.fake_obs(1, seed=args.seed)

    t0 = time.perf_counter()
    out = policy.infer_chunk(obs)  # traces, compiles and runs once
    first_s = time.perf_counter() - t0
    assert out.shape == (1, config.model.chunk, config.model.action_dim), out.shape
    if not np.isfinite(out).all():
        raise RuntimeError("actjax produced non-finite actions on random weights; the model is broken")
    for _ in range(args.warmup):
        policy.infer_chunk(obs)
    times, cpu = [], []
    with LoadMeter() as load:
        t_start = time.perf_counter()
        while len(times) < args.runs or time.perf_counter() - t_start < args.min_time:
            c0 = own_cpu_s()
            t0 = time.perf_counter()
            policy.infer_chunk(obs)
            times.append(time.perf_counter() - t0)
            cpu.append(own_cpu_s() - c0)
    return {
        "impl": "actjax",
        "mode": "latency",
        "cameras": args.cameras,
        "height": args.height,
        "width": args.width,
        "threads": args.threads,
        "compute_dtype": args.compute_dtype,
        "freeze": args.freeze,
        "affinity": sorted(os.sched_getaffinity(0)),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "build_s": round(build_s, 3),
        "compile_s": round(first_s, 3),  # first call: trace + compile + one run
        "times_s": [round(t, 6) for t in times],
        **summarize(times),
        "cpu_median_ms": round(1e3 * sorted(cpu)[len(cpu) // 2], 3),
        "load": load.result,
        "versions": {"python": platform.python_version(), "jax": jax.__version__},
    }


# ----------------------------------------------------------------------------------------------
# orchestration


def least_busy_core(window_s: float = 0.3) -> int:
    a = read_proc_stat()
    time.sleep(window_s)
    b = read_proc_stat()
    cores = sorted(k for k in a if k != "cpu")
    busy = {k: (b[k][0] - a[k][0]) / max(b[k][1] - a[k][1], 1) for k in cores}
    return int(min(cores, key=lambda k: busy[k])[3:])


def case_env_and_prefix(threads: int, core: int, extra_xla_flags: str) -> tuple[dict, list[str]]:
    env = dict(os.environ)
    n = str(threads)
    env.update(OMP_NUM_THREADS=n, MKL_NUM_THREADS=n, OPENBLAS_NUM_THREADS=n)
    flags = []
    if threads == 1:
        flags += ["--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1"]
        cpus = str(core)
    else:
        cpus = ",".join(str(c) for c in range(min(threads, os.cpu_count() or threads)))
    if extra_xla_flags:
        flags += extra_xla_flags.split()
    env["XLA_FLAGS"] = " ".join(flags)
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env, ["taskset", "-c", cpus]


def run_worker(cmd: list[str], env: dict, timeout: float) -> dict:
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout)[-2000:]
        raise RuntimeError(f"worker failed (exit {proc.returncode}): {shlex.join(cmd)}\n{tail}")
    return json.loads(lines[-1])


def case_list(args) -> list[dict]:
    cases = []
    for threads in args.threads:
        for cams in args.cameras:
            sizes = args.sizes if cams > 0 else args.sizes[:1]  # image size is moot without cameras
            for size in sizes:
                h, w = SIZES[size]
                cases.append({"threads": threads, "cameras": cams, "height": h, "width": w})
    return cases


def common_worker_args(args, case) -> list[str]:
    return [
        "--cameras", str(case["cameras"]), "--height", str(case["height"]), "--width", str(case["width"]),
        "--threads", str(case["threads"]), "--runs", str(args.runs), "--warmup", str(args.warmup),
        "--min-time", str(args.min_time), "--seed", str(args.seed),
    ]


def fmt_case(c) -> str:
    return f"{c['cameras']} cam" + (f" {c['height']}×{c['width']}" if c["cameras"] else " (state only)")


def _cells(r) -> list[str]:
    a, ref, b = r["actjax"], r.get("lerobot"), r.get("baseline")
    cells = [str(r["threads"]), fmt_case(r), f"{a['median_ms']:.2f}", f"{a['p90_ms']:.2f}", f"{a['max_ms']:.2f}",
             f"{a['cpu_median_ms']:.1f}", f"{a['compile_s']:.1f}", f"{a['load']['foreign_cores']:.2f}"]
    if ref:
        cells += [f"{ref['median_ms']:.2f}", f"{ref['p90_ms']:.2f}", f"{ref['max_ms']:.2f}",
                  f"{ref['cpu_median_ms']:.1f}", f"{ref['load']['foreign_cores']:.2f}", f"{r['ratio']:.3f}",
                  f"{a['cpu_median_ms'] / ref['cpu_median_ms']:.3f}"]
    else:
        cells += ["-"] * 7
    if b:
        cells += [f"{b['median_ms']:.2f}", f"{b['cpu_median_ms']:.1f}", f"{b['load']['foreign_cores']:.2f}"]
    return cells


COLUMNS = ["threads", "case", "actjax median", "p90", "max", "CPU ms/call", "compile s", "other load",
           "LeRobot median", "p90", "max", "CPU ms/call", "other load", "ratio (wall)", "ratio (CPU)"]
BASELINE_COLUMNS = ["actjax f32 baseline median", "CPU ms/call", "other load"]


def render_table(rows, console):
    from rich.table import Table

    t = Table(title="chunk inference latency, batch 1, CPU (ms)")
    cols = COLUMNS + (BASELINE_COLUMNS if any("baseline" in r for r in rows) else [])
    for col in cols:
        t.add_column(col, justify="right")
    for r in rows:
        cells = _cells(r)[: len(cols)]
        t.add_row(*(cells + ["-"] * (len(cols) - len(cells))))
    console.print(t)


def markdown(report) -> str:
    m = report["meta"]
    rows = report["rows"]
    cols = COLUMNS + (BASELINE_COLUMNS if any("baseline" in r for r in rows) else [])
    lines = [
        MD_BEGIN,
        "## actjax vs LeRobot: CPU chunk-inference latency (bench/latency.py)",
        "",
        f"Run {m['started_utc']} – {m['finished_utc']} on {m['machine']}; {m['actjax_versions']} vs "
        f"{m.get('lerobot_versions', 'no reference')}. Batch 1, one {m['chunk']}-step chunk, random weights, "
        "paper config ACT-o+τ with 1 decoder layer (decoder output \"first\"); actjax times "
        f"`Policy.infer_chunk` (numpy in/out, normalisation inside) with compute dtype {m['compute_dtype']}"
        + (", the weights compiled in (`Policy(freeze=True)`, hw.deploy's default)" if m.get("freeze") else "")
        + (f" and XLA flags `{m['extra_xla_flags']}`" if m["extra_xla_flags"] else "")
        + "; LeRobot times `ACTPolicy.predict_action_chunk` (inputs already normalised). "
        f"≥{m['runs']} timed calls (and ≥{m['min_time']} s) after {m['warmup']} warm-up calls per case; "
        "cases alternate actjax / LeRobot in one run, each worker pinned with taskset. *Other load* = cores' "
        "worth of CPU time used by other processes while the case was timed (0 = quiet, 1 = one core taken). "
        "*CPU ms/call* = the worker's own CPU time per call (all its threads). Ratio = actjax / LeRobot "
        "of the medians (wall) and of CPU ms/call. Compile = actjax's first call (trace + compile + run), "
        "LeRobot's build + first call.",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "|".join("---" if c == "case" else "---:" for c in cols) + "|",
    ]
    for r in rows:
        cells = _cells(r)[: len(cols)]
        if r.get("lerobot"):
            cells[13] = f"**{cells[13]}**"
        if len(cells) < len(cols):
            cells += ["-"] * (len(cols) - len(cells))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"Load average (1/5/15 min) at start / end: {m['loadavg_start']} / {m['loadavg_end']}. "
              f"Raw per-call times: `{m['json']}`.", MD_END]
    return "\n".join(lines)


def write_results_md(path: Path, section: str) -> None:
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    if MD_BEGIN in text and MD_END in text:
        head, rest = text.split(MD_BEGIN, 1)
        _, tail = rest.split(MD_END, 1)
        text = head + section + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    path.write_text(text)


def machine_description() -> str:
    model = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()}-core {model} ({platform.machine()}, CPU only)"


def orchestrate(args) -> int:
    from rich.console import Console
    from rich.progress import Progress

    console = Console(width=220)
    if args.reference_python and not Path(args.reference_python).exists():
        raise SystemExit(
            f"--reference-python {args.reference_python} does not exist; make the venv as this "
            "script's docstring says, or leave the flag out to time actjax alone"
        )
    cases = case_list(args)
    rows = []
    meta = {
        "machine": machine_description(),
        "started_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "loadavg_start": " ".join(open("/proc/loadavg").read().split()[:3]),
        "chunk": 100,
        "runs": args.runs,
        "warmup": args.warmup,
        "min_time": args.min_time,
        "compute_dtype": args.compute_dtype,
        "freeze": args.freeze,
        "extra_xla_flags": args.xla_flags,
        "json": str(Path(args.json).resolve().relative_to(REPO)) if Path(args.json).resolve().is_relative_to(REPO) else args.json,
    }
    me = [sys.executable, str(Path(__file__).resolve())]
    ref = [args.reference_python, str(HERE / "reference_lerobot.py"), "latency"] if args.reference_python else None
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("cases", total=len(cases))
        for case in cases:
            core = least_busy_core()
            env, prefix = case_env_and_prefix(case["threads"], core, args.xla_flags)
            wargs = common_worker_args(args, case)
            progress.update(task, description=f"{case['threads']} thr, {fmt_case(case)}: actjax")
            a_cmd = prefix + me + ["--worker", "actjax", "--compute-dtype", args.compute_dtype, "--config", args.config] + wargs
            a_cmd += ["--freeze"] if args.freeze else []
            if args.compilation_cache:
                a_cmd += ["--compilation-cache", args.compilation_cache]
            a = run_worker(a_cmd, env, args.timeout)
            row = dict(case, core=core, actjax=a)
            if case["threads"] in args.baseline_threads:
                # the unoptimised path in the same run: float32, no extra XLA flags
                progress.update(task, description=f"{case['threads']} thr, {fmt_case(case)}: actjax f32 baseline")
                b_env, _ = case_env_and_prefix(case["threads"], core, "")
                b_cmd = prefix + me + ["--worker", "actjax", "--compute-dtype", "float32", "--config", args.config] + wargs
                row["baseline"] = run_worker(b_cmd, b_env, args.timeout)
            meta["actjax_versions"] = f"actjax on jax {a['versions']['jax']} (Python {a['versions']['python']})"
            if ref:
                progress.update(task, description=f"{case['threads']} thr, {fmt_case(case)}: LeRobot")
                ref_env, _ = case_env_and_prefix(case["threads"], core, "")
                l_cmd = prefix + ref + wargs + ["--env-state-dim", str(ENV_STATE_DIM)]
                ref_res = run_worker(l_cmd, ref_env, args.timeout)
                ref_res["compile_s"] = ref_res["build_s"] + ref_res["first_call_s"]
                row["lerobot"] = ref_res
                row["ratio"] = a["median_ms"] / ref_res["median_ms"]
                v = ref_res["versions"]
                meta["lerobot_versions"] = f"LeRobot {v['lerobot']} on torch {v['torch']} (Python {v['python']})"
            rows.append(row)
            console.log(
                f"{case['threads']} thr {fmt_case(case)}: actjax {a['median_ms']:.2f} ms"
                + (f", LeRobot {row['lerobot']['median_ms']:.2f} ms, ratio {row['ratio']:.3f}" if ref else "")
                + f" (other load {a['load']['foreign_cores']:.2f}"
                + (f" / {row['lerobot']['load']['foreign_cores']:.2f})" if ref else ")")
            )
            progress.advance(task)
            # written after every case, so an interrupted run still leaves its finished cases
            save_report(args, meta, rows, final=False)
    save_report(args, meta, rows, final=True)
    render_table(rows, console)
    console.print(f"wrote {args.json}" + (f" and updated {args.results_md}" if args.results_md else ""))
    return 0


def save_report(args, meta: dict, rows: list, final: bool) -> None:
    meta["finished_utc"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()) + ("" if final else " (partial)")
    meta["loadavg_end"] = " ".join(open("/proc/loadavg").read().split()[:3])
    report = {"meta": meta, "rows": rows}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    if args.results_md:
        write_results_md(Path(args.results_md), markdown(report))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference-python", default=None,
                   help="python of the LeRobot venv (see the docstring); omit to time actjax alone")
    p.add_argument("--config", default="aloha_solo_act_o_tau")
    p.add_argument("--cameras", type=int, nargs="+", default=[0, 1, 3])
    p.add_argument("--sizes", nargs="+", default=["480x640", "240x320"], choices=sorted(SIZES))
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--min-time", type=float, default=1.0, help="least seconds of timed calls per case")
    p.add_argument("--compute-dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--xla-flags", default="", help="extra XLA_FLAGS for the actjax workers")
    p.add_argument("--freeze", action="store_true",
                   help="actjax with the weights compiled in (Policy(freeze=True), hw.deploy's default); "
                        "not the float32 baseline")
    p.add_argument("--baseline-threads", type=int, nargs="*", default=[],
                   help="thread counts at which actjax is also timed in float32 without extra XLA flags "
                        "(before/after in the same run)")
    p.add_argument("--compilation-cache", default=None, help="persistent JAX compilation cache folder")
    p.add_argument("--json", default=str(HERE / "latency_cpu.json"))
    p.add_argument("--results-md", default=str(HERE / "RESULTS.md"),
                   help="markdown file whose latency section is replaced; '' to skip")
    p.add_argument("--timeout", type=float, default=900, help="seconds per worker before giving up")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--worker", choices=["actjax"], help=argparse.SUPPRESS)
    p.add_argument("--height", type=int, default=480, help=argparse.SUPPRESS)
    p.add_argument("--width", type=int, default=640, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        args.threads = args.threads[0]
        args.cameras = args.cameras[0]
    else:
        if any(t < 1 for t in args.threads) or any(c < 0 for c in args.cameras):
            p.error("--threads must be >= 1 and --cameras >= 0")
        if args.runs < 20:
            print(f"note: --runs {args.runs} < 20; the issue asks for >= 20 timed calls", file=sys.stderr)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker == "actjax":
        print(json.dumps(run_actjax_worker(args)), flush=True)
        return 0
    return orchestrate(args)


if __name__ == "__main__":
    sys.exit(main())
