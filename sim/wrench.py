"""End-effector wrench proxy from joint torques (the paper's Latent Observations metric).

Quasi-static arm: tau_motor + J(q)^T F_ext = g(q), so the wrench the tool exerts on the environment
is  W = -F_ext = (J^T)^+ (tau_motor - g(q)),  with J the 6x6 Jacobian (linear rows, then angular)
of the TCP site over the six arm joints and g the gravity torque. W = (f_x, f_y, f_z, m_x, m_y,
m_z) in the world frame, N and N*m; pressing down on an object gives f_z < 0. Joint friction,
damping and accelerations are not modelled, so treat W as a proxy (errors of a few N where the
shoulder/elbow friction losses hold part of the load).

`episode_wrench(qpos, effort)` works on recorded episodes (numpy + C MuJoCo; any (T, 7) arrays
in ARCHITECTURE joint order, sim or hardware); `wrench_jax(task_or_model, qpos, effort)` is the
same in JAX for batched evaluation (vmap over leading dims yourself).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from sim import robot as robot_lib
from sim._mjx import mjx


def _check(qpos, effort):
    qpos, effort = np.asarray(qpos, np.float64), np.asarray(effort, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] < 6 or effort.shape != qpos.shape:
        raise ValueError(f"episode_wrench needs qpos and effort of the same shape (T, 7); got "
                         f"{qpos.shape} and {effort.shape}")
    if not (np.isfinite(qpos).all() and np.isfinite(effort).all()):
        raise ValueError("episode_wrench got NaN/inf in qpos or effort; clean the episode first")
    return qpos, effort


def episode_wrench(qpos, effort, model: mujoco.MjModel | None = None,
                   subtract_gravity: bool = True) -> np.ndarray:
    """(T, 6) wrench proxy for a recorded episode (follower qpos and effort in N*m)."""
    qpos, effort = _check(qpos, effort)
    m = robot_lib.load_model() if model is None else model
    rb = robot_lib.Robot.from_model(m)
    d = mujoco.MjData(m)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    out = np.zeros((len(qpos), 6))
    cols = rb.arm_dof_adr
    for t in range(len(qpos)):
        d.qpos[:] = np.asarray(rb.full_qpos(m.qpos0, qpos[t].astype(np.float32)))
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jacp, jacr, rb.tcp_site)
        jac = np.vstack([jacp[:, cols], jacr[:, cols]])
        tau = effort[t, :6] - (d.qfrc_bias[cols] if subtract_gravity else 0.0)
        out[t] = np.linalg.pinv(jac.T) @ tau
    return out.astype(np.float32)


def wrench_jax(mj_model: mujoco.MjModel, qpos7, effort7, mjx_model: mjx.Model | None = None,
               subtract_gravity: bool = True) -> jax.Array:
    """(6,) wrench proxy for one follower reading, in JAX (jit/vmap-able)."""
    mx = mjx.put_model(mj_model) if mjx_model is None else mjx_model
    rb = robot_lib.Robot.from_model(mj_model)
    d = mjx.make_data(mx)
    d = d.replace(qpos=rb.full_qpos(mj_model.qpos0, jnp.asarray(qpos7, jnp.float32)))
    # only what the Jacobian and the gravity torque need (no collision / constraint solve)
    d = mjx.com_pos(mx, mjx.kinematics(mx, d))
    d = mjx.rne(mx, mjx.com_vel(mx, d))  # qvel = 0: qfrc_bias is the gravity torque
    body = int(mj_model.site_bodyid[rb.tcp_site])
    jacp, jacr = mjx.jac(mx, d, d.site_xpos[rb.tcp_site], body)  # (nv, 3) each
    cols = rb.arm_dof_adr
    jac_t = jnp.concatenate([jacp[cols], jacr[cols]], axis=1)  # (6 joints, 6) = J^T
    tau = jnp.asarray(effort7, jnp.float32)[:6]
    if subtract_gravity:
        tau = tau - d.qfrc_bias[cols]
    return jnp.linalg.pinv(jac_t) @ tau
