"""Device rules of the emulated servos, checked in-process (no pty) on packets."""

import time

import pytest

from hw import control_table as ct
from hw import protocol as p
from hw.emulator.process import follower_bus
from hw.emulator.server import EmulatorServer


@pytest.fixture
def arm_bus():
    return EmulatorServer({"buses": [follower_bus()]}).buses["follower"]


def send(bus, dxl_id, inst, params=b"", t=None):
    pkt = p.PacketParser().feed(p.build_packet(dxl_id, inst, params))[0]
    replies = bus.handle(pkt, time.perf_counter() if t is None else t)
    return [p.PacketParser().feed(r.data)[0] for r in replies]


def write(bus, dxl_id, item, value, t=None):
    return send(bus, dxl_id, p.WRITE, p.le_bytes(item.address, 2) + p.le_bytes(value, item.size), t)


def test_ping_read_and_error_byte(arm_bus):
    (st,) = send(arm_bus, 4, p.PING)
    assert st.error == 0 and p.le_value(st.params[1:3]) == ct.MODEL_XM540_W270
    assert send(arm_bus, 42, p.PING) == []  # no such servo: silence


def test_eeprom_locked_while_torque_on_and_read_only(arm_bus):
    (st,) = write(arm_bus, 1, ct.TORQUE_ENABLE, 1)
    assert st.error == 0
    (st,) = write(arm_bus, 1, ct.OPERATING_MODE, 4)
    assert st.error == p.ERR_ACCESS
    (st,) = write(arm_bus, 1, ct.PRESENT_POSITION, 7)
    assert st.error == p.ERR_ACCESS


def test_goal_outside_limit_refused_on_write_dropped_on_sync_write(arm_bus):
    write(arm_bus, 2, ct.MAX_POSITION_LIMIT, 2867)
    (st,) = write(arm_bus, 2, ct.GOAL_POSITION, 3000)
    assert st.error == p.ERR_DATA_LIMIT
    send(arm_bus, p.BROADCAST_ID, p.SYNC_WRITE, bytes([116, 0, 4, 0, 2]) + p.le_bytes(3000, 4))
    assert arm_bus.servos[2].get(ct.GOAL_POSITION) != 3000
    assert arm_bus.writes[-1]["error"] == p.ERR_DATA_LIMIT  # logged, but invisible to the host


def test_shadow_follows_master_through_secondary_id(arm_bus):
    write(arm_bus, 3, ct.SECONDARY_ID, 2)
    assert write(arm_bus, 2, ct.GOAL_CURRENT, 123)[0].dxl_id == 2  # one status, from the master
    assert arm_bus.servos[3].get(ct.GOAL_CURRENT) == 123
    send(arm_bus, p.BROADCAST_ID, p.SYNC_WRITE, bytes([116, 0, 4, 0, 2]) + p.le_bytes(2000, 4))
    assert arm_bus.servos[3].get(ct.GOAL_POSITION) == 2000


def test_overload_sets_alert_cuts_torque_until_reboot(arm_bus):
    write(arm_bus, 4, ct.TORQUE_ENABLE, 1)
    arm_bus.set_fault(4, "overload")
    (st,) = send(arm_bus, 4, p.READ, bytes([70, 0, 1, 0]))
    assert st.error & p.ERRBIT_ALERT and st.params[1] == ct.HW_OVERLOAD
    write(arm_bus, 4, ct.TORQUE_ENABLE, 1)
    assert arm_bus.servos[4].get(ct.TORQUE_ENABLE) == 0  # cannot re-enable after a shutdown
    send(arm_bus, 4, p.REBOOT)
    assert arm_bus.servos[4].get(ct.HARDWARE_ERROR_STATUS) == 0


def test_bus_watchdog_trips_and_stops_the_servo(arm_bus):
    t = time.perf_counter()
    write(arm_bus, 1, ct.TORQUE_ENABLE, 1, t)
    write(arm_bus, 1, ct.BUS_WATCHDOG, 5, t)  # 100 ms
    send(arm_bus, p.BROADCAST_ID, p.SYNC_WRITE, bytes([116, 0, 4, 0, 1]) + p.le_bytes(3000, 4), t)
    arm_bus.update(t + 0.3)  # host silent for 300 ms
    sv = arm_bus.servos[1]
    assert sv.get(ct.BUS_WATCHDOG) == -1
    assert sv.get(ct.GOAL_POSITION) != 3000  # stopped where it was
    (st,) = write(arm_bus, 1, ct.GOAL_POSITION, 2100, t + 0.31)
    assert st.error == p.ERR_DATA_RANGE
    write(arm_bus, 1, ct.BUS_WATCHDOG, 0, t + 0.32)
    (st,) = write(arm_bus, 1, ct.GOAL_POSITION, 2100, t + 0.33)
    assert st.error == 0


def test_crc_error_answered(arm_bus):
    raw = bytearray(p.build_packet(1, p.PING))
    raw[-1] ^= 1
    (pkt,) = p.PacketParser().feed(bytes(raw))
    (st,) = [p.PacketParser().feed(r.data)[0] for r in arm_bus.handle(pkt, time.perf_counter())]
    assert st.error == p.ERR_CRC
