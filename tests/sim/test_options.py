"""The realism options of the tasks, the project's defaults (issue #14, items 3-5): board wipe's
marker-removal model, camera-like env_state (pose noise, plug_insert without the live lean) and
varied scripted operators, each with its exact counterpart for comparison (EXACT_POSE,
lean_observation="live", EXACT_OPERATOR). Fast checks on configs, resets and pure functions (the
operators' success under the defaults is each task's own demo test)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import reset_keys

import sim  # noqa: F401  (XLA flag before jax initialises)
from sim import servo
from sim.tasks import TASKS, make
from sim.tasks.teleop import EXACT_OPERATOR, ScriptedTeleop


def _resets(task):
    """Resets of `task` in the worlds of the session's `resets` fixture."""
    return jax.jit(jax.vmap(task.reset))(reset_keys())


# ---------------------------------------------------------------------- board wipe: marker removal
def _board_step(task, state, s, lat, force, step=1):
    """update_task on a state whose eraser face sits at (s, lat) in the board frame under `force`."""
    info = state.info
    x, y, yaw = (float(v) for v in info["pose"])
    c, sn = np.cos(yaw), np.sin(yaw)
    p = np.array([x + c * s - sn * lat, y + sn * s + c * lat, float(info["board_top"])])
    data = state.data.replace(
        site_xpos=state.data.site_xpos.at[task._face_site].set(jnp.asarray(p, jnp.float32)),
        qpos=state.data.qpos.at[task._board_q].set(-force / task.config.stiffness))
    return task.update_task(data, {**info, "step": jnp.int32(step)})


