"""board_wipe: jitted reset/step, shapes, finite scripted episodes, randomised board pose and hidden
height, scripted-demo success (the stroke wiped), and the implicit leader-follower cue (leader replay
wipes like the demo; follower replay presses with about half the force and, by the paper's
criterion, still wipes: no force threshold decides between them). The episodes run under the
settings the defaults move to (conftest.REALISTIC: motor-model servos, camera-like board pose, a
varied operator)."""

import numpy as np
import pytest
import task_checks as checks

from sim.tasks.board_wipe import ERASER_BELOW_TCP, WIPE

NAME = "board_wipe"
pytestmark = pytest.mark.slow  # compiles the task's rollout program once per session


def test_reset_and_step_are_jitted_with_architecture_shapes(demos, resets):
    task, states = resets(NAME)
    checks.check_reset_step_shapes(task, states)
    checks.check_rollout_finite(demos(NAME))  # the rollout scans the jitted step


def test_board_pose_is_randomised_and_height_hidden(resets):
    task, states = resets(NAME)
    cfg = task.config
    pose = checks.check_pose_randomised(task, states)
    modes = np.asarray(states.info["height_mode"])
    checks.check_mode_proportions(modes, [1 / len(cfg.height_offsets)] * len(cfg.height_offsets))
    # the board really is where env_state says, at its hidden height
    bid = task.mj_model.body("board_base").id
    placed = np.asarray(states.info["model_fields"]["body_pos"][:, bid])
    np.testing.assert_allclose(placed[:, :2], pose[:, :2], atol=1e-6)
    offset = placed[:, 2] - cfg.board_height
    np.testing.assert_allclose(offset, np.asarray(cfg.height_offsets)[modes], atol=cfg.height_jitter + 1e-6)
    # env_state is the planar pose only: nothing about the height
    assert task.env_state_dim == 3
    for i in range(len(cfg.height_offsets)):
        assert abs(pose[modes == i, 0].mean() - cfg.center[0]) < 0.01


def test_scripted_operator_wipes_with_force(demos):
    d = demos(NAME)
    checks.check_demo_success(d)
    m, cfg = d["metrics"], d["task"].config
    ok = m["success"]
    np.testing.assert_array_equal(ok, m["wiped"])  # success is the paper's criterion
    assert (m["ink_removed"][ok] == 1.0).all()
    # it pressed while wiping, well above the removal floor F0
    assert (m["wipe_force"][ok] > 5 * cfg.ink_force_floor).all()
    # the operator only ever commands; the force came from the leader going below the surface:
    # during the wipe the leader's TCP is well below where the follower's eraser stops
    tr = d["traj"]
    kin = d["task"].kinematics
    wiping = tr["phase"] == WIPE
    lead_z = np.asarray(kin.fk(tr["leader_qpos"])[0])[..., 2]
    foll_z = np.asarray(kin.fk(tr["follower_qpos"])[0])[..., 2]
    assert (foll_z - lead_z)[wiping].mean() > 0.01
    assert (foll_z[wiping] - ERASER_BELOW_TCP).min() > cfg.board_height + min(cfg.height_offsets) - 0.02


def test_leader_replay_wipes_like_the_demo(demos):
    d = demos(NAME)
    traj, metrics, modes = d["rollout"].run(d["keys"], leader=d["traj"]["leader_qpos"], noise_seed=1)
    np.testing.assert_array_equal(modes, d["modes"])
    k_demo, k_rep = int(d["metrics"]["success"].sum()), int(metrics["success"].sum())
    assert abs(k_rep - k_demo) <= 1, (k_demo, k_rep)
    np.testing.assert_allclose(metrics["ink_removed"], d["metrics"]["ink_removed"], atol=0.05)
    np.testing.assert_allclose(metrics["wipe_force"], d["metrics"]["wipe_force"], rtol=0.1)


def test_follower_replay_loses_the_force_but_still_wipes(demos):
    """Commanding the recorded follower joints puts the eraser *on* the board instead of below
    it: only the arm's weight presses (the force the leader-follower lag carried is lost, the
    ACT-o failure mode). By the paper's criterion that still wipes the stroke: the removal floor
    F0 lies far below both forces, so success does not separate follower from leader targets by
    a force threshold (issue 14)."""
    d = demos(NAME)
    cfg = d["task"].config
    traj, metrics, _ = d["rollout"].run(d["keys"], leader=d["traj"]["follower_qpos"])
    wiping = d["traj"]["phase"] == WIPE
    f_demo = d["traj"]["force"][wiping].mean()
    f_rep = traj["force"][wiping].mean()
    assert f_rep < 0.6 * f_demo, (f_demo, f_rep)
    assert metrics["wipe_force"].mean() > 3 * cfg.ink_force_floor
    assert metrics["success"].mean() >= 0.75, (metrics["success"], metrics["ink_removed"])

