"""python -m hw.deploy: run a trained actjax policy on the ViperX-300s follower at 50 Hz.

Order matters for safety: open the port (it exists, its latency timer is 1 ms), load the
checkpoint, check it against the arm (joint count, action width) and the observation sources
against what its config reads, configure the arm (torque off; a missing servo or one in shutdown
is refused here), check that a sync read fits the control period, compile and warm up inference on a real observation, and only then torque on, move slowly
to the start pose and hand over to the policy. Torque-on, the approach, the policy and the stop
are one protected run (hw.loop): a Ctrl-C or a fault at any point parks the arm in the sleep
pose (or holds it) and torques off; a second Ctrl-C cuts the park short.

The last line printed says how the run ended; the exit code is hw.outcome's (0 only for a clean
run, 2 for a start-up error with one `error:` line, 3 a fault, 4 torque off not confirmed,
130 Ctrl-C).

    python -m hw.deploy --checkpoint runs/foam_stop_act_o_tau-20261213 --port /dev/ttyDXL_follower \\
        --seconds 20 [--env-state emulator:/tmp/dxl-emu-x/control.sock]
    python -m hw.deploy --server ws://gpu-box:8000 --port /dev/ttyDXL_follower   # the policy remote

With --server the policy runs in `python -m actjax.serve` on another machine and the loop
executes its chunks as --threaded-inference does. A request unanswered for --server-timeout-s,
or a server that went away, ends the run at the next tick (ending "policy_server", exit 3): until
then the arm executes the chunk in hand (past its end it holds the last action), then it parks
and torques off.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import tyro

from actjax.cli import UserError, entry_point
from actjax.config import InferenceDtype, ModelConfig
from hw import outcome
from hw.arms import ArmConfig, arm_config
from hw.bus import DynamixelBus
from hw.loop import Approach, ControllerPolicy, ControlLoop, LoopFault, ThreadedChunkPolicy, observe
from hw.sources import check_sources, parse_source


@dataclasses.dataclass
class DeployArgs:
    port: str  # follower serial port
    checkpoint: Path | None = None  # training run folder (runs/<config>-<timestamp>), or:
    server: str | None = None  # ws://HOST:PORT of `python -m actjax.serve`: the policy runs there
    server_timeout_s: float = 0.25  # a server request unanswered this long ends the run
    step: int | None = None  # checkpoint step; default: best validation, else latest
    # with --checkpoint (a --server picks its own): "auto": bf16 where this CPU multiplies bf16
    # natively (AVX512-BF16, AMX), else float32 (the faster path of each, bench/RESULTS.md);
    # "config": the checkpoint's; or name one
    compute_dtype: InferenceDtype = "auto"
    # with --checkpoint: the weights compiled into the program as constants (Policy's freeze):
    # ≈ 10 % off a CPU chunk, 11-34 % off an H100's (bench/RESULTS.md), for a second copy of
    # them in memory and a longer first compile (3 cameras on an H100: 25-30 s against 9-11 s)
    freeze: bool = True
    seconds: float = 20.0  # how long the policy runs
    hz: float = 50.0  # control rate
    start_pose: tuple[float, ...] | None = None  # one position per joint (rad); default: the data's mean qpos
    approach_speed: float = 0.3  # rad/s towards the start pose
    approach_timeout_s: float = 30.0  # then the policy starts from wherever the arm got to
    env_state: str | None = None  # extra observation source, e.g. emulator:<control socket>[:<bus>]
    threaded_inference: bool = False  # inference on its own thread (chunk execution), for slow models
    arm: str = "vx300s_follower"  # arm config (hw.arms.ARMS); vx300s_sim for the MuJoCo emulator
    baud: int = 1_000_000  # bus baud rate
    sysfs_root: str = "/sys"  # where the USB latency timer is read (tests point it elsewhere)
    watchdog_20ms: int = 10  # servo Bus Watchdog, units of 20 ms (the servos stop if we go quiet)
    rt_priority: int | None = None  # SCHED_FIFO priority of the loop thread (needs CAP_SYS_NICE)
    max_read_failures: int = 5  # failed/stale reads in a row that stop the run
    out_json: Path | None = None  # write the run's result (reason, stats, exit code) here


class ArmMismatch(UserError):
    pass


def check_fits_arm(model: ModelConfig, arm: ArmConfig) -> None:
    """The checkpoint reads and commands exactly the arm's joints, checked before the bus opens."""
    n = len(arm.joints)
    problems = [f"{what} {dim}" for what, dim in (("joint positions", model.joint_dim), ("action width", model.action_dim))
                if dim != n]
    if model.effort_dim not in (0, n):
        problems.append(f"efforts {model.effort_dim}")
    if problems:
        raise ArmMismatch(f"the checkpoint's {', '.join(problems)} do not match arm {arm.name}'s {n} joints "
                          f"({', '.join(j.name for j in arm.joints)}): deploy a checkpoint trained for one {n}-joint "
                          "arm (a bimanual 14-joint policy does not fit one arm), or pass the matching --arm")


