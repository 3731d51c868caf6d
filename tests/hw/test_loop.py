"""The 50 Hz loop: pacing (fake clock), safety over every write, faults, torque off."""

import numpy as np
import pytest

from hw import loop as loop_mod
from hw.arms import VX300S_FOLLOWER
from hw.bus import ArmState
from hw.loop import ControlLoop, HoldPolicy, SafetyFilter, ThreadedChunkPolicy

# -- pacing against a fake clock -----------------------------------------------------------------


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def perf_counter(self):
        return self.t

    def wait_until(self, deadline, spin_s=0.0):
        self.t = max(self.t, deadline)


class FakeBus:
    """Reads take `read_s` of fake time; tick 7 takes 45 ms (two slots)."""

    arm = VX300S_FOLLOWER
    ids = list(VX300S_FOLLOWER.ids)
    port = None

    def __init__(self, clock, read_s=0.003):
        self.clock, self.read_s, self.n = clock, read_s, 0
        self.torque = False

    def reset_freshness(self):
        pass

    def torque_on(self, wd):
        self.torque = True

    def torque_off_all(self):
        self.torque = False
        return []

    def read_state(self):
        self.n += 1
        self.clock.t += 0.045 if self.n == 7 else self.read_s
        q = np.array([0.0, -1.85, 1.55, 0.0, 0.8, 0.0, 1.0])
        return ArmState(self.clock.t, q, np.zeros(7), np.zeros(7), np.zeros(7),
                        {i: 2048 for i in self.ids}, {}, self.read_s * 1e3)

    def write_goal(self, q, present):
        return q

    def hardware_errors(self):
        return {}


