"""LeRobot ACT reference worker, run in a separate interpreter that has lerobot + torch.

This script is the PyTorch side of the side-by-side benchmarks. It never imports actjax, so it runs
in the LeRobot virtual environment; `bench/latency.py` starts it once per case (with the thread
count and CPU pinning of that case) and reads the JSON line it prints last.

Make the reference interpreter (Python >= 3.12, kept out of the project's dependencies):

    /root/.pyenv/versions/3.12.1/bin/python -m venv /work/venvs/lerobot
    /work/venvs/lerobot/bin/pip install torch==2.14.1 torchvision==0.29.1
    /work/venvs/lerobot/bin/pip install --no-deps lerobot==0.6.1
    /work/venvs/lerobot/bin/pip install einops draccus huggingface-hub safetensors packaging \
        termcolor gymnasium requests

Modes (the architecture is the paper config, ACT-o+tau: 14-d state = qpos (+) effort, 7-d action,
chunk 100, d 512, ff 3200, 8 heads, 4 encoder layers, 1 decoder layer, 4 VAE layers, latent 32,
ResNet18 with frozen BN, random weights; the size flags, e.g. --dim-model, set another):

    latency  batch-1 `ACTPolicy.predict_action_chunk` (eval, no grad) for --cameras/--height/--width
             at --threads; prints build time, first call, and every timed call in seconds.
    train    samples/s of LeRobot's training step (forward with the CVAE loss, backward, grad-norm
             clip 10, AdamW as LeRobot's preset) at --batch on --device cpu|cuda, fp32 or bf16 autocast.

With zero cameras LeRobot's ACT requires an environment-state input (`validate_features`), so the
state-only case feeds a --env-state-dim vector as `observation.environment_state`; actjax's state-only
case uses the same token layout.

Inputs are what `predict_action_chunk` takes: images already float and ImageNet-normalised (LeRobot
normalises in its processor pipeline, outside the timed call), state already normalised.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# ----------------------------------------------------------------------------------------------
# CPU load accounting (stdlib only; bench/latency.py imports these for the actjax worker too).


def read_proc_stat() -> dict[str, tuple[int, int]]:
    """Per-CPU (busy, total) jiffies from /proc/stat, keys 'cpu', 'cpu0', 'cpu1', ..."""
    out = {}
    with open("/proc/stat") as f:
        for line in f:
            if not line.startswith("cpu"):
                break
            name, *vals = line.split()
            v = [int(x) for x in vals]
            idle = v[3] + (v[4] if len(v) > 4 else 0)  # idle + iowait
            total = sum(v[:8])  # user..steal; guest time is already inside user
            out[name] = (total - idle, total)
    return out


def own_cpu_s() -> float:
    """This process's user + system CPU seconds (all threads), microsecond resolution."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class LoadMeter:
    """How busy the machine was while a timed loop ran, separating our own process from others.

    `foreign_cores` is the number of cores' worth of CPU time used by *other* processes during the
    window (0 = quiet machine, 1.0 = one core fully taken by someone else), computed as all busy
    jiffies minus this process's own user+system time. `per_cpu_busy` is each core's busy fraction.
    """

    def __enter__(self):
        self._stat0 = read_proc_stat()
        self._times0 = own_cpu_s()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        stat1 = read_proc_stat()
        times1 = own_cpu_s()
        wall = time.perf_counter() - self._t0
        hz = os.sysconf("SC_CLK_TCK")
        per_cpu = {}
        for name, (busy1, total1) in stat1.items():
            if name == "cpu":
                continue
            busy0, total0 = self._stat0.get(name, (busy1, total1))
            per_cpu[name] = round((busy1 - busy0) / max(total1 - total0, 1), 3)
        all_busy_s = (stat1["cpu"][0] - self._stat0["cpu"][0]) / hz
        own_s = times1 - self._times0
        self.result = {
            "wall_s": round(wall, 4),
            "own_cpu_s": round(own_s, 4),
            "foreign_cores": round(max(all_busy_s - own_s, 0.0) / max(wall, 1e-9), 3),
            "per_cpu_busy": per_cpu,
            "loadavg": open("/proc/loadavg").read().split()[:3],
        }
        return False


