"""The 50 Hz control thread: read -> policy -> safety filter -> write, paced on absolute deadlines.

Each tick k starts at t0 + k * period (time.perf_counter), never after a fixed sleep, so work time
does not accumulate into the period. A tick that overruns its slot counts as a missed deadline
and the schedule skips the slots already passed (it never bursts to catch up).

One protected run: torque on, an optional slow approach to a start pose, the ticks, and the stop
all happen inside `ControlLoop.run`, so a Ctrl-C or a fault at any point ends the same way.
Faults (hw/outcome.py has the table): a comm failure or stale sample skips the tick without
writing (the servos hold their last goal), `max_read_failures` in a row stop the loop; a status
packet with the Alert bit (an overload shutdown) stops it at once; a gap of at least the Bus
Watchdog period between two commands (a host stall), or a goal the servos did not take (read back
one tick later), stops it: the servos have stopped on their own and refuse goals, so the loop
never resumes the policy after a gap, it re-arms the watchdog and parks; sync reads slower than
READ_BUDGET of the period, every one over a second, stop it. Stopping: park slowly in the sleep
pose when the bus takes goals (else hold; a second Ctrl-C cuts the park short), torque off every
servo, and return a `LoopReport` saying what happened. The servos' Bus Watchdog is armed after
torque-on, so they stop on their own if this process dies without any of that.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from hw import control_table as ct
from hw import outcome, units
from hw.arms import N_JOINTS, ArmConfig
from hw.bus import (
    READ_BUDGET,
    ArmState,
    BusError,
    DynamixelBus,
    ReadError,
    StaleSample,
    slow_read_message,
)

READ_WINDOW = 50  # ticks: every sync read of this many in a row over READ_BUDGET stops the loop

# -- policies ----------------------------------------------------------------------------------


class TickPolicy(Protocol):
    """What the loop calls every tick: observation dict (real units) -> joint targets (rad), one
    per joint of the arm."""

    def reset(self) -> None: ...

    def __call__(self, obs: dict) -> np.ndarray: ...


class HoldPolicy:
    """Targets the first observed position: a state-only policy for benches and tests."""

    def __init__(self) -> None:
        self.q = None

    def reset(self) -> None:
        self.q = None

    def __call__(self, obs: dict) -> np.ndarray:
        if self.q is None:
            self.q = np.array(obs["qpos"], dtype=np.float64)
        return self.q


def _batch(obs: dict):
    out = {}
    for k, v in obs.items():
        out[k] = {c: np.asarray(im)[None] for c, im in v.items()} if isinstance(v, dict) else \
            np.asarray(v, dtype=np.float32)[None]
    return out


def _unbatch(x, what: str, ndim: int) -> np.ndarray:
    """The one batch entry of a model output of shape (1, N_JOINTS) or (1, k, N_JOINTS): a wider
    action (a bimanual 14-joint policy) is an error, never cut to its first joints."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != ndim or x.shape[0] != 1 or x.shape[-1] != N_JOINTS:
        expected = f"(1, {'k, ' if ndim == 3 else ''}{N_JOINTS})"
        raise ValueError(f"the policy returned {what} of shape {x.shape}, expected {expected}: "
                         f"was it trained for a {N_JOINTS}-joint arm?")
    return x[0]


def observe(state: ArmState, sources: tuple = ()) -> dict:
    """The policy's observation dict: follower qpos and effort, plus what the sources add."""
    obs = {"qpos": state.qpos.astype(np.float32), "effort": state.effort.astype(np.float32)}
    for src in sources:
        obs.update(src.read())
    return obs


class ControllerPolicy:
    """The actjax runtime in the loop: a jitted `ctrl.step(params, carry, obs)` (temporal
    ensembling or chunk execution, as the checkpoint's runtime config says), batch of one."""

    def __init__(self, policy):
        self.policy = policy
        self.ctrl = policy.controller()
        # jitted with the carry donated; the weights compiled in when its infer_chunk has them
        if policy.frozen:
            self._step = self.ctrl.jitted(policy.params)
        else:
            jitted = self.ctrl.jitted()
            self._step = lambda carry, obs: jitted(policy.params, carry, obs)
        self.carry = None
        self.reset()

    def reset(self) -> None:
        self.carry = self.ctrl.init(1)

    def warmup(self, obs: dict, n: int = 3) -> float:
        """Compile and run a few steps before torque-on; returns the compile+first-call seconds."""
        t = time.perf_counter()
        self(obs)
        first = time.perf_counter() - t
        for _ in range(n - 1):
            self(obs)
        self.reset()
        return first

    def __call__(self, obs: dict) -> np.ndarray:
        self.carry, action = self._step(self.carry, _batch(obs))
        return _unbatch(action, "an action", 2)


