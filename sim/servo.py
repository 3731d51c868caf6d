"""Dynamixel position-servo models that run inside the MJX step function.

The follower's joints are torque motors in the MJCF; this module closes the loop the way the servo's
firmware does, so that the effort reading is a current-like motor torque and not a copy of the
tracking error. Two laws, each a named preset (`preset(name)`, `PRESETS`):

``"sysid_p"`` (`ServoConfig`, for comparison): a P (optional I, anti-windup clamp) torque law with
the system-identified ALOHA follower gains [N*m/rad] and torque limits [N*m] (MuJoCo Menagerie
aloha.xml, BSD-3-Clause); the gripper values follow its finger servo (2000 N/m) mapped through the
0.025625 m/rad finger coupling.

``"xm_motor"`` (`MotorServoConfig`, `TaskConfig.servo`'s default; plug_insert keeps `sysid_p`,
see its config): the X-series position controller as the ROBOTIS e-manual writes it, driving a DC
motor model of the XM540-W270 / XM430-W350, so that stall torque, no-load speed, stiffness and
Present Current all follow from the datasheet figures:

* Goal and Present Position in pulses (4096 per revolution); Position P Gain in firmware units,
  K_P = P / 128, output in PWM units (885 = 100 %), clipped at PWM Limit;
* terminal voltage = PWM fraction * supply voltage; current I = (V - k_e * w) / R per motor,
  clipped at Current Limit; output torque k_t * I (k_t, R, k_e at the output shaft, gearbox
  efficiency lumped in k_t);
* gearbox friction (Coulomb, Stribeck stiction, load-dependent) as a LuGre bristle model, so the
  held current depends on how the joint got there (hysteresis).

Both laws share the bus side: the goal reaches the servo one control tick late (`latency_ticks`),
the servo sees its encoder quantised to 4096 ticks/rev, the reported velocity is quantised to
0.229 rpm units, and the reported effort is Present Current (quantised to 2.69 mA units per motor,
Gaussian noise) times k_t, summed over the shadow motors of shoulder and elbow.

Everything is jax.numpy on (7,) arrays in ARCHITECTURE joint order; `torque` is called once per
physics substep inside the jitted task step.
"""

from __future__ import annotations

import dataclasses
import difflib

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from actjax.cli import UserError

TWO_PI = 2.0 * np.pi
# A per Present Current unit: XM540-W270 / XM430-W350 control tables, Present Current(126),
# "about 2.69 [mA]" (e-manual https://emanual.robotis.com/docs/en/dxl/x/xm540-w270/)
CURRENT_UNIT = 2.69e-3
# rad/s per Present Velocity unit: "0.229 [rev/min]" (e-manual, Goal Velocity(104))
VELOCITY_UNIT = 0.229 * TWO_PI / 60.0
ENCODER_TICKS = 4096  # pulses per revolution: "Resolution 4096 [pulse/rev]" (e-manual spec table)
PWM_FULL_SCALE = 885  # PWM Limit(36) range "0 (0 [%]) ~ 885 (100 [%])", unit 0.113 % (e-manual)
K_P_DIVISOR = 128  # "K_PP = K_PP(TBL) / 128" (e-manual, Position PID Gain(80, 82, 84))
N_MOTORS = (1, 2, 2, 1, 1, 1, 1)  # shoulder and elbow have a shadow motor (Interbotix vx300s.yaml)


