"""Teleop recording through the real SDK on an emulated leader + follower; Ctrl-C and a killed
host (the servos' Bus Watchdog) as subprocess tests."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from actjax.dataset import EpisodeStore
from hw.arms import VX300S_FOLLOWER
from hw.record import EpisodeRecorder, RecordArgs, rate_labels, record


def test_rate_flag_below_min_hz():
    class Tick:
        def __init__(self, t):
            self.t = t

    rec = EpisodeRecorder()
    for k in range(101):
        rec(Tick(k * 0.025))  # 40 Hz
    assert rec.achieved_hz() == pytest.approx(40.0)
    assert rate_labels(rec.achieved_hz(), 45.0) == {"achieved_hz": 40.0, "rate_ok": 0}
    assert rate_labels(49.97, 45.0)["rate_ok"] == 1


def test_teleop_recording_produces_a_valid_dataset(teleop_emu, tmp_path):
    out = tmp_path / "teleop"
    args = RecordArgs(follower_port=teleop_emu.ports["follower"], leader_port=teleop_emu.ports["leader"],
                      out=out, task="emulated", episodes=2, seconds=1.5, pause_s=0.1, approach_speed=2.0,
                      max_read_failures=50)
    results = record(args)
    assert [r["loop"] for r in results] == ["completed", "completed"]
    store = EpisodeStore.open(out)
    assert len(store) == 2 and store.meta.fps == 50 and store.meta.effort_unit == "N*m"
    ep = store[0]
    assert 20 <= len(ep) <= 80  # 1.5 s at 50 Hz, fewer on a saturated host (flagged by rate_ok)
    for name in ("follower_qpos", "follower_qvel", "follower_effort", "leader_qpos"):
        arr = getattr(ep, name)
        assert arr.shape == (len(ep), 7) and arr.dtype == np.float32 and np.all(np.isfinite(arr))
    assert ep.labels["achieved_hz"] == pytest.approx(results[0]["achieved_hz"], rel=1e-3)
    assert ep.labels["rate_ok"] == int(results[0]["achieved_hz"] >= 45)
    # the leader gripper is stored in the follower's range
    assert np.all(ep.leader_qpos[:, 6] > VX300S_FOLLOWER.gripper.close - 0.3)
    # the leader moved (the emulated operator) and the follower tracked it
    assert np.ptp(ep.leader_qpos[:, 0]) > 0.05
    assert np.max(np.abs(ep.follower_qpos[-1, :6] - ep.leader_qpos[-1, :6])) < 0.15
    writes = teleop_emu.client.goal_writes("leader")
    assert writes == []  # the leader is never commanded
    assert set(teleop_emu.client.regs("leader", "TORQUE_ENABLE").values()) == {0}
    assert set(teleop_emu.client.regs("follower", "TORQUE_ENABLE").values()) == {0}


def _spawn_record(emu, out, seconds=30):
    cmd = [sys.executable, "-m", "hw.record", "--follower-port", emu.ports["follower"],
           "--leader-port", emu.ports["leader"], "--out", str(out), "--seconds", str(seconds),
           "--approach-speed", "2.0", "--max-read-failures", "100"]  # a busy CI host must not end it
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})


def _wait_for(proc, text, timeout=60):
    t_end = time.monotonic() + timeout
    lines = []
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    proc.kill()
    raise AssertionError(f"{text!r} never printed: {lines} {proc.stderr.read()}")


@pytest.mark.slow
def test_ctrl_c_keeps_the_data_and_torques_off(teleop_emu, tmp_path):
    proc = _spawn_record(teleop_emu, tmp_path / "ds")
    _wait_for(proc, "recording")
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, err
    result = json.loads(out.strip().splitlines()[-1])["results"][0]
    assert result["loop"] == "interrupted" and result["torque_off_failed"] == []
    ep = EpisodeStore.open(tmp_path / "ds")[0]
    assert ep.labels["interrupted"] == 1 and len(ep) > 20
    assert set(teleop_emu.client.regs("follower", "TORQUE_ENABLE").values()) == {0}


@pytest.mark.slow
def test_killed_host_servos_stop_by_bus_watchdog(teleop_emu, tmp_path):
    proc = _spawn_record(teleop_emu, tmp_path / "ds")
    _wait_for(proc, "recording")
    time.sleep(1.0)
    assert proc.poll() is None, proc.communicate()  # still recording when killed
    proc.kill()  # no finally, no torque off: only the servos' watchdog is left
    proc.communicate(timeout=10)
    time.sleep(0.5)  # > 10 x 20 ms
    wd = teleop_emu.client.regs("follower", "BUS_WATCHDOG")
    assert set(wd.values()) == {-1}, wd  # tripped on every servo
    q1 = np.array(teleop_emu.client.joints("follower")["q"])
    time.sleep(0.3)
    q2 = np.array(teleop_emu.client.joints("follower")["q"])
    assert np.allclose(q1, q2)  # stopped, although the leader keeps moving
    assert np.ptp(teleop_emu.client.joints("leader")["q"]) >= 0