class ThreadedChunkPolicy:
    """Chunk execution with inference on its own thread, for a model slower than a tick.

    The loop never waits on the model: it executes the newest chunk at the offset of the tick whose
    observation it was computed from (chunk[k - k_obs]: an inference that takes two ticks starts
    its chunk at index 2); a new inference on the current observation is started as soon as the
    previous one finished and `refresh_every` ticks of the chunk have been used. Until the first
    chunk arrives it holds the present position (an inference longer than the Bus Watchdog period
    on the loop thread would trip the servos); past the chunk's end it holds the last action. An
    exception in the worker is raised on the loop's next call.
    """

    def __init__(self, infer_chunk: Callable[[dict], np.ndarray], refresh_every: int = 1):
        self.infer_chunk = infer_chunk
        self.refresh_every = max(1, refresh_every)
        self._lock = threading.Lock()
        self._request = threading.Event()
        self._stop = threading.Event()
        self._pending = None
        self._busy = False
        self._error: Exception | None = None
        self._generation = 0  # a reset discards the inference in flight
        self._thread = threading.Thread(target=self._work, daemon=True, name="chunk-inference")
        self._thread.start()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self._generation += 1
            self.k = 0
            self.chunk = None
            self.k_chunk = 0
            self.latencies_ms: list[float] = []

    def warmup(self, obs: dict) -> float:
        """Compile and run one inference on the calling thread before torque-on; returns seconds."""
        t = time.perf_counter()
        _unbatch(self.infer_chunk(_batch(obs)), "a chunk", 3)
        return time.perf_counter() - t

    def _work(self) -> None:
        while not self._stop.is_set():
            if not self._request.wait(0.1):
                continue
            self._request.clear()
            with self._lock:
                obs, k_obs, generation = self._pending
            t = time.perf_counter()
            try:
                chunk = _unbatch(self.infer_chunk(_batch(obs)), "a chunk", 3)
            except Exception as e:  # handed to the loop thread, which stops on it
                with self._lock:
                    self._error, self._busy = e, False
                continue
            with self._lock:
                if generation == self._generation and (self.chunk is None or k_obs >= self.k_chunk):
                    self.latencies_ms.append((time.perf_counter() - t) * 1e3)
                    self.chunk, self.k_chunk = chunk, k_obs
                self._busy = False

    def __call__(self, obs: dict) -> np.ndarray:
        with self._lock:
            if self._error is not None:
                raise self._error
            if not self._busy and (self.chunk is None or self.k - self.k_chunk >= self.refresh_every - 1):
                self._pending = (obs, self.k, self._generation)  # chunk[i] is the action for tick k + i
                self._busy = True
                self._request.set()
            if self.chunk is None:
                action = np.asarray(obs["qpos"], dtype=np.float64)
            else:
                action = self.chunk[min(self.k - self.k_chunk, len(self.chunk) - 1)]
            self.k += 1
        return action

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)


# -- safety ------------------------------------------------------------------------------------


@dataclasses.dataclass
class SafetyCounts:
    """Ticks on which each clamp changed the target."""

    n_joints: int
    ticks: int = 0  # targets filtered
    nonfinite: int = 0
    limit: int = 0  # any joint beyond a limit
    step: int = 0
    gripper_current: int = 0
    below_limit: list[int] = dataclasses.field(default_factory=list)  # per joint, target < lower limit
    above_limit: list[int] = dataclasses.field(default_factory=list)  # per joint, target > upper limit

    def __post_init__(self) -> None:
        self.below_limit = self.below_limit or [0] * self.n_joints
        self.above_limit = self.above_limit or [0] * self.n_joints