@dataclasses.dataclass(frozen=True)
class DCMotor:
    """One X-series servo: the e-manual's specification figures at the rated supply, and the
    gearbox friction (BAM model M4) identified on the closest Dynamixel that has been measured.

    Output-shaft constants follow from the figures with one DC motor model, V = R * I + k_e * w,
    tau = k_t * I: R = V / I_stall, k_t = tau_stall / I_stall, and k_e from the no-load speed with
    the friction current at that speed."""

    name: str
    rated_voltage: float  # V, where the figures below were measured
    stall_torque: float  # N*m at rated_voltage
    stall_current: float  # A at rated_voltage
    no_load_rpm: float  # rev/min at rated_voltage
    gear_ratio: float
    current_limit_default: int  # Current Limit(38) factory value, current units
    # gearbox friction budget (Duclusaud et al. 2024, below): at rest the joint holds up to
    # coulomb + stribeck + (load_coulomb + load_stribeck) * |motor torque|; moving at w the Stribeck
    # parts fade as exp(-|w / stribeck_velocity| ** stribeck_exponent)
    coulomb: float  # N*m
    stribeck: float  # N*m
    load_coulomb: float  # per N*m of motor torque
    load_stribeck: float  # per N*m of motor torque
    stribeck_velocity: float  # rad/s
    stribeck_exponent: float

    @property
    def resistance(self) -> float:
        """Winding resistance [ohm]: the stall current is V / R."""
        return self.rated_voltage / self.stall_current

    @property
    def kt(self) -> float:
        """Torque constant at the output shaft [N*m/A] (gearbox efficiency included)."""
        return self.stall_torque / self.stall_current

    @property
    def no_load_speed(self) -> float:
        """rad/s."""
        return self.no_load_rpm * TWO_PI / 60.0

    def friction_at(self, w: float) -> float:
        """Friction torque [N*m] of the unloaded gearbox turning at w: the motor torque tau that
        balances it solves tau = f(w) + mu(w) * tau."""
        s = np.exp(-abs(w / self.stribeck_velocity) ** self.stribeck_exponent)
        return (self.coulomb + self.stribeck * s) / (1.0 - self.load_coulomb - self.load_stribeck * s)

    @property
    def ke(self) -> float:
        """Back-EMF constant at the output shaft [V*s/rad]: at the no-load speed the whole voltage
        goes to back-EMF and to the current that turns the unloaded gearbox."""
        i0 = self.friction_at(self.no_load_speed) / self.kt
        return (self.rated_voltage - self.resistance * i0) / self.no_load_speed

    @property
    def efficiency(self) -> float:
        """k_t / k_e: for an ideal motor k_t = k_e, so the ratio is the gearbox efficiency."""
        return self.kt / self.ke


# BAM: M. Duclusaud, G. Passault, V. Padois, O. Ly, "Extended Friction Models for the Physics
# Simulation of Servo Actuators", arXiv:2410.08650 (2024); fitted parameters in Rhoban/bam
# params/<servo>/m4.json ("Stribeck load-dependent" model, fields friction_base, friction_stribeck,
# load_friction_base, load_friction_stribeck, dtheta_stribeck, alpha). No X-series servo of this
# size is in it: the XM540-W270 takes the MX-106 fit (same coreless motor class, metal spur
# gearbox, 8.4 vs 10.6 N*m stall), the XM430-W350 the MX-64 fit (6.0 vs 4.1 N*m), both as fitted.
MOTORS: dict[str, DCMotor] = {m.name: m for m in (
    # e-manual https://emanual.robotis.com/docs/en/dxl/x/xm540-w270/ specification table:
    # "10.6 [N.m] (at 12.0 [V], 4.4 [A], 2.409 [Nm/A])", "No Load Speed 30 [rev/min] (at 12.0 [V])",
    # "Gear Ratio 272.5 : 1"; Current Limit(38) initial value 2047.
    DCMotor("XM540-W270", rated_voltage=12.0, stall_torque=10.6, stall_current=4.4, no_load_rpm=30.0,
            gear_ratio=272.5, current_limit_default=2047,
            # Rhoban/bam params/mx106/m4.json: friction_base 6.7e-13 (zero), friction_stribeck
            # 0.1049, load_friction_base 0.00915, load_friction_stribeck 0.2224,
            # dtheta_stribeck 1.623, alpha 1.323
            coulomb=0.0, stribeck=0.1049, load_coulomb=0.00915, load_stribeck=0.2224,
            stribeck_velocity=1.623, stribeck_exponent=1.323),
    # e-manual https://emanual.robotis.com/docs/en/dxl/x/xm430-w350/ (ROBOTIS-GIT/emanual
    # docs/en/dxl/x/xm430-w350.md): "4.1Nm @ 12.0V, 2.3A", "46rpm @ 12.0V", "Gear Ratio 353.5 : 1";
    # Current Limit(38) initial value 1193.
    DCMotor("XM430-W350", rated_voltage=12.0, stall_torque=4.1, stall_current=2.3, no_load_rpm=46.0,
            gear_ratio=353.5, current_limit_default=1193,
            # Rhoban/bam params/mx64/m4.json: friction_base 0.06155, friction_stribeck 0.02390,
            # load_friction_base 2e-10 (zero), load_friction_stribeck 0.2343,
            # dtheta_stribeck 1.521, alpha 1.334
            coulomb=0.06155, stribeck=0.02390, load_coulomb=0.0, load_stribeck=0.2343,
            stribeck_velocity=1.521, stribeck_exponent=1.334),
)}
# ViperX-300s follower: waist ... wrist_angle XM540-W270, wrist_rotate and gripper XM430-W350
# (../shared/reference/dynamixel.md section 3.1, from TrossenRobotics servos_vx300s.csv)
FOLLOWER_MOTORS = ("XM540-W270",) * 5 + ("XM430-W350",) * 2


