"""foam_stop: jitted reset/step, shapes, finite scripted episodes, randomisation, hidden heights,
scripted-demo success and the contact in the effort reading at every height."""

import numpy as np
import pytest
import task_checks as checks

from sim.wrench import episode_wrench

NAME = "foam_stop"
pytestmark = pytest.mark.slow  # compiles the task's rollout program once per session


def test_reset_and_step_are_jitted_with_architecture_shapes(demos, resets):
    task, states = resets(NAME)
    checks.check_reset_step_shapes(task, states)
    checks.check_rollout_finite(demos(NAME))  # the rollout scans the jitted step


def test_pose_is_randomised_and_height_hidden(resets):
    task, states = resets(NAME)
    pose = checks.check_pose_randomised(task, states)
    modes = np.asarray(states.info["height_mode"])
    checks.check_mode_proportions(modes, [1 / 3] * 3)
    # the block really is where env_state says, at the hidden height
    bid = task.mj_model.body("foam_base").id
    placed = np.asarray(states.info["model_fields"]["body_pos"][:, bid])
    np.testing.assert_allclose(placed[:, :2], pose[:, :2], atol=1e-6)
    np.testing.assert_allclose(placed[:, 2], np.asarray(task.config.heights)[modes], atol=1e-6)
    # env_state carries nothing about the height: same distribution in every mode
    assert task.env_state_dim == 3
    for i in range(3):
        assert abs(pose[modes == i, 0].mean() - task.config.center[0]) < 0.01


def test_scripted_operator_stops_at_light_contact(demos):
    d = demos(NAME)
    checks.check_demo_success(d)
    m = d["metrics"]
    lo, hi = d["task"].config.force_band
    ok = m["success"]
    assert ((m["force"][ok] > lo) & (m["force"][ok] < hi)).all()
    assert (m["max_compression"] < d["task"].config.max_compression).all()


def test_effort_registers_the_contact_at_every_height(demos):
    """The effort reading, gravity removed through the wrench proxy (J^T)^+ (tau - g), shows the
    tool pressing down at rest on every block height, and nothing while hovering above it."""
    d = demos(NAME)
    task, traj, modes = d["task"], d["traj"], d["modes"]
    z_above = max(task.config.heights) + d["rollout"].teleop.config.approach_clearance  # hover
    leader_z = np.asarray(task.kinematics.fk(traj["leader_qpos"])[0])[..., 2]
    for i in range(len(modes)):
        t1 = int(np.argmax(leader_z[i] < z_above - 0.002))  # the leader starts to descend
        idx = np.r_[t1 - 6:t1, task.episode_steps - 25:task.episode_steps]  # hover | rest
        w = episode_wrench(traj["follower_qpos"][i, idx], traj["follower_effort"][i, idx],
                           model=task.mj_model)
        hover, rest = w[:6, 2].mean(), w[6:, 2].mean()
        # measured on these 12 demos under the defaults (the motor model's joint friction): hover
        # -3.1 ... +1.8 N, rest -4.5 ... -9.7 N (true foam force 6.5-10.3 N). Friction holds part
        # of the arm's weight, in either direction depending on how it came to rest, which the
        # quasi-static proxy reads as force: hence the hover band (under the sysID law without
        # friction it was -0.7 +- 0.5 N); the contact itself stands 5.9 N or more above it
        assert abs(hover) < 5.0, (i, modes[i], hover)
        assert rest - hover < -2.5, (i, modes[i], hover, rest, d["metrics"]["force"][i])
