"""Emulator joints backed by the MuJoCo ViperX-300s of sim/ (plain C MuJoCo, `mujoco.mj_step`).

The servos' goal positions drive a position law like the firmware's (sim/servo.py's P gains and
torque limits, the `sysid_p` preset, applied here in numpy each physics step: the task runs with
that preset, not with the tasks' default motor model, which is jax code inside the MJX step); the
joint current the servos report is torque / k_t, so the effort the host reads is the simulated
motor torque. A task from sim.tasks
places its objects (its `reset_task` with a seed) and provides the object pose (`env_state`) and
its success metrics, which the control channel exposes: in the end-to-end test they stand in for a
perception module and for the experimenter's judgement.

sim is imported here only, lazily, when a bus asks for this backend.
"""

from __future__ import annotations

import collections

import numpy as np

# the MjData fields a task's update/metrics read, as a pytree jax.jit accepts
_DataView = collections.namedtuple("_DataView", "qpos qvel site_xpos xpos xquat")


class MujocoJoints:
    def __init__(self, q0=None, task: str = "foam_stop", seed: int = 0, **task_overrides):
        import jax
        import mujoco

        from sim import servo as servo_lib
        from sim import tasks as sim_tasks

        self._mujoco = mujoco
        law = task_overrides.setdefault("servo", servo_lib.preset("sysid_p"))  # the law below
        if not isinstance(law, servo_lib.ServoConfig):
            raise ValueError(f"the MuJoCo emulator runs the P law (servo preset sysid_p, "
                             f"ServoConfig), got a {type(law).__name__}")
        self.task = sim_tasks.make(task, **task_overrides)
        self.m = self.task.mj_model
        self.robot = self.task.robot
        self.d = mujoco.MjData(self.m)
        _, self.task_info = self.task.reset_task(jax.random.key(seed), None)
        for field, value in (self.task_info.get("model_fields") or {}).items():
            getattr(self.m, field)[:] = np.asarray(value)
        scfg = self.task.config.servo
        self.kp = np.asarray(scfg.kp, dtype=np.float64)
        self.torque_limit = np.asarray(scfg.torque_limit, dtype=np.float64)
        self.kt = np.asarray(scfg.kt, dtype=np.float64)
        self.n_motors = np.asarray(scfg.n_motors, dtype=np.float64)
        self.dt = float(self.m.opt.timestep)
        self.ctrl_dt = float(self.task.config.ctrl_dt)
        # default: the task's start command (tool down above the table, gripper closed)
        q0 = np.asarray(self.task.start_command(None) if q0 is None else q0, dtype=np.float64)
        # start hanging in static equilibrium below q0 (as sim's reset does)
        self.d.qpos[:] = np.asarray(self.robot.full_qpos(self.m.qpos0, q0))
        mujoco.mj_forward(self.m, self.d)
        gravity = self.d.qfrc_bias[self.robot.dof_adr].copy()
        self.d.qpos[:] = np.asarray(self.robot.full_qpos(self.m.qpos0, q0 - gravity / self.kp))
        mujoco.mj_forward(self.m, self.d)
        self.load = np.zeros(7)  # external-load hook of the first-order backend (unused here)
        self.tau = np.zeros(7)
        self.t = None
        self._next_metrics_t = 0.0
        self.task_info["prev_tcp"] = np.array(self.d.site_xpos[self.robot.tcp_site], dtype=np.float32)
        self.metrics: dict = {}
        # the task's update/metrics are jax code: jit them once (eager they cost ~50 ms a tick)
        task_ = self.task

        def update(info, view):
            info = task_.update_task(view, info)
            return info, task_.task_metrics(view, info)

        self._update = jax.jit(update)
        self._update_task()  # compile now, not on the first bus packet
        self._sync()

    def _sync(self) -> None:
        self.q = self.d.qpos[self.robot.qpos_adr].copy()
        self.qd = self.d.qvel[self.robot.dof_adr].copy()
        self.current = self.tau / self.kt  # A, all motors of the joint together

    def advance(self, t: float, target, torque, current_cap) -> None:
        if self.t is None:
            self.t = t
            self._next_metrics_t = t + self.ctrl_dt
            return
        target = np.asarray(target, dtype=np.float64)
        torque = np.asarray(torque, dtype=bool)
        # the servos' current cap (Goal Current in current-based position mode) as a torque cap
        limit = np.minimum(self.torque_limit, np.asarray(current_cap, dtype=np.float64) * self.kt)
        steps = int((t - self.t) / self.dt)
        steps = min(steps, int(2.0 / self.dt))  # after a long idle, at most 2 s of physics
        for _ in range(steps):
            q = self.d.qpos[self.robot.qpos_adr]
            self.tau = np.where(torque, np.clip(self.kp * (target - q), -limit, limit), 0.0)
            self.d.ctrl[self.robot.actuator_ids] = self.tau
            self._mujoco.mj_step(self.m, self.d)
            self.t += self.dt
            if self.t >= self._next_metrics_t:
                self._update_task()
                self._next_metrics_t += self.ctrl_dt
        if steps == 0 or t - self.t > 2.0:
            self.t = max(self.t, t - self.dt)
        self._sync()

    def _update_task(self) -> None:
        d = self.d
        view = _DataView(d.qpos.copy(), d.qvel.copy(), d.site_xpos.copy(), d.xpos.copy(), d.xquat.copy())
        info, metrics = self._update(self.task_info, view)
        info = dict(info)
        info["prev_tcp"] = np.array(d.site_xpos[self.robot.tcp_site], dtype=np.float32)
        self.task_info = info
        self.metrics = {k: np.asarray(v).item() for k, v in metrics.items()}

    def object_pose(self):
        return np.asarray(self.task.env_state(self.d, self.task_info), dtype=np.float32)

    def info(self) -> dict:
        """For the control channel's "backend" command: task, hidden mode, success metrics."""
        return {"kind": "mujoco", "task": type(self.task).__name__, "metrics": self.metrics,
                "mode": int(np.asarray(self.task.mode_of(self.task_info)))}
