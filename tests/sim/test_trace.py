"""sim.trace: the physics it traces in (its own command line; the traces themselves run the
evaluation and demo programs that tests/sim/test_eval.py and test_record.py cover)."""

import pytest

from sim import trace
from sim.sweep import SettingError


def test_traces_run_in_the_physics_of_a_swept_point():
    """--task-set gives the demos, replays and policies a swept point's physics (sim.sweep's
    FIELD=VALUE), so a sweep's outcome can be looked at in the physics it ran in."""
    task = trace.build_task("board_wipe", ["servo.position_p_gain=400"])
    assert task.config.servo.position_p_gain == (400.0,) * 7
    assert trace.build_task("board_wipe").config.servo.position_p_gain != (400.0,) * 7


def test_a_setting_the_task_cannot_take_is_refused_before_any_simulation():
    with pytest.raises(SettingError, match="latency_ticks"):
        trace.main(["--task", "board_wipe", "--task-set", "servo.latency_ticks=2"])
