"""The servo presets: the sysID P law unchanged, and the X-series motor model against its
datasheet (stall torque, no-load speed, stiffness, Present Current noise, friction hysteresis).
No MJX compile here: single-joint rotors in jax and the arm in C MuJoCo."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sim  # noqa: F401  (XLA_FLAGS before jax initialises)
from sim import robot, servo
from sim.tasks import make

DT = 0.004  # the tasks' physics (and firmware) step
WAIST, SHOULDER, WRIST_ROTATE = 0, 1, 5


def test_presets_by_name_and_the_default_is_the_motor_model():
    assert servo.preset("sysid_p") == servo.ServoConfig()
    assert isinstance(servo.preset("xm_motor"), servo.MotorServoConfig)
    assert make("foam_stop").config.servo == servo.preset("xm_motor")  # issue 14's default
    assert make("foam_stop", servo=servo.preset("sysid_p")).config.servo == servo.ServoConfig()
    assert servo.preset_name(servo.MotorServoConfig(friction_scale=0.5)) is None
    with pytest.raises(servo.PresetError, match="Did you mean 'xm_motor'"):
        servo.preset("xm_moter")
    with pytest.raises(ValueError, match="unknown servo model"):
        servo.MotorServoConfig(motors=("XM540-W270",) * 6 + ("AX-12",))


def test_sysid_preset_reproduces_its_original_torques():
    """Torques of the law as it was before the motor model (values printed by that code: P with
    an I term over three substeps, clipped at the torque limits)."""
    cfg = dataclasses.replace(servo.preset("sysid_p"), ki=(50.0,) * 7)
    goal = jnp.array([0.1, -0.2, 0.3, 0.05, -0.4, 0.2, 1.0])
    q = jnp.array([0.0, 0.1, 0.25, 0.0, -0.1, 0.3, 0.2])
    expected = [
        [4.320000171661377, -79.4827651977539, 11.351173400878906, 3.9100000858306885,
         -11.1708345413208, -1.0669986009597778, 1.0],
        [4.340000152587891, -79.5427017211914, 11.361165046691895, 3.9200000762939453,
         -11.230892181396484, -1.0871306657791138, 1.0],
        [4.360000133514404, -79.60264587402344, 11.3711576461792, 3.930000066757202,
         -11.290950775146484, -1.1072627305984497, 1.0]]
    st = servo.init_state(jnp.zeros(7))
    for want in expected:
        tau, st = servo.torque(cfg, st, goal, q, DT)
        np.testing.assert_array_equal(np.asarray(tau), np.asarray(want, np.float32))
    np.testing.assert_array_equal(st.torque, tau)  # the reading reports the applied torque
    quiet = dataclasses.replace(cfg, current_noise=0.0)
    unit = np.float32(servo.CURRENT_UNIT) * np.asarray(cfg.kt, np.float32) * np.asarray(cfg.n_motors, np.float32)
    np.testing.assert_allclose(servo.effort_reading(quiet, tau, jax.random.key(0)),
                               np.round(np.asarray(tau) / unit) * unit, rtol=1e-6)


def _rotor(cfg, goal_fn, *, seconds, inertia=0.05, load=0.0, clamp=False):
    """One joint per ARCHITECTURE slot driven by `cfg` (all 7 at once, independent rotors of
    `inertia`): the joint's damping is the motor's back-EMF damping (what the MJCF damping stands
    for), `load` a constant torque on every rotor. Returns per-substep (q, applied torque, motor
    torque state)."""
    b = jnp.asarray(cfg.back_emf_damping, jnp.float32)

    def step(carry, t):
        q, v, st = carry
        tau, st = servo.torque(cfg, st, goal_fn(t, q), q, DT)
        v = jnp.where(clamp, 0.0, (v + DT * (tau + load) / inertia) / (1.0 + DT * b / inertia))
        q = q + DT * v  # semi-implicit Euler with implicit joint damping, as MuJoCo's implicitfast
        return (q, v, st), (q, tau, st.torque)

    n = int(round(seconds / DT))
    init = (jnp.zeros(7), jnp.zeros(7), servo.init_state(jnp.zeros(7)))
    _, out = jax.lax.scan(step, init, jnp.arange(n) * DT)
    return tuple(np.asarray(x) for x in out)


def test_stall_torque_and_no_load_speed_match_the_datasheet():
    cfg = servo.preset("xm_motor")
    n = np.asarray(cfg.n_motors)
    xm540, xm430 = servo.MOTORS["XM540-W270"], servo.MOTORS["XM430-W350"]
    # stall: the horn held, the goal far ahead (PWM saturated)
    _, tau, motor = _rotor(cfg, lambda t, q: jnp.full(7, 1.0), seconds=0.1, clamp=True)
    for j, m in ((WAIST, xm540), (SHOULDER, xm540), (WRIST_ROTATE, xm430)):
        assert tau[-1, j] == pytest.approx(n[j] * m.stall_torque, rel=0.10)  # 10.6, 21.2, 4.1 N*m
        amps = motor[-1, j] / (n[j] * m.kt)
        assert amps == pytest.approx(m.stall_current, rel=0.10)  # Present Current at stall
    # no load: the goal kept a radian ahead, the rotor runs up to the no-load speed
    q, _, _ = _rotor(cfg, lambda t, q: q + 1.0, seconds=3.0)
    speed = (q[-1] - q[-51]) / (50 * DT)
    for j, m in ((WAIST, xm540), (SHOULDER, xm540), (WRIST_ROTATE, xm430)):
        assert speed[j] == pytest.approx(m.no_load_speed, rel=0.10)  # 30 / 30 / 46 rev/min


def test_stiffness_is_the_emanual_position_law():
    """K_P = P/128 PWM units per pulse, 885 = 12 V: 48.8 N*m/rad per XM540 at P 800 (the issue's
    estimate of 49, 98 for the paired shoulder and elbow) below saturation (0.217 rad)."""
    cfg = servo.preset("xm_motor")
    kp = np.asarray(cfg.kp)
    np.testing.assert_allclose(kp[:3], [48.8, 97.6, 97.6], rtol=0.005)
    err = 20 * servo.TWO_PI / servo.ENCODER_TICKS  # 20 pulses
    tau, _ = servo.torque(cfg, servo.init_state(jnp.zeros(7)), jnp.full(7, err), jnp.zeros(7), DT)
    np.testing.assert_allclose(tau, kp * err, rtol=1e-4)
    np.testing.assert_allclose(cfg.saturation_error, 885 / (800 / 128) * servo.TWO_PI / 4096)
    softer = dataclasses.replace(cfg, position_p_gain=(400.0,) * 7)
    np.testing.assert_allclose(softer.kp, kp / 2, rtol=1e-6)


def test_current_noise_std_at_hold_equals_its_setting():
    cfg = servo.preset("xm_motor")
    n = np.asarray(cfg.n_motors)
    hold = jnp.asarray([1.0, -3.0, -4.0, 0.1, 0.5, 0.05, 0.0])  # N*m, a held pose's torques
    keys = jax.random.split(jax.random.key(2), 4000)
    draws = np.asarray(jax.vmap(lambda k: servo.effort_reading(cfg, hold, k))(keys))
    unit = np.asarray(cfg.kt) * servo.CURRENT_UNIT  # N*m per current unit of one motor
    sd_units = draws.std(0) / unit
    # each motor's reading has std `current_noise` units; shoulder / elbow sum two readings
    np.testing.assert_allclose(sd_units, cfg.current_noise * np.sqrt(n), rtol=0.05)
    np.testing.assert_allclose(draws.mean(0), hold, atol=float(unit.max()))
    quiet = dataclasses.replace(cfg, current_noise=0.0)
    quiet_draws = np.asarray(jax.vmap(lambda k: servo.effort_reading(quiet, hold, k))(keys[:50]))
    assert np.ptp(quiet_draws, axis=0).max() == 0


def test_gearbox_friction_makes_the_held_current_depend_on_the_approach():
    """A rotor under a constant load brought to the same goal from below and from above holds with
    different currents (stiction); without friction the two currents agree."""
    load = -3.0  # N*m, like gravity on the shoulder at the task start poses

    def held_currents(cfg):
        out = []
        for start in (-0.05, 0.05):  # goal ramps from start to 0 in 0.5 s, then holds for 0.5 s
            def goal(t, q, start=start):
                return jnp.full(7, start * jnp.clip(1.0 - t / 0.5, 0.0, 1.0))
            _, _, motor = _rotor(cfg, goal, seconds=1.0, inertia=0.5, load=load)
            out.append(motor[-1])
        return np.asarray(out)

    cfg = servo.preset("xm_motor")
    from_below, from_above = held_currents(cfg)
    m = servo.MOTORS["XM540-W270"]
    # the shoulder's static budget: two gearboxes, plus the load-dependent part
    static = 2 * (m.coulomb + m.stribeck) + (m.load_coulomb + m.load_stribeck) * abs(load)
    # coming up from below the motor pushes the load and the friction; coming down it lets the
    # friction hold part of the load: the two differ by up to twice the static friction
    gap = from_below[SHOULDER] - from_above[SHOULDER]
    assert 0.5 * 2 * static < gap < 1.5 * 2 * static, (gap, static)
    frictionless = held_currents(dataclasses.replace(cfg, friction_scale=0.0))
    assert abs(frictionless[0, SHOULDER] - frictionless[1, SHOULDER]) < 0.02


def test_motor_preset_holds_the_arm_in_its_gravity_sag():
    """C MuJoCo on the real MJCF: the arm starts at a task start pose and holds it for 1 s: stable,
    at rest, sagging by about gravity / stiffness, the current carrying the gravity torque."""
    cfg = servo.preset("xm_motor")
    task = make("foam_stop")
    m = robot.load_model()
    rb = robot.Robot.from_model(m)
    goal = np.asarray(task.start_command(None))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(rb.full_qpos(m.qpos0, goal))
    mujoco.mj_forward(m, d)
    gravity = d.qfrc_bias[rb.dof_adr].copy()
    step = jax.jit(lambda st, q: servo.torque(cfg, st, jnp.asarray(goal), q, m.opt.timestep))
    st = servo.init_state(goal)
    qs = []
    for _ in range(int(1.0 / m.opt.timestep)):
        tau, st = step(st, jnp.asarray(d.qpos[rb.qpos_adr], jnp.float32))
        d.ctrl[rb.actuator_ids] = np.asarray(tau)
        mujoco.mj_step(m, d)
        qs.append(d.qpos[rb.qpos_adr].copy())
    qs = np.asarray(qs)
    assert np.isfinite(qs).all()
    assert np.abs(np.diff(qs[-50:], axis=0)).max() < 1e-4  # at rest, no chatter
    sag = goal - qs[-1]
    kp = np.asarray(cfg.kp)
    # shoulder and elbow: gravity / stiffness, give or take what friction holds (MJCF frictionloss
    # 2.0 / 1.15 N*m plus the gearbox's budget)
    band = (m.dof_frictionloss[rb.dof_adr] + 1.0) / kp
    for j in (SHOULDER, 2):
        assert abs(sag[j] - gravity[j] / kp[j]) < band[j], (j, sag[j], gravity[j] / kp[j])
    assert abs(float(st.torque[2]) - gravity[2]) < m.dof_frictionloss[rb.dof_adr[2]] + 1.0
