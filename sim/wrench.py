"""End-effector wrench proxy from joint torques (the paper's Latent Observations metric).

Quasi-static arm: tau_motor + J(q)^T F_ext = g(q), so the wrench the tool exerts on the environment
is  W = -F_ext = (J^T)^+ (tau_motor - g(q)),  with J the 6x6 Jacobian (linear rows, then angular)
of the TCP site over the six arm joints and g the gravity torque. W = (f_x, f_y, f_z, m_x, m_y,
m_z) in the world frame, N and N*m; pressing down on an object gives f_z < 0. Joint friction,
damping and accelerations are not modelled, so treat W as a proxy (errors of a few N where the
shoulder/elbow friction losses hold part of the load).

`episode_wrench(qpos, effort)` works on recorded episodes (numpy + C MuJoCo; any (T, 7) arrays
in ARCHITECTURE joint order, sim or hardware); `ee_force_x` is its Fₓ in the TCP frame (the tool
axis), the trace sim.eval records and the report plots, from the same formula (`_world_wrench`);
`demo_force_x(dataset)` gives it for a recorded dataset's episodes per hidden mode;
`wrench_jax(task_or_model, qpos, effort)` is the same in JAX for batched evaluation (vmap over
leading dims yourself).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from actjax.dataset import DatasetError, EpisodeStore
from sim import robot as robot_lib
from sim import tasks as sim_tasks
from sim._mjx import mjx


def _check(qpos, effort, where: str):
    qpos, effort = np.asarray(qpos, np.float64), np.asarray(effort, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 7 or effort.shape != qpos.shape:
        raise ValueError(f"{where} needs qpos and effort of the same shape (T, 7); got "
                         f"{qpos.shape} and {effort.shape}")
    return qpos, effort


def _world_wrench(m: mujoco.MjModel, qpos: np.ndarray, effort: np.ndarray,
                  subtract_gravity: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The formula, per step: (T, 6) wrench proxy in the world frame and (T, 3, 3) TCP site
    orientations, float64. Only the kinematics loop over steps (C MuJoCo, no per-step jax calls);
    the pseudo-inverses are one batched call: a 6 x 6 pinv per step in a Python loop was 70 % of
    the time, and a study's evaluation sends millions of steps through here."""
    rb = robot_lib.Robot.from_model(m)
    full = np.tile(m.qpos0, (len(qpos), 1))
    full[:, rb.qpos_adr] = qpos
    full[:, rb.finger_qpos_adr] = qpos[:, 6:7] * robot_lib.FINGER_PER_RAD
    cols = rb.arm_dof_adr
    d = mujoco.MjData(m)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    jac_t, tau = np.empty((len(qpos), 6, 6)), effort[:, :6].copy()
    rot = np.empty((len(qpos), 3, 3))
    for t in range(len(qpos)):
        d.qpos[:] = full[t]
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jacp, jacr, rb.tcp_site)
        jac_t[t, :, :3], jac_t[t, :, 3:] = jacp[:, cols].T, jacr[:, cols].T
        if subtract_gravity:
            tau[t] -= d.qfrc_bias[cols]
        rot[t] = d.site_xmat[rb.tcp_site].reshape(3, 3)
    wrench = np.einsum("tij,tj->ti", np.linalg.pinv(jac_t), tau)
    return wrench, rot


def episode_wrench(qpos, effort, model: mujoco.MjModel | None = None,
                   subtract_gravity: bool = True) -> np.ndarray:
    """(T, 6) wrench proxy for a recorded episode (follower qpos and effort in N*m)."""
    qpos, effort = _check(qpos, effort, "episode_wrench")
    if not (np.isfinite(qpos).all() and np.isfinite(effort).all()):
        raise ValueError("episode_wrench got NaN/inf in qpos or effort; clean the episode first")
    m = robot_lib.load_model() if model is None else model
    return _world_wrench(m, qpos, effort, subtract_gravity)[0].astype(np.float32)


def ee_force_x(qpos, effort, model: mujoco.MjModel | None = None) -> np.ndarray:
    """Fₓ of the end-effector wrench proxy in the TCP frame (x = tool axis), per step, N.

    `episode_wrench`'s force rotated into the TCP site frame; with the tool pointing down,
    pressing on an object gives Fₓ > 0. Demonstrations and rollouts both go through this function,
    so their curves are comparable. qpos/effort: (T, 7) -> (T,), or (N, T, 7) -> (N, T)."""
    m = robot_lib.load_model() if model is None else model
    if np.ndim(qpos) == 3:  # one pass over all N x T steps (the batched pinv amortises best)
        if np.shape(effort) != np.shape(qpos) or np.shape(qpos)[2] != 7:
            raise ValueError(f"ee_force_x needs qpos and effort of the same shape (N, T, 7); got "
                             f"{np.shape(qpos)} and {np.shape(effort)}")
        n, t = np.shape(qpos)[:2]
        return ee_force_x(np.reshape(qpos, (n * t, -1)), np.reshape(effort, (n * t, -1)),
                          m).reshape(n, t)
    qpos, effort = _check(qpos, effort, "ee_force_x")
    wrench, rot = _world_wrench(m, qpos, effort)
    return np.einsum("ti,ti->t", rot[:, :, 0], wrench[:, :3]).astype(np.float32)


def demo_force_x(dataset_path: str | Path) -> dict[str, list[np.ndarray]]:
    """The demonstrations' Fₓ traces (TCP frame) per hidden-mode name, from a recorded dataset."""
    store = EpisodeStore.open(dataset_path)
    if store.meta.task not in sim_tasks.TASKS:
        raise DatasetError(f"dataset {dataset_path} is of task {store.meta.task!r}, not a sim task "
                           f"({sorted(sim_tasks.TASKS)}); pass a dataset recorded by sim.record")
    task = sim_tasks.make(store.meta.task)
    model = robot_lib.load_model()
    out: dict[str, list[np.ndarray]] = {}
    for i in range(len(store)):
        ep = store[i]
        out.setdefault(task.mode_name_of(ep.labels), []).append(
            ee_force_x(ep.follower_qpos, ep.follower_effort, model))
    return out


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