def test_marker_removal_needs_sliding_above_the_force_floor():
    task = make("board_wipe")
    cfg = task.config
    state = jax.jit(task.reset)(jax.random.key(0))

    def wipe(force, path):
        info = state.info
        for i, s in enumerate(path):
            info = _board_step(task, state.replace(info=info), s, 0.0, force, step=i)
        return info, task.task_metrics(state.data, info)

    sweep = np.linspace(-cfg.stroke_half - 0.03, cfg.stroke_half + 0.03, 150)
    # a full pass at 10 N: (10 - F0) x sliding distance per cell, every cell clean
    info, m = wipe(10.0, sweep)
    work = np.asarray(info["ink_work"])
    step = sweep[1] - sweep[0]
    mid = work[cfg.n_cells // 2]  # a middle cell is under the face over its whole 50 mm width
    np.testing.assert_allclose(mid, (10.0 - cfg.ink_force_floor) * 0.05, rtol=2 * step / 0.05)
    assert bool(m["wiped"]) and float(m["ink_removed"]) == 1.0
    # the same pass below the floor removes nothing; pressing hard without sliding neither
    _, m = wipe(cfg.ink_force_floor - 0.5, sweep)
    assert not bool(m["wiped"]) and float(m["ink_removed"]) == 0.0
    _, m = wipe(60.0, np.zeros(50))
    assert float(m["ink_removed"]) == 0.0
    # a pass that stops half way leaves the far cells: streaks, not "wiped"
    _, m = wipe(10.0, sweep[:75])
    assert not bool(m["wiped"]) and 0.3 < float(m["ink_removed"]) < 0.8


@pytest.mark.slow
def test_scripted_wipes_remove_the_marking(demos):
    m = demos("board_wipe")["metrics"]
    assert m["wiped"].mean() >= 0.9, m["ink_removed"]


# ---------------------------------------------------------------------- the defaults
def test_the_defaults_are_the_realistic_settings():
    """Issue 14: every command runs the motor-model servos, camera-like env_state and varied
    operators unless asked otherwise; a later edit must not silently revert them."""
    # plug_insert keeps the sysID P law: under the motor model its operator inserts 9/16 + 9/16 in
    # 15 s (the figures and why are in sim/tasks/plug_insert.py, PlugInsertConfig.servo)
    motor_tasks = set(TASKS) - {"plug_insert"}
    for name, cls in TASKS.items():
        cfg = cls.default_config()
        assert servo.preset_name(cfg.servo) == ("xm_motor" if name in motor_tasks else "sysid_p"), name
        assert min(cfg.pose_noise_episode) > 0 and min(cfg.pose_noise_step) > 0, name
        op = cls.teleop_class.config_class()  # the task's operator: human variation on
        assert min(op.speed_spread, op.depth_spread, op.tremor, op.wrist_jitter, *op.view_delay_s) > 0, name
    assert TASKS["plug_insert"].default_config().lean_observation == "initial"
    assert all(np.all(np.asarray(v) == 0) for v in EXACT_OPERATOR.values())  # the comparison


# ---------------------------------------------------------------------- camera-like env_state
@pytest.mark.parametrize("name", sorted(TASKS))
def test_exact_pose_gives_the_true_pose(name, resets):
    _, exact = resets(name)  # EXACT_POSE resets (the session's, compiled once)
    assert "pose_error" not in exact.info
    pose = np.asarray(ScriptedTeleop.scene_view(exact.obs))[:, :3]  # env_state, or the operator's
    np.testing.assert_array_equal(pose, np.asarray(exact.info["pose"]))  # EXACT_POSE: the exact pose


def test_pose_noise_has_its_std_and_leaves_the_world_as_it_was(resets):
    """The camera-like error is ContactTask's own code (base.py), the same for every task: one
    task's reset checks it (each task's reset compiles for 10-20 s on the CI machine)."""
    name = "foam_stop"
    _, exact = resets(name)
    std = TASKS[name].default_config().pose_noise_episode
    noisy = _resets(make(name, pose_noise_step=(0.0, 0.0)))  # the per-episode term alone
    err = np.asarray(noisy.obs["env_state"])[:, :3] - np.asarray(noisy.info["pose"])
    np.testing.assert_allclose(err.std(0), [std[0], std[0], std[1]], rtol=0.15)
    np.testing.assert_allclose(err, np.asarray(noisy.info["pose_error"])[:, :3], atol=1e-6)
    # the noise key is folded out of the reset key: the world itself is the same
    np.testing.assert_array_equal(np.asarray(noisy.info["pose"]), np.asarray(exact.info["pose"]))


def test_plug_lean_is_the_initial_estimate_and_live_is_an_option():
    initial, live = make("plug_insert"), make("plug_insert", lean_observation="live")
    state = jax.jit(initial.reset)(jax.random.key(1))
    righted = state.data.replace(qpos=state.data.qpos.at[initial._t_q].set(0.0))  # pushed upright
    tilt0 = float(state.info["tilt0"])
    assert abs(tilt0) > 0.1
    assert float(initial.env_state(righted, state.info)[3]) == tilt0
    assert float(live.env_state(righted, state.info)[3]) == 0.0
    # the scripted operator watches the plug itself (its live lean), apart from env_state
    seen = initial._observe(righted, state.info, jax.random.key(3))
    assert float(seen["plug_lean"]) == 0.0 and float(seen["env_state"][3]) == tilt0
    with pytest.raises(ValueError, match="lean_observation"):
        make("plug_insert", lean_observation="camera")


# ---------------------------------------------------------------------- varied operators
def test_operator_variation_is_on_by_default_and_draws_per_episode():
    task = make("board_wipe")
    state = jax.jit(task.reset)(jax.random.key(2))
    plain = task.make_teleop(**EXACT_OPERATOR)
    varied = task.make_teleop()
    c = varied.config
    rngs = jax.random.split(jax.random.key(5), 64)
    p0 = jax.vmap(lambda r: plain.init(r, state.obs, state.info["start_cmd"]))(rngs).params
    p1 = jax.vmap(lambda r: varied.init(r, state.obs, state.info["start_cmd"]))(rngs).params
    assert set(p0) == set(plain.draw_params(rngs[0]))  # nothing added with the options off
    ratio = np.asarray(p1["wipe_speed"]) / np.asarray(p0["wipe_speed"])  # same base draws, scaled
    s = c.speed_spread
    assert ratio.min() >= 1 - s - 1e-6 and ratio.max() <= 1 + s + 1e-6 and ratio.std() > 0.05
    np.testing.assert_allclose(np.asarray(p1["descend_speed"]) / np.asarray(p0["descend_speed"]),
                               ratio, rtol=1e-5)  # one speed factor per episode
    depth = np.asarray(p1["push_depth"]) / np.asarray(p0["push_depth"])
    assert depth.min() >= 1 - c.depth_spread - 1e-6 and depth.max() <= 1 + c.depth_spread + 1e-6
    assert np.abs(depth - ratio).max() > 0.05  # drawn apart from the speed factor
    delay = np.asarray(p1["view_delay"]) * task.config.ctrl_dt
    lo, hi = c.view_delay_s
    assert delay.min() >= lo - 1e-6 and delay.max() <= hi + 1e-6 and delay.std() > 0
    # tremor and wrist offset reach the command; the plan's target does not carry them
    ts0 = plain.init(rngs[0], state.obs, state.info["start_cmd"])
    ts1 = varied.init(rngs[0], state.obs, state.info["start_cmd"]).replace(tcp=ts0.tcp)
    diff = np.asarray(varied.command(ts1.replace(tick=jnp.int32(3)))
                      - plain.command(ts0.replace(tick=jnp.int32(3))))
    assert 0 < np.abs(diff[:6]).max() < 0.1
    with pytest.raises(ValueError, match="view_delay_s"):
        task.make_teleop(view_delay_s=(0.3, 0.1))


# ------------------------------------------------------- the pose hidden from the policy (issue 17)
def test_hidden_pose_env_state_is_constant_while_the_world_varies(resets):
    """bottle_press_hidden_pose: env_state says nothing of the bottle (zeros in every world), the
    bottle still moves from world to world, and the operator's view is bottle_press's env_state."""
    _, seen = resets("bottle_press")
    task, hidden = resets("bottle_press_hidden_pose")
    assert task.config.observe_pose is False and make("bottle_press").config.observe_pose is True
    env = np.asarray(hidden.obs["env_state"])
    np.testing.assert_array_equal(env, np.zeros_like(env))
    pose = np.asarray(hidden.info["pose"])
    assert (pose.std(0) > [0.02, 0.03, 0.25]).all()  # x ±4 cm, y ±6 cm, yaw ±0.5 uniform
    np.testing.assert_array_equal(pose, np.asarray(seen.info["pose"]))  # the same worlds
    np.testing.assert_array_equal(np.asarray(hidden.obs["operator_env_state"]),
                                  np.asarray(seen.obs["env_state"]))
    assert "operator_env_state" not in seen.obs


def test_hidden_pose_is_recorded_in_the_dataset(tmp_path):
    """The dataset's task config (sim.record's meta.source) carries observe_pose, and its task name
    is the hidden variant, so training and sim.eval (the task from the config name) agree on it."""
    import json

    from actjax.config import get_config
    from actjax.dataset import DatasetMeta, EpisodeStore
    from sim import record as sim_record
    from sim.runs import infer_task

    task = make("bottle_press_hidden_pose")
    meta = DatasetMeta(fps=50.0, task=task.name, env_state_dim=task.env_state_dim,
                       source=sim_record._SOURCE + sim_record.task_config_json(task.config))
    EpisodeStore.create(tmp_path / "ds", meta)
    back = EpisodeStore.open(tmp_path / "ds").meta
    assert json.loads(sim_record.recorded_task_config(back))["observe_pose"] is False
    for suffix in ("", "_cam"):
        assert infer_task(get_config(f"{back.task}_act_tau{suffix}"), None) == "bottle_press_hidden_pose"


@pytest.mark.slow
def test_hidden_pose_demos_are_bottle_press_demos(demos):
    """Hiding the pose changes env_state only: the same keys give bottle_press's episodes."""
    seen, hidden = demos("bottle_press"), demos("bottle_press_hidden_pose")
    for k in ("leader_qpos", "follower_qpos", "follower_effort"):
        np.testing.assert_array_equal(hidden["traj"][k], seen["traj"][k], err_msg=k)
    np.testing.assert_array_equal(hidden["metrics"]["success"], seen["metrics"]["success"])
    assert not np.asarray(hidden["traj"]["env_state"]).any()
