"""Dynamixel position-servo model that runs inside the MJX step function.

The follower's joints are torque motors in the MJCF; this module closes the loop the way the servo's
firmware does, so that the effort reading is a current-like motor torque and not a copy of the
tracking error:

* the goal position reaches the servo one control tick late (`latency_ticks`, bus + firmware);
* the servo sees its encoder, quantised to 4096 ticks/rev;
* P (optional I, anti-windup clamp) position law, torque limited to the sysID force range;
* the reported effort is Present Current: torque / (n_motors * k_t), quantised to 2.69 mA units per
  motor with Gaussian noise, converted back to N*m and summed over shadow motors
  (k_t 2.41 N*m/A for XM540-W270, 1.78 for XM430-W350);
* the reported velocity is quantised to 0.229 rpm units.

P gains [N*m/rad] and torque limits [N*m] are the system-identified ALOHA follower values (MuJoCo
Menagerie aloha.xml, BSD-3-Clause); the gripper values follow its finger servo (2000 N/m) mapped
through the 0.025625 m/rad finger coupling.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

TWO_PI = 2.0 * np.pi
KT_XM540 = 2.41  # N*m/A, XM540-W270
KT_XM430 = 1.78  # N*m/A, XM430-W350
CURRENT_UNIT = 2.69e-3  # A per Present Current unit
VELOCITY_UNIT = 0.229 * TWO_PI / 60.0  # rad/s per Present Velocity unit (0.229 rpm)


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    """Per-joint servo parameters, ARCHITECTURE joint order (waist ... gripper)."""

    kp: tuple[float, ...] = (43.0, 265.0, 227.0, 78.0, 37.0, 10.4, 1.31)
    ki: tuple[float, ...] = (0.0,) * 7  # Dynamixel default Position I Gain is 0
    i_limit: tuple[float, ...] = (5.0, 20.0, 10.0, 3.0, 3.0, 1.0, 0.2)  # N*m anti-windup clamp
    torque_limit: tuple[float, ...] = (35.0, 144.0, 59.0, 22.0, 35.0, 35.0, 1.0)
    kt: tuple[float, ...] = (KT_XM540,) * 5 + (KT_XM430, KT_XM430)
    n_motors: tuple[int, ...] = (1, 2, 2, 1, 1, 1, 1)  # shoulder and elbow have a shadow motor
    encoder_ticks: int = 4096
    current_unit: float = CURRENT_UNIT
    current_noise: float = 2.0  # std of the current reading, in current units per motor
    velocity_unit: float = VELOCITY_UNIT
    latency_ticks: int = 1  # 0 or 1 control ticks between command and servo

    def __post_init__(self):
        for f in ("kp", "ki", "i_limit", "torque_limit", "kt", "n_motors"):
            v = getattr(self, f)
            if len(v) != 7:
                raise ValueError(f"ServoConfig.{f} needs 7 values (one per joint), got {len(v)}")
        if self.latency_ticks not in (0, 1):
            raise ValueError(f"ServoConfig.latency_ticks must be 0 or 1, got {self.latency_ticks}")

    def arrays(self) -> dict[str, np.ndarray]:
        return {f: np.asarray(getattr(self, f), np.float32)
                for f in ("kp", "ki", "i_limit", "torque_limit", "kt", "n_motors")}


@struct.dataclass
class ServoState:
    """What the servos carry between control ticks (a pytree; lives in State.info["servo"])."""

    pending: jax.Array  # (7,) goal position received last tick, applied this tick (latency)
    i_err: jax.Array  # (7,) integral of the position error [rad*s]
    torque: jax.Array  # (7,) motor torque of the last physics substep [N*m]


def init_state(qpos7) -> ServoState:
    q = jnp.asarray(qpos7, jnp.float32)
    return ServoState(pending=q, i_err=jnp.zeros_like(q), torque=jnp.zeros_like(q))


def quantize_position(cfg: ServoConfig, q):
    step = TWO_PI / cfg.encoder_ticks
    return jnp.round(q / step) * step


def quantize_velocity(cfg: ServoConfig, v):
    return jnp.round(v / cfg.velocity_unit) * cfg.velocity_unit


def command(cfg: ServoConfig, state: ServoState, goal) -> tuple[jax.Array, ServoState]:
    """Goal the servos act on this tick, and the state carrying `goal` to the next tick."""
    goal = jnp.asarray(goal, jnp.float32)
    if cfg.latency_ticks == 0:
        return goal, state.replace(pending=goal)
    return state.pending, state.replace(pending=goal)


def torque(cfg: ServoConfig, state: ServoState, goal, qpos7, dt: float) -> tuple[jax.Array, ServoState]:
    """One firmware update: motor torque from the encoder reading (call every physics substep)."""
    p = cfg.arrays()
    err = goal - quantize_position(cfg, qpos7)
    i_err = state.i_err + err * dt
    ki_safe = np.where(p["ki"] > 0, p["ki"], 1.0)
    i_cap = np.where(p["ki"] > 0, p["i_limit"] / ki_safe, 0.0)  # clamp the I term, not the error
    i_err = jnp.clip(i_err, -i_cap, i_cap)
    tau = jnp.clip(p["kp"] * err + p["ki"] * i_err, -p["torque_limit"], p["torque_limit"])
    return tau, state.replace(i_err=i_err, torque=tau)


def effort_reading(cfg: ServoConfig, tau, rng) -> jax.Array:
    """Present Current of each motor (quantised, noisy) times k_t, summed per joint [N*m]."""
    p = cfg.arrays()
    amps = tau / (p["n_motors"] * p["kt"])  # per motor: the load is shared by shadow motors
    units = amps / cfg.current_unit
    noise = cfg.current_noise * jax.random.normal(rng, jnp.shape(tau))
    units = jnp.round(units + noise)
    return units * cfg.current_unit * p["kt"] * p["n_motors"]