class SafetyFilter:
    """Joint limits, the per-tick step clamp relative to the present position, and a gripper
    squeeze limit: while the gripper sits at its current cap, its goal may lead the present
    position by at most `squeeze_margin` in the squeezing direction (in current-based position
    mode the firmware caps the current; this keeps the position error from winding up so that
    releasing the grasp does not first have to unwind it). Non-finite targets hold position."""

    def __init__(self, arm: ArmConfig, squeeze_margin: float = 0.05, cap_fraction: float = 0.9):
        self.arm = arm
        self.lower, self.upper, self.max_step = arm.lower, arm.upper, arm.max_step
        self.cap_a = None if arm.gripper_goal_current is None else \
            float(units.current_units_to_amp(arm.gripper_goal_current))
        self.squeeze_margin = squeeze_margin
        self.cap_fraction = cap_fraction
        self.counts = SafetyCounts(len(arm.joints))

    def __call__(self, target: np.ndarray, state: ArmState) -> np.ndarray:
        target = np.asarray(target, dtype=np.float64)
        present = state.qpos
        self.counts.ticks += 1
        if target.shape != self.lower.shape or not np.all(np.isfinite(target)):
            self.counts.nonfinite += 1
            return present.copy()
        g = np.clip(target, self.lower, self.upper)
        self.counts.limit += int(np.any(g != target))
        for j in np.flatnonzero(target < self.lower):
            self.counts.below_limit[j] += 1
        for j in np.flatnonzero(target > self.upper):
            self.counts.above_limit[j] += 1
        stepped = np.clip(g, present - self.max_step, present + self.max_step)
        self.counts.step += int(np.any(stepped != g))
        g = stepped
        if self.cap_a is not None and np.isfinite(state.current[6]):
            i = state.current[6]
            if abs(i) >= self.cap_fraction * self.cap_a and np.sign(g[6] - present[6]) == np.sign(i):
                lead = np.clip(g[6] - present[6], -self.squeeze_margin, self.squeeze_margin)
                if lead != g[6] - present[6]:
                    self.counts.gripper_current += 1
                g[6] = present[6] + lead
        return np.clip(g, self.lower, self.upper)

    def warnings(self, min_ticks: int = 10, fraction: float = 0.5) -> list[str]:
        """Joints whose target sat beyond a limit on most ticks: the clamp, not the policy, drove
        them, which usually means the policy was trained on another joint range."""
        c, out = self.counts, []
        if c.ticks < min_ticks:
            return out
        for j, joint in enumerate(self.arm.joints):
            for n, side, limit in ((c.below_limit[j], "below its lower", joint.lower),
                                   (c.above_limit[j], "above its upper", joint.upper)):
                if n > fraction * c.ticks:
                    out.append(f"{joint.name} target {side} limit ({limit:.3f} rad) on {n / c.ticks:.0%} of "
                               f"{c.ticks} ticks, so the goal sat on the limit: was the policy trained for "
                               f"this arm's joint ranges ({self.arm.name})?")
        return out


# -- timing ------------------------------------------------------------------------------------


def wait_until(deadline: float, spin_s: float = 0.0005) -> None:
    """Sleep to just before an absolute perf_counter deadline, then spin the last bit (Linux
    sleep overshoots by ~50-100 us, more under load)."""
    while True:
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            return
        if remaining > spin_s:
            time.sleep(remaining - spin_s)


@dataclasses.dataclass
class LoopStats:
    period_s: float
    starts: list[float] = dataclasses.field(default_factory=list)
    lateness_ms: list[float] = dataclasses.field(default_factory=list)  # tick start - its deadline
    read_ms: list[float] = dataclasses.field(default_factory=list)
    policy_ms: list[float] = dataclasses.field(default_factory=list)
    work_ms: list[float] = dataclasses.field(default_factory=list)  # read..write of the tick
    missed_deadlines: int = 0  # ticks that overran their slot
    skipped_slots: int = 0  # slots dropped to re-align with the schedule
    read_failures: int = 0
    stale_samples: int = 0
    unconfirmed_goals: int = 0  # reads that showed a goal the servos had not taken
    writes: int = 0

    def summary(self) -> dict:
        s = np.asarray(self.starts)
        periods = np.diff(s) * 1e3 if len(s) > 1 else np.zeros(0)
        err = np.abs(periods - self.period_s * 1e3)

        def pct(x, q):
            return float(np.percentile(x, q)) if len(x) else float("nan")

        return {
            "ticks": len(s),
            "achieved_hz": float((len(s) - 1) / (s[-1] - s[0])) if len(s) > 1 else float("nan"),
            "period_ms_mean": float(periods.mean()) if len(periods) else float("nan"),
            "period_err_ms_p50": pct(err, 50), "period_err_ms_p99": pct(err, 99),
            "period_err_ms_max": float(err.max()) if len(err) else float("nan"),
            "lateness_ms_p99": pct(self.lateness_ms, 99),
            "read_ms_p50": pct(self.read_ms, 50), "read_ms_p99": pct(self.read_ms, 99),
            "policy_ms_p50": pct(self.policy_ms, 50), "policy_ms_p99": pct(self.policy_ms, 99),
            "work_ms_p99": pct(self.work_ms, 99),
            "missed_deadlines": self.missed_deadlines, "skipped_slots": self.skipped_slots,
            "read_failures": self.read_failures, "stale_samples": self.stale_samples,
            "unconfirmed_goals": self.unconfirmed_goals, "writes": self.writes,
        }