@dataclasses.dataclass(frozen=True)
class _Bus:
    """What every servo law shares: shadow motors, encoder, current / velocity readings, latency."""

    n_motors: tuple[int, ...] = N_MOTORS
    encoder_ticks: int = ENCODER_TICKS
    current_unit: float = CURRENT_UNIT
    current_noise: float = 2.0  # std of the current reading, in current units per motor
    velocity_unit: float = VELOCITY_UNIT
    latency_ticks: int = 1  # 0 or 1 control ticks between command and servo

    def _check(self, fields) -> None:
        for f in fields:
            v = getattr(self, f)
            if len(v) != 7:
                raise ValueError(f"{type(self).__name__}.{f} needs 7 values (one per joint), got {len(v)}")
        if self.latency_ticks not in (0, 1):
            raise ValueError(f"{type(self).__name__}.latency_ticks must be 0 or 1, got {self.latency_ticks}")
        if self.current_noise < 0:
            raise ValueError(f"{type(self).__name__}.current_noise must be >= 0, got {self.current_noise}")


@dataclasses.dataclass(frozen=True)
class ServoConfig(_Bus):
    """Preset "sysid_p": the P torque law with the sysID gains, ARCHITECTURE joint order."""

    kp: tuple[float, ...] = (43.0, 265.0, 227.0, 78.0, 37.0, 10.4, 1.31)
    ki: tuple[float, ...] = (0.0,) * 7  # Dynamixel default Position I Gain is 0
    i_limit: tuple[float, ...] = (5.0, 20.0, 10.0, 3.0, 3.0, 1.0, 0.2)  # N*m anti-windup clamp
    torque_limit: tuple[float, ...] = (35.0, 144.0, 59.0, 22.0, 35.0, 35.0, 1.0)
    # N*m/A per motor: the e-manual stall ratios 10.6 / 4.4 (XM540-W270) and 4.1 / 2.3 (XM430-W350)
    # as this preset has always rounded them (MOTORS holds the exact ratios)
    kt: tuple[float, ...] = (2.41,) * 5 + (1.78, 1.78)

    def __post_init__(self):
        self._check(("kp", "ki", "i_limit", "torque_limit", "kt", "n_motors"))

    def arrays(self) -> dict[str, np.ndarray]:
        return {f: np.asarray(getattr(self, f), np.float32)
                for f in ("kp", "ki", "i_limit", "torque_limit", "kt", "n_motors")}


