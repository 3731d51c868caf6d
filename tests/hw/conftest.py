"""Fixtures: the servo emulator in a child process (pty), a configured follower bus on it."""

import pytest

from hw.arms import VX300S_FOLLOWER
from hw.bus import DynamixelBus
from hw.emulator import EmulatorProcess
from hw.emulator.process import follower_bus, leader_bus


@pytest.fixture
def emu():
    """A fresh follower bus emulator (1 Mbps, 1 ms latency timer) per test: faults are stateful."""
    with EmulatorProcess([follower_bus()], latency_ms=1.0) as e:
        yield e


@pytest.fixture
def teleop_emu():
    with EmulatorProcess([follower_bus(), leader_bus()], latency_ms=1.0) as e:
        yield e


@pytest.fixture
def bus(emu):
    b = DynamixelBus(emu.ports["follower"], VX300S_FOLLOWER).open()
    b.configure()
    yield b
    b.close()

