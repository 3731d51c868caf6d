"""The emulator's MuJoCo backend: the real SDK drives sim/'s ViperX-300s in the foam_stop scene."""

import time

import numpy as np
import pytest

pytest.importorskip("sim.tasks")

from bus_reads import read_ok  # noqa: E402

from hw.arms import VX300S_SIM  # noqa: E402
from hw.bus import DynamixelBus  # noqa: E402
from hw.emulator import EmulatorProcess  # noqa: E402
from hw.emulator.process import mujoco_follower_bus  # noqa: E402
from hw.sources import EmulatorObjectPose  # noqa: E402


@pytest.mark.slow
def test_sdk_drives_the_mujoco_arm():
    with EmulatorProcess([mujoco_follower_bus("foam_stop", seed=3)], latency_ms=1.0) as emu:
        bus = DynamixelBus(emu.ports["follower"], VX300S_SIM).open()
        bus.configure()
        s = read_ok(bus, tries=20)
        assert np.allclose(s.qpos, emu.client.joints("follower")["q"], atol=0.02)  # limp: it may settle
        bus.torque_on(watchdog_20ms=0)
        target = np.array([0.2, -0.9, 1.2, 0.0, -0.3, 0.0, 0.0])  # lift off the sleep pose
        for _ in range(90):
            s = read_ok(bus, tries=20)
            bus.write_goal(target, s.ticks)
            time.sleep(0.02)
        assert np.allclose(s.qpos[:2], target[:2], atol=0.05)  # it moved in MuJoCo
        # holding the arm against gravity: the shoulder carries sim's motor torque, and the bus
        # reports it (k_t x current of master + shadow) as the simulation applies it
        time.sleep(0.3)
        s = read_ok(bus, tries=20)
        tau = np.array(emu.client.joints("follower")["current"]) * np.array(
            [VX300S_SIM.servo(j.master_id).model.torque_constant for j in VX300S_SIM.joints])
        assert abs(s.effort[1]) > 0.3
        assert s.effort[1] == pytest.approx(tau[1], abs=0.3)
        pose = EmulatorObjectPose(emu.control_path)
        assert pose.spec() == {"env_state": (3,)} and np.all(np.isfinite(pose.read()["env_state"]))
        info = emu.client.call("backend", bus="follower")
        assert info["task"] == "FoamStop" and "success" in info["metrics"]
        assert bus.torque_off_all() == []
        bus.close()