@dataclasses.dataclass(frozen=True)
class MotorServoConfig(_Bus):
    """Preset "xm_motor": X-series position control (Operating Mode 3) driving a DC motor model.

    Only the P term is modelled: ALOHA writes Position P Gain 800, I 0, D 0 to the follower
    (`set_standard_pid_gains`, tonyzhaozh/aloha aloha_scripts/robot_utils.py; dynamixel.md 3.4) with
    Profile Velocity/Acceleration 0 (no trajectory profile, ALOHA's follower mode YAMLs), so the
    firmware's I, D and feedforward terms are zero there."""

    motors: tuple[str, ...] = FOLLOWER_MOTORS
    position_p_gain: tuple[float, ...] = (800.0,) * 7  # Position P Gain(84), firmware units
    pwm_limit: float = PWM_FULL_SCALE  # PWM Limit(36): factory value 885, not changed by ALOHA
    # V; the XM figures are given at 12.0 V ("Recommended: 12.0 [V]", e-manual input voltage)
    supply_voltage: float = 12.0
    # Current Limit(38) [units]. The e-manual: it "is used in Torque Control Mode and Current-based
    # Position Control Mode" (control_table_current_limit.md): the arm runs in Position mode, where
    # the factory values (2047 = 5.5 A, 1193 = 3.2 A) sit above the 12 V stall currents (4.4 A,
    # 2.3 A) and never bind on the drive. The follower gripper runs in current-based position
    # (ALOHA setup_follower_bot; dynamixel.md 3.4); 209 units = 0.562 A = 1.0 N*m, the sysID gripper
    # force range that the MJCF's ctrlrange (+-1 N*m) applies anyway, so what the current reports is
    # what reaches the joint.
    current_limit: tuple[float, ...] = (2047.0,) * 5 + (1193.0, 209.0)
    # LuGre bristle stiffness of the gearbox friction [N*m/rad per motor] (C. Canudas de Wit,
    # H. Olsson, K. J. Astrom, P. Lischinsky, "A new model for control of systems with friction",
    # IEEE TAC 40(3), 1995: sigma_0, the presliding stiffness). 200 = presliding of 0.5 mrad (1/3
    # encoder tick) at the XM540's unloaded static friction (0.105 N*m). It is an explicit spring in
    # the 4 ms physics step, so it is capped by the joint's inertia: wrist_rotate (1.2e-3 kg*m^2,
    # MJCF mass matrix at the task start poses) takes 20 (omega*dt = 0.5); the gripper hinge
    # (3.2e-4 kg*m^2, without the rotor's reflected inertia) none: 0 = no gearbox friction.
    bristle_stiffness: tuple[float, ...] = (200.0, 200.0, 200.0, 200.0, 200.0, 20.0, 0.0)
    friction_scale: float = 1.0  # multiplies the friction budget (a sweep knob; 0 = frictionless)
    # Present Current at hold swings by about 10 units: XM430-W350 holding its goal reads 23, 11,
    # 12, 12 (ROBOTIS-GIT/DynamixelSDK issue 264), an unloaded XH540-W270 0, 1, 4, 8, 9
    # (ROBOTIS-GIT/DynamixelSDK issue 442, mA / 2.69); sample std 5.7 and 4.0 units: 4.5 per motor.
    current_noise: float = 4.5

    def __post_init__(self):
        self._check(("motors", "position_p_gain", "current_limit", "bristle_stiffness", "n_motors"))
        unknown = sorted(set(self.motors) - set(MOTORS))
        if unknown:
            raise ValueError(f"MotorServoConfig.motors: unknown servo model(s) {unknown}; known: "
                             f"{sorted(MOTORS)}")
        for f in ("position_p_gain", "current_limit", "bristle_stiffness"):
            if min(getattr(self, f)) < 0:
                raise ValueError(f"MotorServoConfig.{f} must be >= 0, got {getattr(self, f)}")
        if not 0 < self.pwm_limit <= PWM_FULL_SCALE:
            raise ValueError(f"MotorServoConfig.pwm_limit must be in (0, {PWM_FULL_SCALE}], "
                             f"got {self.pwm_limit}")
        if self.supply_voltage <= 0 or self.friction_scale < 0:
            raise ValueError("MotorServoConfig.supply_voltage must be > 0 and friction_scale >= 0, got "
                             f"{self.supply_voltage}, {self.friction_scale}")

    def arrays(self) -> dict[str, np.ndarray]:
        """Per-joint constants (7,) of the model, float32: everything `torque` needs."""
        ms = [MOTORS[n] for n in self.motors]

        def per_joint(attr):
            return np.array([getattr(m, attr) for m in ms], np.float32)

        return {
            "n": np.asarray(self.n_motors, np.float32),
            "pwm_per_tick": np.asarray(self.position_p_gain, np.float32) / K_P_DIVISOR,
            "volts_per_pwm": np.float32(self.supply_voltage / PWM_FULL_SCALE),
            "resistance": per_joint("resistance"), "kt": per_joint("kt"), "ke": per_joint("ke"),
            "amp_limit": np.asarray(self.current_limit, np.float32) * np.float32(self.current_unit),
            "coulomb": per_joint("coulomb"), "stribeck": per_joint("stribeck"),
            "load_coulomb": per_joint("load_coulomb"), "load_stribeck": per_joint("load_stribeck"),
            "stribeck_velocity": per_joint("stribeck_velocity"),
            "stribeck_exponent": per_joint("stribeck_exponent"),
            "sigma0": np.asarray(self.bristle_stiffness, np.float32) * np.asarray(self.n_motors,
                                                                                   np.float32),
        }

    @property
    def kt(self) -> tuple[float, ...]:
        """N*m/A per motor, per joint (the effort reading's conversion)."""
        return tuple(MOTORS[n].kt for n in self.motors)

    @property
    def kp(self) -> tuple[float, ...]:
        """Static stiffness at hold [N*m/rad] per joint, all motors of the joint, below PWM
        saturation: n * k_t / R * (V / 885) * (P / 128) * (4096 / 2 pi). (The task reset reads it
        to start the follower in its gravity sag.)"""
        a = self.arrays()
        k = a["n"] * a["kt"] / a["resistance"] * a["volts_per_pwm"] * a["pwm_per_tick"] * (
            self.encoder_ticks / TWO_PI)
        return tuple(float(x) for x in k)

    @property
    def stall_torque(self) -> tuple[float, ...]:
        """Largest output torque at rest [N*m] per joint: the saturated PWM (or the current limit)
        into the stalled winding."""
        a = self.arrays()
        amps = np.minimum(self.pwm_limit * a["volts_per_pwm"] / a["resistance"], a["amp_limit"])
        return tuple(float(x) for x in a["n"] * a["kt"] * amps)

    @property
    def back_emf_damping(self) -> tuple[float, ...]:
        """n * k_t * k_e / R [N*m*s/rad]: the velocity term of the motor torque. The MJCF's joint
        damping (Menagerie sysID, fitted on the real arm) already contains it, so `torque` leaves it
        to the integrator's implicit damping; it only enters the current reading."""
        a = self.arrays()
        return tuple(float(x) for x in a["n"] * a["kt"] * a["ke"] / a["resistance"])

    @property
    def saturation_error(self) -> tuple[float, ...]:
        """Position error [rad] beyond which the PWM output saturates (the torque stops growing)."""
        a = self.arrays()
        ticks = self.pwm_limit / np.maximum(a["pwm_per_tick"], 1e-9)
        return tuple(float(x) for x in ticks * TWO_PI / self.encoder_ticks)