# -- the loop ------------------------------------------------------------------------------------


@dataclasses.dataclass
class TickRecord:
    k: int
    t: float
    state: ArmState
    obs: dict
    target: np.ndarray  # what the policy / leader asked for
    goal: np.ndarray  # what was written (after the safety filter)


@dataclasses.dataclass(frozen=True)
class Approach:
    """Where `ControlLoop.run` brings the arm after torque-on, before the first tick: the goal
    walks from the present position to `target(state)` at `speed` rad/s (as ALOHA interpolates its
    resets), so a P-controlled joint that sags under gravity still moves smoothly."""

    target: Callable[[ArmState], np.ndarray]
    label: str = "start pose"
    speed: float = 0.3  # rad/s
    timeout_s: float = 30.0  # then the run goes on from wherever the arm got to (and says so)
    settle: bool = False  # also wait for the arm to come to rest


@dataclasses.dataclass
class LoopReport:
    reason: str  # a key of hw.outcome.ENDINGS
    message: str
    stats: dict
    safety: dict
    hardware_errors: dict[int, int]
    parked: bool
    torque_off_failed: list[int]
    start_reached: bool | None = None  # the approach's result; None without one
    warnings: list[str] = dataclasses.field(default_factory=list)
    torque_on: bool = False  # kept on after a normal end (between episodes)

    @property
    def exit_code(self) -> int:
        return outcome.exit_code(self.reason, self.torque_off_failed)

    def outcome(self) -> str:
        """One line: how the run ended, where the arm was left, and the exit code."""
        if self.torque_off_failed:
            arm = f"torque off NOT confirmed by servos {self.torque_off_failed}: check the arm before touching it"
        elif self.torque_on:
            arm = "holding, torque on"
        else:
            arm = ("parked" if self.parked else "not parked") + ", torque off on all servos"
        return f"{self.reason}: {self.message}; {arm}; exit {self.exit_code}"

    def describe(self) -> str:
        s = self.stats
        lines = [f"  {s.get('ticks', 0)} ticks at {s.get('achieved_hz', float('nan')):.2f} Hz; period error p50/p99/max "
                 f"{s.get('period_err_ms_p50', float('nan')):.2f}/{s.get('period_err_ms_p99', float('nan')):.2f}/"
                 f"{s.get('period_err_ms_max', float('nan')):.2f} ms; missed deadlines {s.get('missed_deadlines', 0)}; "
                 f"read failures {s.get('read_failures', 0)}, stale {s.get('stale_samples', 0)}, "
                 f"unconfirmed goals {s.get('unconfirmed_goals', 0)}",
                 f"  safety clamps: { {k: v for k, v in self.safety.items() if k != 'n_joints'} }"]
        if self.start_reached is not None:
            lines.append(f"  approach reached its pose: {self.start_reached}")
        if self.hardware_errors:
            lines.append("  hardware error status: " + "; ".join(
                f"servo {i}: {ct.hardware_error_names(v)} (0x{v:02x})" for i, v in self.hardware_errors.items()))
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


class LoopFault(Exception):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


ObservationHook = Callable[[ArmState], dict]