def start_pose_of(policy, args: DeployArgs, arm: ArmConfig) -> np.ndarray:
    n = len(arm.joints)
    if args.start_pose is not None:
        if len(args.start_pose) != n:
            raise UserError(f"--start-pose needs {n} joint positions ({', '.join(j.name for j in arm.joints)}), "
                            f"got {len(args.start_pose)}")
        pose = np.asarray(args.start_pose, dtype=np.float64)
    else:
        pose = np.asarray(policy.norm_stats.stats["qpos"].mean, dtype=np.float64)
    return np.clip(pose, arm.lower, arm.upper)


def remote_infer(client):
    """`client.infer_chunk` (an actjax.serve.PolicyClient) whose server failures end the run as
    the "policy_server" fault."""
    from actjax.serve import PolicyServerError  # loaded with the client, in deploy()

    def infer_chunk(obs: dict) -> np.ndarray:
        try:
            return client.infer_chunk(obs)
        except PolicyServerError as e:
            raise LoopFault("policy_server", str(e)) from None

    return infer_chunk


def deploy(args: DeployArgs) -> dict:
    # the policy runtime (and the remote client's NormStats) pull in jax: imported here so that
    # `--help` stays quick
    from actjax.policy import Policy
    from actjax.serve import PolicyClient

    arm = arm_config(args.arm)
    # opening the port checks that it exists and its latency timer: a typo fails before the load
    with DynamixelBus(args.port, arm, args.baud, sysfs_root=args.sysfs_root) as bus:
        t0 = time.perf_counter()
        if (args.checkpoint is None) == (args.server is None):
            raise UserError("give --checkpoint RUN (the policy runs here) or --server ws://HOST:PORT "
                            "(it runs in `python -m actjax.serve`), one of the two")
        if args.server is not None:
            policy = PolicyClient(args.server, timeout_s=args.server_timeout_s)
        else:
            policy = Policy.load(args.checkpoint, args.step, compute_dtype=args.compute_dtype, freeze=args.freeze)
        cfg = policy.config
        print(f"loaded {cfg.name} ({cfg.variant.value}, {cfg.model.compute_dtype} compute) in "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
        check_fits_arm(cfg.model, arm)
        sources = [parse_source(args.env_state)] if args.env_state else []
        check_sources(cfg.model, sources)
        if cfg.model.camera_names:
            raise UserError(f"this policy reads cameras {list(cfg.model.camera_names)}; hw.deploy has no camera "
                            "driver yet: pass frames through an ObservationSource (hw.sources) from Python")
        start = start_pose_of(policy, args, arm)
        bus.configure()
        bus.check_read_time(1.0 / args.hz)
        obs = observe(bus.read_state(), tuple(sources))
        if args.server is not None:
            runner = ThreadedChunkPolicy(remote_infer(policy), refresh_every=cfg.runtime.action_steps(cfg.model.chunk))
        elif args.threaded_inference:
            runner = ThreadedChunkPolicy(policy.infer_chunk, refresh_every=cfg.runtime.action_steps(cfg.model.chunk))
        else:
            runner = ControllerPolicy(policy)
        try:
            warm_s = runner.warmup(obs)
            warm_done = time.perf_counter()  # CLOCK_MONOTONIC: comparable with the emulator's log
            print(f"inference warmed up before torque-on ({warm_s:.2f} s); torque on, to the start pose at "
                  f"{args.approach_speed} rad/s, then the policy for {args.seconds:.0f} s", flush=True)
            loop = ControlLoop(bus, runner, hz=args.hz, sources=sources, watchdog_20ms=args.watchdog_20ms,
                               rt_priority=args.rt_priority, max_read_failures=args.max_read_failures,
                               log=lambda text: print(text, flush=True))
            approach = Approach(lambda state: start, "start pose", args.approach_speed, args.approach_timeout_s,
                                settle=True)
            report = loop.run_threaded(duration_s=args.seconds, approach=approach)
        finally:
            if isinstance(runner, ThreadedChunkPolicy):
                runner.close()
            if isinstance(policy, PolicyClient):
                policy.close()
    print(report.describe(), flush=True)
    result = {"reason": report.reason, "message": report.message, "exit_code": report.exit_code,
              "outcome": report.outcome(), "stats": report.stats, "safety": report.safety,
              "hardware_errors": report.hardware_errors, "warnings": report.warnings,
              "parked": report.parked, "torque_off_failed": report.torque_off_failed,
              "warmup_s": warm_s, "warmup_done_t": warm_done, "start_reached": report.start_reached,
              # perf_counter (CLOCK_MONOTONIC) of the policy's first and last tick, before the park
              "policy_t": [loop.stats.starts[0], loop.stats.starts[-1]] if loop.stats.starts else None,
              "config": cfg.name}
    if args.out_json:
        args.out_json.write_text(json.dumps(result, indent=2))
    return result


def main(argv=None) -> None:
    args = tyro.cli(DeployArgs, args=argv)
    try:
        result = deploy(args)
    except KeyboardInterrupt:  # before torque-on (the run itself turns Ctrl-C into a stop)
        print("hw.deploy: interrupted before torque-on, nothing moved; exit "
              f"{outcome.INTERRUPTED}", flush=True)
        raise SystemExit(outcome.INTERRUPTED) from None
    print(f"hw.deploy: {result['outcome']}", flush=True)
    raise SystemExit(result["exit_code"])


if __name__ == "__main__":
    entry_point(main)
