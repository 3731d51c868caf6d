"""bottle_press: jitted reset/step, shapes, finite episodes, randomisation, hidden stiffness
(P(soft) = 0.5), scripted-demo success per mode and the effort cue stiff vs soft."""

import numpy as np
import pytest
import task_checks as checks

from sim.tasks.bottle_press import SOFT, STIFF, cap_force

NAME = "bottle_press"
pytestmark = pytest.mark.slow


def test_reset_and_step_are_jitted_with_architecture_shapes(demos, resets):
    task, states = resets(NAME)
    checks.check_reset_step_shapes(task, states)
    checks.check_rollout_finite(demos(NAME))  # the rollout scans the jitted step


def test_pose_is_randomised_and_stiffness_hidden(resets):
    task, states = resets(NAME)
    pose = checks.check_pose_randomised(task, states)
    modes = np.asarray(states.info["stiffness_mode"])
    checks.check_mode_proportions(modes, [1 - task.config.soft_fraction, task.config.soft_fraction])
    bid = task.mj_model.body("bottle_base").id
    np.testing.assert_allclose(np.asarray(states.info["model_fields"]["body_pos"][:, bid, :2]),
                               pose[:, :2], atol=1e-6)


def test_force_law_modes_look_alike_only_before_contact():
    from sim.tasks import make

    cfg = make(NAME).config
    x = np.array([0.0, 0.002, 0.004, 0.02])
    stiff, soft = np.asarray(cap_force(cfg, x, False)), np.asarray(cap_force(cfg, x, True))
    assert stiff[0] == soft[0] == 0.0
    assert (stiff[1:] > 5 * soft[1:]).all()  # locked vs vented from the first millimetres
    assert np.asarray(cap_force(cfg, 0.03, True)) == pytest.approx(cfg.plateau_force)


def test_scripted_operator_retreats_or_collapses(demos):
    d = demos(NAME)
    checks.check_demo_success(d)
    m, modes, cfg = d["metrics"], d["modes"], d["task"].config
    stiff, soft = modes == STIFF, modes == SOFT
    assert stiff.any() and soft.any(), modes
    ok = m["success"]
    assert (m["retreated"][stiff & ok]).all() and (m["max_compression"][stiff] < cfg.collapse_depth).all()
    assert (m["max_compression"][soft & ok] >= cfg.collapse_depth).all()
    assert (m["max_force"] <= cfg.max_force).sum() >= ok.sum()


def test_effort_differs_stiff_vs_soft_at_contact(demos):
    """400 ms after the pads touch the cap, the locked bottle has raised the follower's effort
    (and lag) well above what the vented one does: the cue the *_tau variants can read. (400 ms:
    the varied operator presses at 0.75-1.25x the base speed, and at 200 ms the slowest stiff press
    had raised the effort no more than a soft one; the operator keeps pressing past 400 ms, its
    reaction plus view delay.)"""
    d = demos(NAME)
    task, traj, modes = d["task"], d["traj"], d["modes"]
    force = traj["force"]
    touch = np.argmax(force > 0.05, axis=1)  # first contact step per episode
    lag = int(0.4 / task.config.ctrl_dt)
    rise = []
    for i in range(len(modes)):
        t0 = touch[i]
        before = traj["follower_effort"][i, max(t0 - 5, 0):t0, 1:3].mean(0)  # shoulder, elbow
        rise.append(np.abs(traj["follower_effort"][i, t0 + lag, 1:3] - before).sum())
    rise = np.array(rise)
    # separable by a threshold, with margin (measured on these 12 demos under the defaults:
    # stiff 1.8-4.1, soft 0.9-1.3 N*m at 400 ms; at 200 ms stiff 0.8-2.2, soft 0.5-0.8)
    assert rise[modes == STIFF].min() > 1.3 * rise[modes == SOFT].max(), (rise, modes)
