"""foam_stop: jitted reset/step, shapes, finite scripted episodes, randomisation, hidden heights,
scripted-demo success and the effort cue across heights."""

import numpy as np
import pytest
import task_checks as checks

NAME = "foam_stop"
pytestmark = pytest.mark.slow  # compiles the task's rollout program once per session


def test_reset_and_step_are_jitted_with_architecture_shapes(demos):
    task = demos(NAME)["task"]
    checks.check_reset_step_shapes(task)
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


def test_effort_differs_across_heights_at_contact(demos):
    """Resting on a lower block puts the arm in another pose: the held effort differs by mode,
    clearly beyond the spread within a mode (this is what lets *_tau variants tell heights)."""
    d = demos(NAME)
    eff = d["traj"]["follower_effort"][:, -25:, :6].mean(1)  # last 0.5 s, at rest in contact
    modes = d["modes"]
    present = [i for i in range(3) if (modes == i).sum() >= 2]
    assert len(present) >= 2, modes
    means = np.stack([eff[modes == i].mean(0) for i in present])
    spread = max(eff[modes == i].std(0).max() for i in present)
    gap = np.abs(means[:, None] - means[None]).max(-1)  # largest joint gap between two modes
    assert gap[np.triu_indices(len(present), 1)].min() > 2 * spread, (means, spread)
