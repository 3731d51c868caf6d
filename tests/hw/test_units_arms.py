"""Unit conversions and arm configs."""

import numpy as np
import pytest

from hw import units
from hw.arms import JOINT_NAMES, VX300S_FOLLOWER, WX250S_LEADER, leader_to_follower


def test_position_velocity_current_units():
    assert units.ticks_to_rad(2048) == 0.0
    assert units.ticks_to_rad(3072) == pytest.approx(np.pi / 2)
    assert units.rad_to_ticks(np.pi / 2) == 3072
    assert units.vel_units_to_rad_s(131) == pytest.approx(np.pi, rel=2e-3)  # Velocity_Limit 131 = pi rad/s
    assert units.current_units_to_amp(1000) == pytest.approx(2.69)
    assert units.current_units_to_nm(1000, units.XM540_W270) == pytest.approx(2.69 * 10.6 / 4.4)
    assert units.current_units_to_nm(-1000, units.XM430_W350) == pytest.approx(-2.69 * 4.1 / 2.3)
    with pytest.raises(ValueError, match="Present Load"):
        units.current_units_to_nm(10, units.XL430_W250)
    assert units.to_signed(4294967165, 4) == -131


def test_follower_layout():
    arm = VX300S_FOLLOWER
    assert arm.ids == tuple(range(1, 10))
    assert [j.name for j in arm.joints] == list(JOINT_NAMES)
    assert arm.master_ids == (1, 2, 4, 6, 7, 8, 9)
    assert {j.name: j.shadow_id for j in arm.joints if j.shadow_id} == {"shoulder": 3, "elbow": 5}
    assert arm.servo(3).secondary_id == 2 and arm.servo(5).secondary_id == 4
    shoulder = arm.joints[1]
    assert shoulder.lower == pytest.approx(units.ticks_to_rad(841)) and shoulder.upper == pytest.approx(
        units.ticks_to_rad(2867))
    assert arm.servo(1).model is units.XM540_W270 and arm.servo(9).model is units.XM430_W350
    assert np.all(arm.lower < arm.upper)
    # the sleep pose is inside the limits (the park target must be reachable)
    sleep = np.array([*arm.sleep_pose, arm.gripper.open])
    assert np.all(sleep >= arm.lower - 2e-3) and np.all(sleep <= arm.upper)


def test_gripper_mapping_leader_to_follower():
    lq = np.zeros(7)
    lq[6] = WX250S_LEADER.gripper.open
    assert leader_to_follower(lq)[6] == pytest.approx(VX300S_FOLLOWER.gripper.open)
    lq[6] = WX250S_LEADER.gripper.close
    assert leader_to_follower(lq)[6] == pytest.approx(VX300S_FOLLOWER.gripper.close)
    lq[:6] = [0.1, -0.2, 0.3, 0.4, -0.5, 0.6]
    assert np.allclose(leader_to_follower(lq)[:6], lq[:6])  # arm joints 1:1


def test_gripper_current_mode():
    assert VX300S_FOLLOWER.gripper_mode == 5 and VX300S_FOLLOWER.gripper_goal_current == 300
    assert WX250S_LEADER.torque_on is False
