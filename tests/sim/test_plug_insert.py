"""plug_insert: jitted reset/step, shapes, finite scripted episodes, randomised socket pose and
lean, the socket's detent and jamming law, scripted-demo success with attempt counting, and the
implicit leader-follower cue (leader replay inserts, follower replay stalls on the detent)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import task_checks as checks

NAME = "plug_insert"
pytestmark = pytest.mark.slow  # compiles the task's rollout program once per session


def test_reset_and_step_are_jitted_with_architecture_shapes(demos, resets):
    task, states = resets(NAME)
    checks.check_reset_step_shapes(task, states)
    checks.check_rollout_finite(demos(NAME))


def test_socket_pose_and_lean_are_randomised_and_observed(resets):
    task, states = resets(NAME)
    cfg = task.config
    env = np.asarray(states.obs["env_state"])
    assert env.shape[-1] == 4
    lo = np.array([cfg.center[0] - cfg.half_range[0], cfg.center[1] - cfg.half_range[1], -cfg.yaw_range])
    hi = np.array([cfg.center[0] + cfg.half_range[0], cfg.center[1] + cfg.half_range[1], cfg.yaw_range])
    assert (env[:, :3] >= lo - 1e-6).all() and (env[:, :3] <= hi + 1e-6).all()
    assert (env[:, :3].std(0) > 0.25 * (hi - lo) / np.sqrt(12)).all()
    # the socket really is there, and the plug really leans as env_state says
    bid = task.mj_model.body("socket").id
    placed = np.asarray(states.info["model_fields"]["body_pos"][:, bid])
    np.testing.assert_allclose(placed[:, :2], env[:, :2], atol=1e-6)
    lean = env[:, 3]
    np.testing.assert_allclose(lean, np.asarray(states.info["tilt0"]), atol=1e-6)
    assert (np.abs(lean) >= cfg.tilt_range[0] - 1e-6).all() and (np.abs(lean) <= cfg.tilt_range[1] + 1e-6).all()
    modes = np.asarray(states.info["tilt_side"])
    checks.check_mode_proportions(modes, [0.5, 0.5])
    np.testing.assert_array_equal(modes == 1, lean > 0)
    assert not np.asarray(states.metrics["success"]).any()


def test_detent_resists_then_releases_and_jams_when_tilted(resets):
    task, _ = resets(NAME)
    cfg = task.config
    depth = jnp.linspace(0.0, 0.012, 25)
    upright = np.asarray(jax.vmap(lambda d: task.detent(d, 0.0))(depth))
    assert upright.max() == pytest.approx(cfg.detent_force, rel=0.05)
    assert upright[-1] == 0.0  # past the bump the plug slides in freely (but for friction)
    tilted = np.asarray(jax.vmap(lambda d: task.detent(d, 3 * cfg.upright_tol))(depth))
    assert tilted.max() == pytest.approx((1 + cfg.jam_gain) * cfg.detent_force, rel=0.05)


def test_scripted_operator_inserts_within_two_attempts(demos):
    d = demos(NAME)
    m, cfg = d["metrics"], d["task"].config
    checks.check_demo_success(d, min_rate=0.83)
    ok = m["success"]
    assert (m["depth"][ok] >= cfg.insert_depth).all()
    assert (np.abs(m["tilt"][ok]) < cfg.upright_tol).all()
    assert (m["attempts"] >= 1).all() and (m["attempts"] <= 3).all()
    # success_1attempt implies success (= success_2attempt); every success was on attempt 1 or 2
    assert (m["success_1attempt"] <= m["success"]).all()
    np.testing.assert_array_equal(m["success_2attempt"], m["success"])
    assert set(np.unique(m["inserted_attempt"][ok])) <= {1, 2}
    assert m["success_1attempt"].mean() >= 0.5


def test_leader_replay_inserts_like_the_demo(demos):
    d = demos(NAME)
    traj, metrics, modes = d["rollout"].run(d["keys"], leader=d["traj"]["leader_qpos"], noise_seed=1)
    np.testing.assert_array_equal(modes, d["modes"])
    k_demo, k_rep = int(d["metrics"]["success"].sum()), int(metrics["success"].sum())
    assert abs(k_rep - k_demo) <= 1, (k_demo, k_rep)


def test_follower_replay_stalls_on_the_detent(demos):
    """Commanding the recorded follower joints brings the fingertips only to where the follower
    was: the servos then press with the arm's weight plus the seated depth's error, short of the
    detent force, so the plug is not pressed in (ACT-o "freezes upon contact")."""
    d = demos(NAME)
    cfg = d["task"].config
    traj, metrics, _ = d["rollout"].run(d["keys"], leader=d["traj"]["follower_qpos"])
    assert d["metrics"]["success"].mean() >= 0.8
    assert metrics["success"].mean() <= 0.2, metrics["success"]
    assert np.median(metrics["max_depth"]) < cfg.detent_rise + cfg.detent_fall


def test_the_pads_friction_is_hard(resets):
    """The pads must not creep on the plug's top below mu * F_n (MuJoCo's soft friction at
    impratio 1 slid them off it and no xm_motor press passed the detent): the model the
    episodes run is built with the config's impratio."""
    task, _ = resets(NAME)
    assert task.config.impratio == 10.0
    assert task.mj_model.opt.impratio == task.mjx_model.opt.impratio == task.config.impratio