ServoLaw = ServoConfig | MotorServoConfig

PRESETS: dict[str, ServoLaw] = {"sysid_p": ServoConfig(), "xm_motor": MotorServoConfig()}


class PresetError(UserError, ValueError):
    """An unknown servo preset name."""


def preset(name: str) -> ServoLaw:
    """A complete servo configuration by name (`PRESETS`)."""
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise PresetError(f"unknown servo preset {name!r}; choose one of {sorted(PRESETS)}.{hint}")
    return PRESETS[name]


def preset_name(cfg: ServoLaw) -> str | None:
    """The name of a preset equal to `cfg`, or None for a modified configuration."""
    return next((n for n, p in PRESETS.items() if p == cfg), None)


@struct.dataclass
class ServoState:
    """What the servos carry between physics substeps (a pytree; lives in State.info["servo"])."""

    pending: jax.Array  # (7,) goal position received last tick, applied this tick (latency)
    i_err: jax.Array  # (7,) integral of the position error [rad*s] (sysid_p)
    torque: jax.Array  # (7,) motor torque of the last substep [N*m]: k_t * current (xm_motor)
    q_prev: jax.Array  # (7,) joint position at the last substep (the motor's speed, xm_motor)
    bristle: jax.Array  # (7,) LuGre bristle deflection [rad] (xm_motor)
    primed: jax.Array  # () bool: q_prev is a real previous position (False right after a reset)


def init_state(qpos7) -> ServoState:
    q = jnp.asarray(qpos7, jnp.float32)
    z = jnp.zeros_like(q)
    return ServoState(pending=q, i_err=z, torque=z, q_prev=q, bristle=z, primed=jnp.bool_(False))


def quantize_position(cfg: ServoLaw, q):
    step = TWO_PI / cfg.encoder_ticks
    return jnp.round(q / step) * step


def quantize_velocity(cfg: ServoLaw, v):
    return jnp.round(v / cfg.velocity_unit) * cfg.velocity_unit


def command(cfg: ServoLaw, state: ServoState, goal) -> tuple[jax.Array, ServoState]:
    """Goal the servos act on this tick, and the state carrying `goal` to the next tick."""
    goal = jnp.asarray(goal, jnp.float32)
    if cfg.latency_ticks == 0:
        return goal, state.replace(pending=goal)
    return state.pending, state.replace(pending=goal)


def torque(cfg: ServoLaw, state: ServoState, goal, qpos7, dt: float) -> tuple[jax.Array, ServoState]:
    """One firmware update: the torque on the joints from the encoder reading (call every physics
    substep), and the state after it (`state.torque` is what the current reading reports)."""
    if isinstance(cfg, MotorServoConfig):
        return _motor_torque(cfg, state, goal, qpos7, dt)
    p = cfg.arrays()
    err = goal - quantize_position(cfg, qpos7)
    i_err = state.i_err + err * dt
    ki_safe = np.where(p["ki"] > 0, p["ki"], 1.0)
    i_cap = np.where(p["ki"] > 0, p["i_limit"] / ki_safe, 0.0)  # clamp the I term, not the error
    i_err = jnp.clip(i_err, -i_cap, i_cap)
    tau = jnp.clip(p["kp"] * err + p["ki"] * i_err, -p["torque_limit"], p["torque_limit"])
    return tau, state.replace(i_err=i_err, torque=tau)


