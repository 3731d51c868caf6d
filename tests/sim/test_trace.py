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


def test_two_seeds_of_one_variant_are_traced_under_their_own_names():
    """Tracing seeds of one variant side by side (why one seed fails) keeps both: the sources are
    named by seed where a variant repeats, by the variant alone elsewhere."""
    assert trace.run_labels([("act_tau", 0), ("act_tau", 2), ("act", 0)]) == [
        "act_tau seed 0", "act_tau seed 2", "act"]
    with pytest.raises(trace.TraceError, match="same variant and seed"):
        trace.run_labels([("act_tau", 0), ("act_tau", 0)])
    # and each gets a colour of its own, none a named source's
    colors = trace.source_colors(["demo", "replay_follower", "act_tau seed 0", "act_tau seed 2"])
    assert len(set(colors.values())) == 4 and colors["demo"] == trace.COLORS["demo"]


def test_a_checkpoint_step_the_run_lacks_is_refused_before_any_simulation(tmp_path):
    """--step traces every run at that checkpoint (e.g. the last step, where success and the
    validation minimum part); a step a run does not have is refused by name, with the steps it
    has, before a demo is rolled out or anything compiles."""
    from actjax.checkpoint import CheckpointError
    from tests.sim.test_eval import _near_home_stats, _save_run, _tiny_config

    cfg = _tiny_config()
    run = _save_run(tmp_path, cfg, _near_home_stats(cfg), steps=(1, 2), best=1)
    with pytest.raises(CheckpointError, match=r"no checkpoint of step 5 .* steps \[1, 2\]"):
        trace.main(["--runs", str(run), "--step", "5", "--out", str(tmp_path / "trace")])
    assert not (tmp_path / "trace").exists()
