"""foam_stop: jitted reset/step, shapes, finite scripted episodes, randomisation, hidden heights,
scripted-demo success, the contact in the effort reading at every height and the failure causes."""

import numpy as np
import pytest
import task_checks as checks

from sim.tasks import make
from sim.wrench import episode_wrench

NAME = "foam_stop"
# the slow tests compile the task's rollout program once per session


@pytest.mark.slow
def test_reset_and_step_are_jitted_with_architecture_shapes(demos, resets):
    task, states = resets(NAME)
    checks.check_reset_step_shapes(task, states)
    checks.check_rollout_finite(demos(NAME))  # the rollout scans the jitted step


@pytest.mark.slow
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


@pytest.mark.slow
def test_scripted_operator_stops_at_light_contact(demos):
    d = demos(NAME)
    checks.check_demo_success(d)
    m = d["metrics"]
    lo, hi = d["task"].config.force_band
    ok = m["success"]
    assert ((m["force"][ok] > lo) & (m["force"][ok] < hi)).all()
    assert (m["max_compression"] < d["task"].config.max_compression).all()


@pytest.mark.slow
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


def test_failure_causes_name_the_broken_term_once_each():
    """Each failure falls under exactly one cause, the first that holds; the band's edges fail as
    the success definition says (force strictly inside, speed strictly below rest_speed)."""
    task = make(NAME)
    cfg = task.config
    lo, hi = cfg.force_band
    inside, still = (lo + hi) / 2, cfg.rest_speed / 10
    episodes = [  # (force, speed, pushed through, went NaN, success), the cause expected
        ((inside, still, False, False, True), None),
        ((np.nan, np.nan, False, True, False), "simulation NaN"),
        ((0.0, still, True, False, False), "pushed through"),  # also floating: pushed first
        ((lo, still, False, False, False), "floating / stopped short"),
        ((hi, cfg.rest_speed, False, False, False), "pressing too hard"),  # also moving
        ((inside, cfg.rest_speed, False, False, False), "not at rest"),
        ((inside, still, False, False, False), "at rest too briefly"),
    ]
    force, speed, pushed, nan, success = (np.array(col) for col in zip(*(e for e, _ in episodes), strict=True))
    final = {"force": force.astype(np.float32), "tcp_speed": speed.astype(np.float32),
             "pushed_through": pushed, "nan": nan, "in_contact": force > lo,  # as task_metrics
             "max_compression": np.where(pushed, 2 * cfg.max_compression, 0.0).astype(np.float32)}
    causes = task.failure_causes(final, success)
    assert list(causes) == ["simulation NaN", "pushed through", "floating / stopped short",
                            "pressing too hard", "not at rest", "at rest too briefly"]
    for i, (_, want) in enumerate(episodes):
        assert [c for c, v in causes.items() if v[i]] == ([want] if want else []), i