class ControlLoop:
    """Runs on the calling thread (`run`) or its own (`run_threaded`, with Ctrl-C handled)."""

    def __init__(self, follower: DynamixelBus, policy: TickPolicy | Callable[[dict], np.ndarray], *,
                 hz: float = 50.0, sources: tuple = (), on_tick: Callable[[TickRecord], None] | None = None,
                 max_read_failures: int = 5, watchdog_20ms: int = 10, park: bool = True,
                 park_speed: float = 0.5, park_timeout_s: float = 8.0, rt_priority: int | None = None,
                 check_read_time: bool = True, log: Callable[[str], None] | None = None):
        self.bus = follower
        self.policy = policy
        self.period = 1.0 / hz
        self.sources = tuple(sources)
        self.on_tick = on_tick
        self.max_read_failures = max_read_failures
        self.watchdog_20ms = watchdog_20ms
        self.park = park
        self.park_speed = park_speed
        self.park_timeout_s = park_timeout_s
        self.check_read_time = check_read_time
        self.log = log or (lambda text: None)
        self._armed = False  # torque is on and this loop owns the arm
        self.rt_priority = rt_priority  # SCHED_FIFO priority of the loop thread (Linux), None = normal
        self.rt_status = "not requested"
        self.safety = SafetyFilter(follower.arm)
        self.stats = LoopStats(self.period)
        self.stop_event = threading.Event()  # stop the run (Ctrl-C, request_stop); set while stopping
        self.abort_event = threading.Event()  # cut the park short (a second Ctrl-C)
        self._stop_reason: tuple[str, str] | None = None
        self._last_send: float | None = None  # perf_counter of the last command sent in this run
        self._refusals = 0  # reads in a row that showed a goal not taken

    @property
    def armed(self) -> bool:
        return self._armed

    def observation(self, state: ArmState) -> dict:
        return observe(state, self.sources)

    # -- one tick's pieces ---------------------------------------------------------------------

    def _count_failure(self, e: BusError, failures: int) -> int:
        if isinstance(e, StaleSample):
            self.stats.stale_samples += 1
        else:
            self.stats.read_failures += 1
        failures += 1
        if failures >= self.max_read_failures:
            raise LoopFault("read_failures", f"{failures} reads in a row failed or were stale; last: {e}")
        return failures

    def _check_gap(self) -> None:
        """Before each command: a gap of at least the Bus Watchdog period since the last one means
        the servos' watchdogs have tripped (they stopped and refuse goals), so the run stops."""
        now = time.perf_counter()
        limit_s = self.watchdog_20ms * ct.BUS_WATCHDOG_UNIT_S
        if self.watchdog_20ms and self._last_send is not None and now - self._last_send >= limit_s:
            raise LoopFault("stall", f"nothing was sent to the servos for {(now - self._last_send) * 1e3:.0f} ms, "
                                     f"at least their {limit_s * 1e3:.0f} ms Bus Watchdog: the host stalled (a "
                                     "stopped process, swapping, a blocking call in the loop) and the servos "
                                     "stopped on their own")
        self._last_send = now

    def _confirm_goals(self, state: ArmState) -> None:
        """A read that shows a goal the servos did not take: a tripped Bus Watchdog stops the run at
        once; anything else (a lost sync write) counts, and `max_read_failures` in a row stop it."""
        if not state.refused_goals:
            self._refusals = 0
            return
        self.stats.unconfirmed_goals += 1
        ids = sorted(state.refused_goals)
        tripped = self.bus.tripped_watchdogs(ids)
        if tripped:
            raise LoopFault("stall", f"servos {tripped} tripped their Bus Watchdog (no command for "
                                     f"{self.watchdog_20ms * ct.BUS_WATCHDOG_UNIT_S * 1e3:.0f} ms: the host stalled) "
                                     "and refuse goals")
        self._refusals += 1
        if self._refusals >= self.max_read_failures:
            raise LoopFault("goal_refused", f"servos {ids} did not take the last {self._refusals} goals "
                                            f"(sent, read back: {state.refused_goals})")

    def _read(self, failures: int) -> tuple[ArmState | None, int]:
        self._check_gap()
        try:
            state = self.bus.read_state()
        except (StaleSample, ReadError) as e:
            return None, self._count_failure(e, failures)
        if state.alert_ids:
            raise LoopFault("hardware_error", f"servos {state.alert_ids} report a hardware error (Alert bit)")
        self._confirm_goals(state)
        return state, 0

    def _write(self, goal: np.ndarray, state: ArmState) -> None:
        self._check_gap()
        self.bus.write_goal(goal, state.ticks)

    def _check_reads(self, recent: collections.deque) -> None:
        """Every read of the last READ_WINDOW over READ_BUDGET of the period: the port is slow
        (a latency timer at 16 ms that no sysfs file showed), not the host busy for a moment."""
        if self.check_read_time and len(recent) == recent.maxlen and min(recent) > READ_BUDGET * self.period * 1e3:
            raise LoopFault("slow_bus", slow_read_message(self.bus.port_name, min(recent), len(recent), self.period))

    def _set_realtime(self) -> None:
        """Real-time FIFO scheduling for the calling (loop) thread: on a shared or busy host it is
        what keeps the period error small. Needs CAP_SYS_NICE (root, or `ulimit -r`)."""
        if self.rt_priority is None or self.rt_status.startswith("SCHED_FIFO"):
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            self.rt_status = f"SCHED_FIFO {self.rt_priority}"
        except (PermissionError, OSError, AttributeError) as e:
            self.rt_status = f"normal scheduling (SCHED_FIFO refused: {e}; grant CAP_SYS_NICE or set " \
                             "an rtprio limit in /etc/security/limits.conf)"

    # -- a run -----------------------------------------------------------------------------------

    def arm(self) -> None:
        """Torque on (goal = present first) and the Bus Watchdog. Already armed (a run that kept
        torque, between episodes): re-arm the watchdog, which tripped if the pause was longer than
        its period (the servos then held where they were)."""
        self.bus.reset_freshness()
        if self._armed:
            self.bus.set_watchdog(self.watchdog_20ms)
            return
        self._armed = True  # set first: a torque-on that fails half way still gets torqued off
        self.bus.torque_on(self.watchdog_20ms)

    def run(self, duration_s: float | None = None, max_ticks: int | None = None,
            keep_torque: bool = False, approach: Approach | None = None) -> LoopReport:
        """Torque on (unless already on), the approach if given, the ticks, stop. `keep_torque=True`
        leaves the arm holding after a normal end (between episodes); any fault, Ctrl-C or
        exception, in the approach as in the ticks, still parks or holds and torques off."""
        self._begin()
        return self._run(duration_s, max_ticks, keep_torque, approach)

    def _begin(self) -> None:
        """A new run: no stop requested yet (before the Ctrl-C handler goes in, so none is lost)."""
        self.stop_event.clear()
        self.abort_event.clear()
        self._stop_reason = None

    def _run(self, duration_s: float | None, max_ticks: int | None, keep_torque: bool,
             approach: Approach | None) -> LoopReport:
        self._last_send = None
        self._refusals = 0
        self._set_realtime()
        self.stats = LoopStats(self.period)
        reason, message = "completed", "duration reached"
        started, reached = False, None
        try:
            self.arm()
            started = True
            if approach is not None:
                t, reached = time.perf_counter(), False
                reached = self._walk(approach.target, approach.speed, approach.timeout_s, approach.settle,
                                     self.stop_event)
                if not self.stop_event.is_set():
                    self.log(f"{approach.label} reached in {time.perf_counter() - t:.1f} s" if reached else
                             f"{approach.label} NOT reached in {approach.timeout_s:.0f} s; going on from here")
            if not self.stop_event.is_set():
                if hasattr(self.policy, "reset"):
                    self.policy.reset()
                self._ticks(duration_s, max_ticks)
            if self.stop_event.is_set():
                reason, message = self._stop_reason or ("stopped", "stop requested")
        except LoopFault as f:
            reason, message = f.reason, str(f)
        except KeyboardInterrupt:
            reason, message = "interrupted", "Ctrl-C"
        except BusError as e:  # a unicast command (torque on, the watchdog) failed
            reason, message = "bus_error", str(e)
        except Exception as e:  # anything else: still make the arm safe, then report
            reason, message = "exception", f"{type(e).__name__}: {e}"
        if keep_torque and reason in ("completed", "stopped"):
            try:
                self._hold()  # stays armed: the next run continues with torque on
            except BusError as e:  # the next run's arm() fails on such a bus; say so now
                message += f"; hold failed: {e}"
            return self._report(reason, message, parked=False, failed=[], reached=reached, torque_on=True)
        return self._shutdown(reason, message, started, reached)

    def _ticks(self, duration_s: float | None, max_ticks: int | None) -> None:
        t0 = time.perf_counter() + self.period
        end = None if duration_s is None else t0 + duration_s
        k, slot, failures = 0, 0, 0
        recent_reads: collections.deque = collections.deque(maxlen=READ_WINDOW)
        while not self.stop_event.is_set():
            deadline = t0 + slot * self.period
            if (end is not None and deadline >= end) or (max_ticks is not None and k >= max_ticks):
                return
            wait_until(deadline)
            start = time.perf_counter()
            self.stats.starts.append(start)
            self.stats.lateness_ms.append((start - deadline) * 1e3)
            state, failures = self._read(failures)
            target = None
            if state is not None:
                self.stats.read_ms.append(state.read_ms)
                recent_reads.append(state.read_ms)
                self._check_reads(recent_reads)
                obs = self.observation(state)
                tp = time.perf_counter()
                try:
                    target = self.policy(obs)
                except (ReadError, StaleSample) as e:  # a teleop leader that did not answer
                    failures = self._count_failure(e, failures)
                self.stats.policy_ms.append((time.perf_counter() - tp) * 1e3)
            if target is not None:
                goal = self.safety(target, state)
                self._write(goal, state)
                self.stats.writes += 1
                if self.on_tick is not None:
                    self.on_tick(TickRecord(k, start, state, obs, np.asarray(target), goal))
            done = time.perf_counter()
            self.stats.work_ms.append((done - start) * 1e3)
            k += 1
            slot += 1
            next_deadline = t0 + slot * self.period
            if done > next_deadline:
                self.stats.missed_deadlines += 1
                # start the next tick now; drop only the slots that passed entirely
                behind = int((done - next_deadline) // self.period)
                slot += behind
                self.stats.skipped_slots += behind

    def _walk(self, target_fn: Callable[[ArmState], np.ndarray], speed: float, timeout_s: float,
              settle: bool, until: threading.Event) -> bool:
        """Walk the goal to a (possibly moving) target `target_fn(state)` at `speed` rad/s on the
        loop's period, with the ticks' fault checks. True once the goal is on the target and the
        arm within 0.15 rad of it (and, with `settle`, at rest); False on timeout or `until`."""
        arm = self.bus.arm
        self.bus.reset_freshness()
        deadline = time.perf_counter()
        t_end = deadline + timeout_s
        goal, failures = None, 0
        while time.perf_counter() < t_end and not until.is_set():
            deadline = max(deadline + self.period, time.perf_counter() - self.period)  # no burst after a late tick
            wait_until(deadline)
            state, failures = self._read(failures)
            if state is None:
                continue
            try:
                target = np.clip(np.asarray(target_fn(state), dtype=np.float64), arm.lower, arm.upper)
            except (ReadError, StaleSample) as e:  # a teleop leader that did not answer
                failures = self._count_failure(e, failures)
                continue
            goal = state.qpos.copy() if goal is None else goal
            goal = goal + np.clip(target - goal, -speed * self.period, speed * self.period)
            self._write(goal, state)
            at_rest = not settle or np.all(np.abs(state.qvel) < 0.05)
            if np.allclose(goal, target) and at_rest and np.all(np.abs(target - state.qpos) < 0.15):
                return True
        return False

    def request_stop(self, reason: str = "stopped", message: str = "stop requested") -> None:
        self._stop_reason = (reason, message)
        self.stop_event.set()

    # -- stopping ----------------------------------------------------------------------------

    def _park(self) -> bool:
        """Walk the goal to the sleep pose at `park_speed` rad/s on the normal schedule; True
        when there. The gripper keeps its position. A second Ctrl-C (`abort_event`) cuts it short."""
        arm = self.bus.arm
        grip = []

        def target(state):
            if not grip:
                grip.append(float(state.qpos[-1]))
            return np.array([*arm.sleep_pose, grip[0]])

        return self._walk(target, self.park_speed, self.park_timeout_s, False, self.abort_event)

    def _hold(self) -> None:
        """Goal := present, if the bus still answers (otherwise the last goal stays)."""
        try:
            state = self.bus.read_state()
        except BusError:
            return
        self.bus.write_goal(state.qpos, state.ticks)

    def _release_port(self) -> None:
        # an exception inside an SDK call (a KeyboardInterrupt, a pyserial error) can leave its busy
        # flag set: every later call would then fail with "port busy", torque off included
        if self.bus.port is not None:
            self.bus.port.is_using = False

    def _rearm_if_quiet(self, stalled: bool) -> None:
        """Before a park: after a stall, or if nothing was sent for a watchdog period, the servos
        refuse goals until their tripped watchdog is cleared; clear and re-arm it so the park can
        move them."""
        limit_s = self.watchdog_20ms * ct.BUS_WATCHDOG_UNIT_S
        quiet = self._last_send is None or time.perf_counter() - self._last_send >= limit_s
        if self.watchdog_20ms and (stalled or quiet):
            self.bus.set_watchdog(self.watchdog_20ms)
            self.bus.reset_freshness()
        self._last_send = None

    def release(self, reason: str, message: str) -> LoopReport:
        """Stop an armed loop from outside a run (Ctrl-C or an error between episodes): park or
        hold as `reason` says, torque off, report."""
        return self._shutdown(reason, message, self._armed, None)

    def _shutdown(self, reason: str, message: str, started: bool, reached: bool | None) -> LoopReport:
        self.stop_event.set()  # from here a Ctrl-C cuts the park short
        parked = False
        self._release_port()
        try:
            if started and self.park and outcome.ENDINGS[reason].park:
                self._rearm_if_quiet(stalled=reason == "stall")
                parked = self._park()
                if not parked:
                    message += "; park cut short by a second Ctrl-C" if self.abort_event.is_set() else \
                        f"; park not finished in {self.park_timeout_s:.0f} s"
                    self._hold()
            elif started:
                self._hold()
        except LoopFault as f:
            message += f"; while parking: {f}"
        except (BusError, OSError) as e:
            message += f"; while stopping: {e}"
        except KeyboardInterrupt:  # run() on the main thread: the second Ctrl-C lands here
            message += "; park cut short by a second Ctrl-C"
        finally:
            self._release_port()
            try:
                failed = self.bus.torque_off_all()
            except Exception as e:  # the port itself is gone
                failed = list(self.bus.ids)
                message += f"; torque off failed: {e}"
            self._armed = False
        hw_errors: dict[int, int] = {}
        if reason == "hardware_error":  # read after torque off: a dead servo must not delay that
            try:
                hw_errors = self.bus.hardware_errors()
            except Exception as e:  # noqa: BLE001 - the report says why the status is missing
                message += f"; Hardware Error Status unreadable: {e}"
            if hw_errors:
                message += ": " + "; ".join(f"servo {i} ({self.bus.arm.servo(i).name}) {ct.hardware_error_names(v)}"
                                            for i, v in hw_errors.items())
        return self._report(reason, message, parked=parked, failed=failed, hw_errors=hw_errors, reached=reached)

    def _report(self, reason: str, message: str, *, parked: bool, failed: list[int],
                hw_errors: dict[int, int] | None = None, reached: bool | None = None,
                torque_on: bool = False) -> LoopReport:
        return LoopReport(reason, message, self.stats.summary(), dataclasses.asdict(self.safety.counts),
                          hw_errors or {}, parked, failed, reached, self._warnings(), torque_on)

    def _warnings(self) -> list[str]:
        out = self.safety.warnings()
        s = self.stats
        if len(s.starts) >= 10 and s.missed_deadlines > 0.1 * len(s.starts):
            st = s.summary()
            out.append(f"{s.missed_deadlines} of {len(s.starts)} ticks overran the {self.period * 1e3:.0f} ms period "
                       f"(read p50 {st['read_ms_p50']:.1f} ms, policy p50 {st['policy_ms_p50']:.1f} ms): a policy "
                       "slower than a tick wants --threaded-inference, a busy host --rt-priority")
        return out

    # -- on its own thread, with Ctrl-C ----------------------------------------------------------

    def run_threaded(self, duration_s: float | None = None, max_ticks: int | None = None,
                     keep_torque: bool = False, approach: Approach | None = None) -> LoopReport:
        """The loop on its own thread; Ctrl-C becomes a clean stop request, so a
        KeyboardInterrupt never lands inside an SDK transaction. A second Ctrl-C while stopping
        cuts the park short (hold, torque off)."""
        box: dict = {}

        def target():
            box["r"] = self._run(duration_s, max_ticks, keep_torque, approach)

        thread = threading.Thread(target=target, name="control-50hz")
        # A SIGINT handler that only sets events, instead of a KeyboardInterrupt raised wherever
        # the main thread happens to be: raised between a lock's acquire and the `with` block that
        # releases it (CPython bpo-29988) it can leave an Event's lock held, and the loop thread
        # then hangs setting it. A CI run hung once in the Ctrl-C test before this.
        in_main = threading.current_thread() is threading.main_thread()
        self._begin()
        previous = signal.signal(signal.SIGINT, self._on_sigint) if in_main else None
        try:
            thread.start()
            thread.join()
        finally:
            if in_main:  # None: the old handler was not set from Python; give back the default
                signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
        return box["r"]

    def _on_sigint(self, signum, frame) -> None:
        if self.stop_event.is_set():  # already stopping: cut the park short
            self.abort_event.set()
            return
        self.request_stop("interrupted", "Ctrl-C")
        # os.write, not print: a signal handler must not re-enter a buffered stream
        os.write(2, b"Ctrl-C: stopping, the arm parks; Ctrl-C again cuts the park short\n")