def _motor_torque(cfg: MotorServoConfig, state: ServoState, goal, qpos7, dt: float):
    a = cfg.arrays()
    tick = TWO_PI / cfg.encoder_ticks
    qpos7 = jnp.asarray(qpos7, jnp.float32)
    # Goal Position and Present Position are whole pulses; the P term maps pulses to PWM units
    err_ticks = jnp.round(jnp.asarray(goal, jnp.float32) / tick) - jnp.round(qpos7 / tick)
    pwm = jnp.clip(a["pwm_per_tick"] * err_ticks, -cfg.pwm_limit, cfg.pwm_limit)
    volts = pwm * a["volts_per_pwm"]
    # the shaft speed over the last substep (exact for the implicit integrators' position update)
    w = jnp.where(state.primed, (qpos7 - state.q_prev) / dt, 0.0)
    amps = jnp.clip((volts - a["ke"] * w) / a["resistance"], -a["amp_limit"], a["amp_limit"])
    # The back-EMF term -n*k_t*k_e/R*w is left to the joint's MJCF damping (see back_emf_damping):
    # applied explicitly it would be unstable on the light wrist joints at a 4 ms step.
    drive = a["n"] * a["kt"] * jnp.clip(volts / a["resistance"], -a["amp_limit"], a["amp_limit"])
    friction, bristle = _gearbox_friction(cfg, a, state, w, dt)
    motor_torque = a["n"] * a["kt"] * amps
    return drive - friction, state.replace(torque=motor_torque, q_prev=qpos7, bristle=bristle,
                                           primed=jnp.bool_(True))


def _gearbox_friction(cfg: MotorServoConfig, a: dict, state: ServoState, w, dt: float):
    """LuGre friction (Canudas de Wit et al. 1995) with BAM's M4 friction budget as its
    steady-state level g(w): dz/dt = w - sigma0 |w| z / g(w), F = sigma0 z. Integrated exactly over
    the substep for the substep's w, so any stiffness sigma0 stays stable in z."""
    s = jnp.exp(-jnp.abs(w / a["stribeck_velocity"]) ** a["stribeck_exponent"])
    load = jnp.abs(state.torque)  # motor torque through the gears, last substep (all motors)
    g = cfg.friction_scale * (a["n"] * (a["coulomb"] + a["stribeck"] * s)
                              + (a["load_coulomb"] + a["load_stribeck"] * s) * load)
    g = jnp.maximum(g, 1e-6)
    on = a["sigma0"] > 0
    sigma0 = np.where(on, a["sigma0"], 1.0)
    x = sigma0 * jnp.abs(w) * dt / g  # relaxation over the substep
    decay = jnp.exp(-x)
    phi = jnp.where(x > 1e-4, -jnp.expm1(-x) / jnp.maximum(x, 1e-4), 1.0 - 0.5 * x)
    z = state.bristle * decay + w * dt * phi
    z = jnp.clip(z, -g / sigma0, g / sigma0)  # a bristle never holds more than the budget
    z = jnp.where(on & (cfg.friction_scale > 0), z, 0.0)
    return sigma0 * z, z


def effort_reading(cfg: ServoLaw, tau, rng) -> jax.Array:
    """Present Current of each motor (quantised, noisy) times k_t, summed per joint [N*m]."""
    kt = np.asarray(cfg.kt, np.float32)
    n = np.asarray(cfg.n_motors, np.float32)
    units = tau / (n * kt) / cfg.current_unit  # per motor: the load is shared by shadow motors
    if isinstance(cfg, MotorServoConfig):
        # each motor's reading carries its own noise; the joint's effort sums them
        n_max = int(n.max())
        noise = cfg.current_noise * jax.random.normal(rng, (n_max,) + jnp.shape(tau))
        used = np.arange(n_max)[:, None] < n  # (n_max, 7): motors present on each joint
        total = jnp.sum(jnp.where(used, jnp.round(units + noise), 0.0), axis=0)
        return total * cfg.current_unit * kt
    noise = cfg.current_noise * jax.random.normal(rng, jnp.shape(tau))
    units = jnp.round(units + noise)
    return units * cfg.current_unit * kt * n