def summarize(times_s: list[float]) -> dict[str, float]:
    """Median, p90, max and min of a list of seconds, in milliseconds."""
    xs = sorted(times_s)
    n = len(xs)

    def pct(p: float) -> float:
        # nearest-rank percentile: the smallest value with at least p% of samples at or below it
        k = max(0, min(n - 1, int(-(-p * n // 100)) - 1))
        return xs[k]

    return {
        "median_ms": round(1e3 * pct(50), 3),
        "p90_ms": round(1e3 * pct(90), 3),
        "max_ms": round(1e3 * xs[-1], 3),
        "min_ms": round(1e3 * xs[0], 3),
        "n": n,
    }


# ----------------------------------------------------------------------------------------------
# LeRobot policy construction


def camera_keys(n: int) -> list[str]:
    return [f"observation.images.cam{i}" for i in range(n)]


def allow_import_without_opencv() -> None:
    """Let `lerobot.policies` import where OpenCV is not installed (the GPU device machine).

    lerobot 0.6.1's `policies/__init__` imports the GR00T processor, which imports cv2 at module
    level; ACT never calls OpenCV. The wheel is 60 MB, too big to carry to the device, so when cv2
    is missing we register an empty module whose every attribute access fails loudly.
    """
    import importlib.util
    import types

    if "cv2" in sys.modules or importlib.util.find_spec("cv2") is not None:
        return
    placeholder = types.ModuleType("cv2")

    def _missing(name):
        if name.startswith("__"):  # introspection (hasattr(__file__), pickling) sees a plain module
            raise AttributeError(name)
        raise ImportError(f"cv2.{name}: OpenCV is not installed; ACT does not need it, this code path does")

    placeholder.__getattr__ = _missing
    sys.modules["cv2"] = placeholder


def build_policy(args, device: str):
    """LeRobot ACTPolicy with the architecture of the flags (paper config by default), random weights."""
    import torch

    allow_import_without_opencv()
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (args.state_dim,))}
    for key in camera_keys(args.cameras):
        inputs[key] = PolicyFeature(FeatureType.VISUAL, (3, args.height, args.width))
    if args.cameras == 0:
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (args.env_state_dim,))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (args.action_dim,))}
    cfg = ACTConfig(
        input_features=inputs,
        output_features=outputs,
        device=device,
        chunk_size=args.chunk,
        n_action_steps=args.chunk,
        pretrained_backbone_weights=None,  # random weights: nothing is downloaded
        dim_model=args.dim_model,
        n_heads=args.heads,
        dim_feedforward=args.dim_feedforward,
        n_encoder_layers=args.encoder_layers,
        n_decoder_layers=args.decoder_layers,
        n_vae_encoder_layers=args.vae_layers,
        latent_dim=args.latent_dim,
        use_vae=True,
        pre_norm=False,
        dropout=0.1,
        kl_weight=10.0,
    )
    torch.manual_seed(args.seed)
    policy = ACTPolicy(cfg).to(device)
    return policy, cfg


def make_batch(args, batch_size: int, device: str, with_action: bool):
    import torch

    g = torch.Generator().manual_seed(args.seed + 1)
    b = {"observation.state": torch.randn(batch_size, args.state_dim, generator=g)}
    for key in camera_keys(args.cameras):
        b[key] = torch.randn(batch_size, 3, args.height, args.width, generator=g)
    if args.cameras == 0:
        b["observation.environment_state"] = torch.randn(batch_size, args.env_state_dim, generator=g)
    if with_action:
        b["action"] = torch.randn(batch_size, args.chunk, args.action_dim, generator=g)
        pad = torch.zeros(batch_size, args.chunk, dtype=torch.bool)
        pad[:, -10:] = True  # a realistic episode-end padding pattern
        b["action_is_pad"] = pad
    return {k: v.to(device) for k, v in b.items()}


def versions() -> dict[str, str]:
    import lerobot
    import torch

    return {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "lerobot": getattr(lerobot, "__version__", "?"),
    }


# ----------------------------------------------------------------------------------------------
# modes


