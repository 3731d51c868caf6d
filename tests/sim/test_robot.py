"""The follower model, its kinematics and the servo model (no MJX compile here: fast)."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim  # noqa: F401
from sim import robot, servo
from sim.robot import JOINT_NAMES, Kinematics, Robot, load_model


@pytest.fixture(scope="module")
def model():
    return load_model()


def test_joint_indexing_follows_architecture_order(model):
    rb = Robot.from_model(model)
    assert [model.joint(int(j)).name for j in np.searchsorted(model.jnt_qposadr, rb.qpos_adr)] == list(JOINT_NAMES)
    assert [model.actuator(int(a)).name for a in rb.actuator_ids] == list(JOINT_NAMES)
    # torque motors: the servo law is ours, not MuJoCo's position actuator
    assert all(model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE for a in rb.actuator_ids)
    assert model.site(rb.tcp_site).name == "tcp"


def test_collision_geometry_is_primitive_and_filtered(model):
    allowed = {int(t) for t in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX,
                                mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_SPHERE)}
    for g in range(model.ngeom):
        if model.geom_contype[g] or model.geom_conaffinity[g]:
            assert int(model.geom_type[g]) in allowed, model.geom(g).name
    pad = model.geom("pad_left").id
    assert (model.geom_contype[pad], model.geom_conaffinity[pad]) == (robot.BIT_GRIPPER, robot.BIT_OBJECT)
    assert model.opt.iterations <= 6 and model.opt.ls_iterations <= 8


def test_unknown_scene_names_the_available_ones():
    with pytest.raises(FileNotFoundError, match="scene_table.xml"):
        load_model("nope.xml")


def test_tool_goes_into_the_gripper():
    m = load_model(tool_xml='<mujoco><geom name="eraser" type="box" size="0.01 0.02 0.03" '
                            'pos="0.15 0 0"/></mujoco>')
    assert m.body(int(m.geom("eraser").bodyid[0])).name == "wrist_rotate_link"


def test_fk_matches_mujoco_and_ik_points_the_tool_down(model):
    rb, kin = Robot.from_model(model), Kinematics.from_model(model)
    d = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-1, 1, 6).astype(np.float32)
        d.qpos[rb.qpos_adr[:6]] = q
        mujoco.mj_kinematics(model, d)
        pos, rot = kin.fk(q)
        np.testing.assert_allclose(pos, d.site_xpos[rb.tcp_site], atol=1e-5)
        np.testing.assert_allclose(rot, d.site_xmat[rb.tcp_site].reshape(3, 3), atol=1e-5)
    targets = np.array([[0.36, 0.0, 0.10], [0.32, 0.06, 0.05], [0.40, -0.06, 0.15]], np.float32)
    qs = np.asarray(kin.ik_tool_down(targets))
    for q, tgt in zip(qs, targets, strict=True):
        d.qpos[rb.qpos_adr[:6]] = q
        mujoco.mj_kinematics(model, d)
        np.testing.assert_allclose(d.site_xpos[rb.tcp_site], tgt, atol=1e-4)
        np.testing.assert_allclose(d.site_xmat[rb.tcp_site].reshape(3, 3)[:, 0], [0, 0, -1], atol=1e-4)
        assert np.all(q >= rb.jnt_range[:6, 0]) and np.all(q <= rb.jnt_range[:6, 1])


def test_gripper_drives_both_fingers(model):
    rb = Robot.from_model(model)
    d = mujoco.MjData(model)
    d.qpos[:] = np.asarray(rb.full_qpos(model.qpos0, robot.HOME_QPOS))
    gid = rb.actuator_ids[6]
    for _ in range(500):  # open: constant opening torque
        d.ctrl[gid] = 0.3
        mujoco.mj_step(model, d)
    g = d.qpos[rb.qpos_adr[6]]
    assert g > 0.5
    fl, fr = d.qpos[rb.finger_qpos_adr]
    np.testing.assert_allclose([fl, fr], [g * robot.FINGER_PER_RAD] * 2, atol=2e-3)


def test_servo_quantises_encoder_and_current():
    cfg = servo.ServoConfig(current_noise=0.0)
    step = 2 * np.pi / 4096
    q = jnp.array([0.3 * step, 0.6 * step, 10.49 * step, 0, 0, 0, 0])
    np.testing.assert_allclose(servo.quantize_position(cfg, q)[:3], [0, step, 10 * step], rtol=1e-5)
    tau = jnp.array([1.0, 3.0, -2.0, 0.5, 0.2, 0.05, 0.01])
    eff = np.asarray(servo.effort_reading(cfg, tau, jax.random.key(0)))
    unit = np.asarray(cfg.kt) * np.asarray(cfg.n_motors) * servo.CURRENT_UNIT  # N*m per unit
    np.testing.assert_allclose(eff / unit, np.round(eff / unit), atol=1e-3)  # whole units
    np.testing.assert_allclose(eff, tau, atol=unit.max())  # and close to the torque
    noisy = servo.ServoConfig(current_noise=2.0)
    draws = jax.vmap(lambda k: servo.effort_reading(noisy, tau, k))(jax.random.split(jax.random.key(1), 2000))
    sd_units = np.asarray(draws).std(0) / unit
    np.testing.assert_allclose(sd_units, 2.0, rtol=0.15)


def test_servo_law_latency_limit_and_integral():
    cfg = servo.ServoConfig(latency_ticks=1)
    st = servo.init_state(jnp.zeros(7))
    goal, st = servo.command(cfg, st, jnp.full(7, 0.1))
    np.testing.assert_array_equal(goal, 0.0)  # the new goal acts one tick later
    goal, st = servo.command(cfg, st, jnp.full(7, 0.2))
    np.testing.assert_allclose(goal, 0.1)
    tau, _ = servo.torque(cfg, st, jnp.full(7, 10.0), jnp.zeros(7), 0.004)
    np.testing.assert_allclose(tau, cfg.torque_limit)  # clipped at the sysID torque limit
    pi = servo.ServoConfig(ki=tuple(5.0 * k for k in servo.ServoConfig().kp))
    st = servo.init_state(jnp.zeros(7))
    for _ in range(100):  # a steady error: the I term makes effort grow beyond kp * error
        tau, st = servo.torque(pi, st, jnp.full(7, 0.001), jnp.zeros(7), 0.004)
    assert np.all(np.asarray(tau) > np.asarray(pi.kp) * 0.001 * 2.5)  # P alone: kp * 0.001
    with pytest.raises(ValueError, match="7 values"):
        servo.ServoConfig(kp=(1.0, 2.0))


def test_importing_sim_sets_the_xla_flag_unless_user_set():
    code = "import os, sim; print(os.environ.get('XLA_FLAGS'))"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "--xla_cpu_use_fusion_emitters=false"
    gpu = {**env, "JAX_PLATFORMS": "cuda"}  # a CPU-backend flag; left out on GPU machines
    out = subprocess.run([sys.executable, "-c", code], env=gpu, capture_output=True, text=True)
    assert out.stdout.strip() == "None"
    env["XLA_FLAGS"] = "--xla_dump_to=/tmp/x"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "--xla_dump_to=/tmp/x"


def test_sim_imports_print_nothing_and_report_needs_no_mujoco():
    # mujoco-mjx prints "Failed to import warp" without the optional Warp backend: sim._mjx
    # swallows exactly those lines; sim.report (tables, plots) stays free of MuJoCo and jax
    code = ("import sys, sim.report; print('mujoco' in sys.modules, 'jax' in sys.modules); "
            "import sim.tasks")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr
    assert out.stdout == "False False\n"