def test_deadline_pacing_counts_missed_and_keeps_absolute_schedule(monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr(loop_mod.time, "perf_counter", clock.perf_counter)
    monkeypatch.setattr(loop_mod, "wait_until", clock.wait_until)
    bus = FakeBus(clock)
    loop = ControlLoop(bus, HoldPolicy(), park=False)
    report = loop.run(max_ticks=50)
    starts = np.array(loop.stats.starts)
    assert report.reason == "completed" and not bus.torque
    assert report.stats["missed_deadlines"] == 1 and report.stats["skipped_slots"] == 1
    # every start is on the 20 ms grid (absolute deadlines, no drift from the 3 ms of work),
    # except the one right after the overrun, which starts as soon as the overrun ends
    offsets = (starts - starts[0]) / 0.02
    late = np.abs(offsets - np.round(offsets)) > 1e-6
    assert late.sum() == 1 and np.flatnonzero(late)[0] == 7
    assert report.stats["ticks"] == 50


def test_threaded_chunk_policy_executes_each_chunk_at_its_observation_tick():
    """Chunk entry i of an inference on the observation of tick k is the action for tick k + i,
    however long the inference takes: here every chunk entry names its tick."""
    import time

    def slow_infer(obs):
        time.sleep(0.03)  # 1.5 ticks of latency
        k = float(obs["qpos"][0, 0])
        return (k + np.arange(20.0))[None, :, None].repeat(7, axis=2)

    pol = ThreadedChunkPolicy(slow_infer, refresh_every=3)
    actions = []
    for k in range(40):
        actions.append(pol({"qpos": np.full(7, k, np.float32)})[0])
        time.sleep(0.02)
    pol.close()
    assert actions == list(range(40))
    assert len(pol.latencies_ms) >= 5  # the worker kept refreshing while the loop ran on


# -- safety filter -------------------------------------------------------------------------------


def _state(q, current=None):
    return ArmState(0.0, np.asarray(q, float), np.zeros(7), np.zeros(7),
                    np.zeros(7) if current is None else np.asarray(current, float), {}, {}, 0.0)


def test_safety_filter_limits_step_nan_and_gripper_squeeze():
    f = SafetyFilter(VX300S_FOLLOWER)
    q = np.array([0.0, -1.0, 1.0, 0.0, 0.5, 0.0, 1.0])
    g = f(np.full(7, 50.0), _state(q))
    assert np.all(g <= VX300S_FOLLOWER.upper) and np.all(np.abs(g - q) <= VX300S_FOLLOWER.max_step + 1e-12)
    assert np.array_equal(f(np.full(7, np.nan), _state(q)), q)  # hold on a bad target
    assert f.counts.nonfinite == 1 and f.counts.step == 1
    # gripper at its current cap while closing further: goal leads present by <= squeeze margin
    cap = 300 * 2.69e-3
    target = q.copy()
    target[6] = 0.9  # closing (towards 0.6197), negative direction
    g = f(target, _state(q, current=[0, 0, 0, 0, 0, 0, -cap]))
    assert g[6] == pytest.approx(1.0 - 0.05)
    target[6] = 1.05  # opening is never held back
    assert f(target, _state(q, current=[0, 0, 0, 0, 0, 0, -cap]))[6] == pytest.approx(1.05)


# -- on the emulated bus ---------------------------------------------------------------------


def _check_every_goal_write(client, bus):
    writes = client.goal_writes("follower")
    assert writes, "no goal written"
    joint_of = {j.master_id: k for k, j in enumerate(VX300S_FOLLOWER.joints)}
    for w in writes:
        k = joint_of[w["id"]]
        assert bus.tick_lo[k] <= w["value"] <= bus.tick_hi[k], w
        if w["recent"]:  # within the step clamp of a position the servo reported
            assert min(abs(w["value"] - p) for p in w["recent"]) <= bus.step_ticks[k], w
    return writes


class WildPolicy:
    """Jumps far outside the limits, sometimes NaN."""

    def __init__(self):
        self.rng = np.random.default_rng(0)
        self.k = 0

    def reset(self):
        self.k = 0

    def __call__(self, obs):
        self.k += 1
        if self.k % 17 == 0:
            return np.full(7, np.nan)
        return self.rng.uniform(-6, 6, 7)


def test_loop_never_commands_outside_limits_or_step(emu, bus):
    loop = ControlLoop(bus, WildPolicy(), watchdog_20ms=25, max_read_failures=50)  # busy CI host
    report = loop.run(duration_s=2.0)
    assert report.reason == "completed", report.describe()
    assert report.stats["ticks"] > 40 and report.safety["step"] > 0 and report.safety["nonfinite"] > 0
    writes = _check_every_goal_write(emu.client, bus)
    assert len(writes) > 7 * 40
    assert report.parked and report.torque_off_failed == []
    assert set(emu.client.regs("follower", "TORQUE_ENABLE").values()) == {0}
    assert set(emu.client.regs("follower", "BUS_WATCHDOG").values()) == {25}  # armed during the run


@pytest.mark.parametrize("fault,expect", [
    (dict(dxl_id=5, kind="silent"), "read_failures"),
    (dict(dxl_id=7, kind="bad_crc"), "read_failures"),
    (dict(dxl_id=4, kind="overload"), "hardware_error"),
])
def test_faults_stop_the_loop_and_torque_off(emu, bus, fault, expect):
    n = [0]

    def policy(obs):
        n[0] += 1
        if n[0] == 10:
            emu.client.fault("follower", **fault)
        return obs["qpos"] + 0.01

    report = ControlLoop(bus, policy, watchdog_20ms=25).run(duration_s=3.0)
    assert report.reason == expect, report.describe()
    assert report.stats["ticks"] < 100  # stopped early, not at the end of the duration
    torque = emu.client.regs("follower", "TORQUE_ENABLE")
    if fault["kind"] == "silent":
        assert report.torque_off_failed == [5]  # a dead servo cannot confirm; the report says so
        assert all(v == 0 for i, v in torque.items() if i != 5)
    elif fault["kind"] == "bad_crc":
        # the write reached servo 7 but its corrupt status cannot confirm it; reported honestly
        assert report.torque_off_failed == [7] and set(torque.values()) == {0}
    else:
        assert report.torque_off_failed == [] and set(torque.values()) == {0}
    if fault["kind"] == "overload":
        assert report.hardware_errors == {4: 0x20} and not report.parked
    _check_every_goal_write(emu.client, bus)


def test_late_reply_is_survived(emu, bus):
    n = [0]

    def policy(obs):
        n[0] += 1
        if n[0] == 10:
            emu.client.fault("follower", 1, "late", delay_ms=60, count=1)
        return obs["qpos"]

    report = ControlLoop(bus, policy, watchdog_20ms=25, park=False, max_read_failures=50).run(duration_s=1.5)
    assert report.reason == "completed", report.describe()
    assert report.stats["read_failures"] + report.stats["stale_samples"] >= 1
    _check_every_goal_write(emu.client, bus)


def test_exception_in_policy_parks_and_torques_off(emu, bus):
    n = [0]

    def policy(obs):
        n[0] += 1
        if n[0] == 5:
            raise RuntimeError("model blew up")
        return obs["qpos"]

    report = ControlLoop(bus, policy, watchdog_20ms=25).run(duration_s=3.0)
    assert report.reason == "exception" and "model blew up" in report.message
    assert set(emu.client.regs("follower", "TORQUE_ENABLE").values()) == {0}