def run_latency(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already set by an earlier parallel op; harmless for a single-stream benchmark
    t0 = time.perf_counter()
    policy, _ = build_policy(args, "cpu")
    policy.eval()
    build_s = time.perf_counter() - t0
    batch = make_batch(args, 1, "cpu", with_action=False)
    t0 = time.perf_counter()
    with torch.inference_mode():
        out = policy.predict_action_chunk(batch)
    first_s = time.perf_counter() - t0
    assert tuple(out.shape) == (1, args.chunk, args.action_dim), out.shape
    with torch.inference_mode():
        for _ in range(args.warmup):
            policy.predict_action_chunk(batch)
        times, cpu = [], []
        with LoadMeter() as load:
            t_start = time.perf_counter()
            # at least --runs calls and at least --min-time seconds, so short cases still span
            # enough /proc/stat ticks (10 ms) for the load figure to mean something
            while len(times) < args.runs or time.perf_counter() - t_start < args.min_time:
                c0 = own_cpu_s()
                t0 = time.perf_counter()
                policy.predict_action_chunk(batch)
                times.append(time.perf_counter() - t0)
                cpu.append(own_cpu_s() - c0)
    return {
        "impl": "lerobot",
        "mode": "latency",
        "cameras": args.cameras,
        "height": args.height,
        "width": args.width,
        "threads": args.threads,
        "torch_threads": torch.get_num_threads(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "build_s": round(build_s, 3),
        "first_call_s": round(first_s, 4),
        "times_s": [round(t, 6) for t in times],
        **summarize(times),
        # this process's CPU time per call (all threads): robust to other load, not a latency
        "cpu_median_ms": round(1e3 * sorted(cpu)[len(cpu) // 2], 3),
        "load": load.result,
        "versions": versions(),
    }


def run_train(args) -> dict:
    import torch

    device = args.device
    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda was asked for but torch sees no CUDA device; use --device cpu")
    if device == "cpu":
        torch.set_num_threads(args.threads)
    policy, cfg = build_policy(args, device)
    policy.train()
    # LeRobot's ACT preset: AdamW(lr 1e-5, wd 1e-4), backbone group at lr_backbone; clip 10.
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=cfg.optimizer_lr, weight_decay=cfg.optimizer_weight_decay)
    batch = make_batch(args, args.batch, device, with_action=True)
    amp = args.dtype == "bf16"

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    def step():
        with torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=amp):
            loss, _ = policy.forward(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        return loss

    t0 = time.perf_counter()
    step()
    sync()
    first_s = time.perf_counter() - t0
    for _ in range(args.warmup):
        step()
    sync()
    times = []
    with LoadMeter() as load:
        t_all = time.perf_counter()
        for _ in range(args.steps):
            t0 = time.perf_counter()
            step()
            sync()
            times.append(time.perf_counter() - t0)
        total = time.perf_counter() - t_all
    res = {
        "impl": "lerobot",
        "mode": "train",
        "device": device,
        "device_name": torch.cuda.get_device_name() if device == "cuda" else "cpu",
        "dtype": args.dtype,
        "batch": args.batch,
        "cameras": args.cameras,
        "height": args.height,
        "width": args.width,
        "decoder_layers": args.decoder_layers,
        "steps": args.steps,
        "first_step_s": round(first_s, 3),
        "step": summarize(times),
        "samples_per_s": round(args.batch * args.steps / total, 2),
        "load": load.result,
        "versions": versions(),
    }
    if device == "cuda":
        res["max_mem_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
    return res


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=["latency", "train"])
    p.add_argument("--cameras", type=int, default=3)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--runs", type=int, default=20, help="timed calls (latency)")
    p.add_argument("--min-time", type=float, default=1.0, help="least seconds of timed calls (latency)")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls/steps after the first")
    p.add_argument("--steps", type=int, default=20, help="timed training steps (train)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--chunk", type=int, default=100)
    p.add_argument("--state-dim", type=int, default=14, help="qpos (+) effort for the *_tau variants")
    p.add_argument("--action-dim", type=int, default=7)
    p.add_argument("--env-state-dim", type=int, default=7, help="only used with --cameras 0")
    p.add_argument("--seed", type=int, default=0)
    # the architecture; defaults are the paper config (decoder depth 1: the original's effective
    # depth, decoder output "first"). The small state-only configs (e.g. foam_stop_act_o_tau) are
    # --dim-model 64 --heads 4 --dim-feedforward 256 --encoder-layers 2 --decoder-layers 2
    # --vae-layers 2 --latent-dim 16 --chunk 50 --cameras 0 --env-state-dim 3
    p.add_argument("--dim-model", type=int, default=512)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--dim-feedforward", type=int, default=3200)
    p.add_argument("--encoder-layers", type=int, default=4)
    p.add_argument("--decoder-layers", type=int, default=1)
    p.add_argument("--vae-layers", type=int, default=4)
    p.add_argument("--latent-dim", type=int, default=32)
    p.add_argument("--json-out", default=None, help="also write the result JSON to this file")
    args = p.parse_args(argv)
    if args.cameras < 0 or args.height < 32 or args.width < 32:
        p.error("--cameras must be >= 0 and images at least 32x32 (ResNet18 downsamples by 32)")
    if args.runs < 1 or args.steps < 1:
        p.error("--runs and --steps must be >= 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        allow_import_without_opencv()
        from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: F401
    except ImportError as e:
        raise SystemExit(
            f"lerobot is not importable in {sys.executable} ({e}). Run this script with the reference "
            "venv's python; the module docstring says how to make it."
        ) from e
    res = run_latency(args) if args.mode == "latency" else run_train(args)
    line = json.dumps(res)
    if args.json_out:
        with open(args.json_out, "w") as f:
            f.write(line + "\n")
    print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
