"""The implicit cue comes from the physics: replaying a demo's *leader* trajectory open loop
succeeds as the demo did (the follower's lag under contact is reproduced by the servos, not
written into the data), while commanding the follower's own trajectory does not reproduce the
contact (the follower then lags its recorded self again)."""

import numpy as np
import pytest

from sim.servo import TWO_PI

pytestmark = pytest.mark.slow
TICK = TWO_PI / 4096


@pytest.mark.parametrize("name", ["foam_stop", "bottle_press"])
def test_leader_replay_succeeds_like_the_demo(demos, name):
    d = demos(name)
    traj, metrics, modes = d["rollout"].run(d["keys"], leader=d["traj"]["leader_qpos"], noise_seed=1)
    np.testing.assert_array_equal(modes, d["modes"])  # same worlds, same hidden modes
    k_demo, k_rep = int(d["metrics"]["success"].sum()), int(metrics["success"].sum())
    assert abs(k_rep - k_demo) <= 1, (k_demo, k_rep)
    # the follower moves as in the demo (a few encoder ticks at most) ...
    assert np.abs(traj["follower_qpos"] - d["traj"]["follower_qpos"]).max() < 5 * TICK
    # ... while the effort reading carries fresh sensor noise (it is a measurement, not a copy)
    assert np.abs(traj["follower_effort"] - d["traj"]["follower_effort"]).max() > 0


def test_follower_replay_loses_the_foam_equilibrium(demos):
    """Commanding the recorded follower joints: the follower lags its recorded self again (gravity
    sag, foam reaction), so the demo's resting contact force is not reproduced."""
    d = demos("foam_stop")
    traj, metrics, _ = d["rollout"].run(d["keys"], leader=d["traj"]["follower_qpos"])
    f_demo = d["metrics"]["force"]
    f_rep = metrics["force"]
    assert np.abs(f_rep - f_demo).mean() > 0.5 * f_demo.mean(), (f_demo, f_rep)
