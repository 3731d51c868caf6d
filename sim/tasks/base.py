"""Shared pieces of every MJX contact task (playground form).

`State(data, obs, reward, done, metrics, info)`; `task.reset(rng) -> State`,
`task.step(state, action) -> State` with `action` the 7 absolute joint targets (the leader arm) at
the control rate. One control step runs `n_substeps` physics steps, each preceded by one update of
the Dynamixel servo law (sim/servo.py) and by the task's external force law (`applied_force`).

A task subclasses `ContactTask`, is registered once in `sim.tasks` and fills in the hooks:
  name, teleop_class                            class attributes: the registry name and the
                                                scripted operator (a sim.tasks.teleop.ScriptedTeleop)
  scene, env_state_dim, mode_names, mode_key   class attributes
  reports_force_equilibrium                     class attribute (default False): sim.eval records
                                                the end-effector Fₓ trace and the report compares
                                                its final-second equilibrium with the demos'
  default_config()                              a frozen dataclass extending TaskConfig
  reset_task(rng, data) -> (data, info)         place the object, draw the hidden mode; per-episode
                                                model fields go in info["model_fields"]
                                                (see `place_bodies`)
  env_state(data, info) -> (E,)                 only what a camera could give; its first three
                                                entries are the object's planar pose (x, y, yaw),
                                                which `TaskConfig.pose_noise_*` perturb and
                                                `TaskConfig.observe_pose=False` hides (zeros)
  update_task(data, info) -> info               running quantities after each control step
  task_metrics(data, info) -> dict              must contain "success" (bool) for the episode so far;
                                                every boolean "success*" metric is a success rate
                                                of the evaluation (plug insertion's per attempt)
  applied_force(data, info) -> (nv,)            optional custom force law (default none)
  failure_causes(final, success) -> dict | None optional (default None: no breakdown): why each
                                                failed episode failed, {cause: (N,) bool}, mutually
                                                exclusive, from the final metrics sim.eval keeps
                                                (EvalOutcomes.final); numpy only (the report runs
                                                without jax)

Observations (docs/ARCHITECTURE.md): "qpos", "qvel", "effort" (7 each, the follower as its
servos report it: quantised encoder / velocity, current-like torque in N*m) and "env_state".
Cameras (cam_high, cam_low in sim/assets/stage.xml, cam_left_wrist on the gripper) render on the
host from the batched state (sim/render.py; sim.rollout's host-stepped mode feeds the frames to an
image policy). `TaskConfig.camera_names` + `ContactTask.images` are the seam for frames rendered
inside the jitted step (mjx.render, MuJoCo Warp on an NVIDIA GPU), not implemented: a non-empty
tuple is refused at construction.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from sim import robot as robot_lib
from sim import servo as servo_lib
from sim._mjx import mjx


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    ctrl_dt: float = 0.02  # 50 Hz, as the ALOHA teleop / policy loop
    sim_dt: float = 0.004  # physics (and servo firmware) step
    episode_seconds: float = 6.0
    solver_iterations: int = 4  # capped: under vmap the solver runs until the slowest world converges
    ls_iterations: int = 8
    # MuJoCo's frictional-to-normal constraint impedance ratio (<option impratio>). At 1, MuJoCo's
    # default, a soft contact's friction gives way under a sustained tangential load below
    # mu * F_n and creeps at a rate that grows with that load; larger values make friction
    # "harder" than the normal force "without increasing the actual friction coefficient" (MuJoCo
    # XML reference, option/impratio). Each task's default says why (plug_insert: 10).
    impratio: float = 1.0
    # Multiplies the follower arm's MJCF joint frictionloss (vx300s.xml: shoulder 2.0, elbow 1.15
    # N*m, Menagerie's sysID values): a counterfactual knob, 0 = none. MuJoCo makes frictionloss a
    # soft constraint that creeps like a stiff damper below a few mrad/s (solreffriction 0.02), on
    # top of sim.servo's gearbox friction model (servo.friction_scale).
    arm_frictionloss_scale: float = 1.0
    # The servo law (sim/servo.py PRESETS): the X-series motor model; servo=servo.preset("sysid_p")
    # (--task-set servo=sysid_p, sim.cue --servo sysid_p) is the sysID P law, for comparison
    servo: servo_lib.ServoLaw = servo_lib.MotorServoConfig()
    start_tcp: tuple[float, float, float] = (0.25, 0.0, 0.20)  # leader start, tool pointing down
    start_tcp_noise: float = 0.01  # m, uniform per axis
    camera_names: tuple[str, ...] = ()
    # Camera-like error of env_state's planar pose (x, y, yaw), std (position [m], yaw [rad]);
    # EXACT_POSE below turns it off, for comparison. Per episode: the estimate of a static object
    # from one camera is off by a fixed amount for the whole episode (extrinsic calibration and the
    # detector's bias dominate, and successive frames of a still scene repeat them), so this is the
    # realistic main term; per step: frame-to-frame jitter on top. The "a few mm, ~1 deg"
    # -> (0.003, 0.017) per episode, (0.001, 0.005) per step (judgement, not measured on a camera).
    pose_noise_episode: tuple[float, float] = (0.003, 0.017)
    pose_noise_step: tuple[float, float] = (0.001, 0.005)
    # False: env_state's planar pose (its first three entries) reads as zeros whatever the world,
    # so a policy can tell where the object is only from its cameras (issue 17: the task variant
    # where vision is necessary, e.g. sim.tasks.bottle_press's `bottle_press_hidden_pose`). The
    # scripted operator, a person looking at the scene, still sees it: obs["operator_env_state"]
    # is what env_state would have been (camera-like error included). The physics, the operator
    # and every random draw are those of observe_pose=True: only env_state differs.
    observe_pose: bool = True

    def __post_init__(self):
        if self.impratio <= 0:
            raise ValueError(f"{type(self).__name__}.impratio must be > 0, got {self.impratio}")
        if self.arm_frictionloss_scale < 0:
            raise ValueError(f"{type(self).__name__}.arm_frictionloss_scale must be >= 0, got "
                             f"{self.arm_frictionloss_scale}")
        if min(self.pose_noise_episode + self.pose_noise_step) < 0:
            raise ValueError(f"pose noise std must be >= 0, got pose_noise_episode="
                             f"{self.pose_noise_episode}, pose_noise_step={self.pose_noise_step}")
        ratio = self.ctrl_dt / self.sim_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"ctrl_dt ({self.ctrl_dt}) must be a whole multiple of sim_dt ({self.sim_dt})")


# The noise-free env_state pose, for comparison and for tests of a mechanism that needs the exact
# pose: make(name, **EXACT_POSE)
EXACT_POSE = {"pose_noise_episode": (0.0, 0.0), "pose_noise_step": (0.0, 0.0)}


class ContactTask:
    """Base class: builds the model once, then `reset`/`step` are pure and jit/vmap-able."""

    # The registry name (sim.tasks.TASKS, DatasetMeta.task, the `<name>_<variant>` configs).
    name: ClassVar[str]
    # The scripted operator: a sim.tasks.teleop.ScriptedTeleop subclass (not annotated as one:
    # sim.tasks.teleop imports this module).
    teleop_class: ClassVar[type]
    reports_force_equilibrium: ClassVar[bool] = False
    scene: ClassVar[str] = "scene_table.xml"
    tool_xml: ClassVar[str | None] = None
    env_state_dim: ClassVar[int] = 3
    mode_key: ClassVar[str] = "mode"  # info key of the hidden mode (int), label name in datasets
    mode_names: ClassVar[tuple[str, ...]] = ("none",)
    config_class: ClassVar[type] = TaskConfig
    # Observation keys beyond the architecture's four that only the scripted operator reads (e.g.
    # plug_insert's "plug_lean"); an instance with observe_pose=False adds "operator_env_state".
    operator_obs: ClassVar[dict[str, tuple[int, ...]]] = {}

    def __init__(self, config: TaskConfig | None = None):
        self.config = self.default_config() if config is None else config
        if not isinstance(self.config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, "
                            f"got {type(self.config).__name__}")
        if self.config.camera_names:
            raise NotImplementedError(
                f"in-graph camera rendering (mjx.render) is not implemented (asked for "
                f"{self.config.camera_names}); use camera_names=() and render on the host: "
                "sim.render.HostRenderer, Rollout(..., renderer=...)")
        cfg = self.config
        self.mj_model = self.build_model()
        self.mj_model.opt.timestep = cfg.sim_dt
        self.mj_model.opt.iterations = cfg.solver_iterations
        self.mj_model.opt.ls_iterations = cfg.ls_iterations
        self.mj_model.opt.impratio = cfg.impratio
        self.robot = robot_lib.Robot.from_model(self.mj_model)
        self.mj_model.dof_frictionloss[self.robot.dof_adr] *= cfg.arm_frictionloss_scale
        self.kinematics = robot_lib.Kinematics.from_model(self.mj_model)
        self.mjx_model = mjx.put_model(self.mj_model)
        self._start_gravity = self._gravity_torque(np.asarray(self.start_command(None)))
        self.n_substeps = int(round(cfg.ctrl_dt / cfg.sim_dt))
        self.episode_steps = int(round(cfg.episode_seconds / cfg.ctrl_dt))
        if not cfg.observe_pose:  # whichever task hides the pose, its operator keeps the view
            self.operator_obs = {**self.operator_obs, "operator_env_state": (self.env_state_dim,)}

    # ------------------------------------------------------------------ hooks
    @classmethod
    def default_config(cls) -> TaskConfig:
        return cls.config_class()

    def build_model(self) -> mujoco.MjModel:
        return robot_lib.load_model(self.scene, self.tool_xml)

    def reset_task(self, rng, data: mjx.Data) -> tuple[mjx.Data, dict]:
        return data, {self.mode_key: jnp.int32(0)}

    def env_state(self, data: mjx.Data, info: dict) -> jax.Array:
        return jnp.zeros((self.env_state_dim,), jnp.float32)

    def update_task(self, data: mjx.Data, info: dict) -> dict:
        return info

    def task_metrics(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        return {"success": jnp.bool_(False)}

    def applied_force(self, data: mjx.Data, info: dict) -> jax.Array:
        return data.qfrc_applied

    def failure_causes(self, final: Mapping[str, np.ndarray],
                       success: np.ndarray) -> dict[str, np.ndarray] | None:
        return None

    def images(self, data: mjx.Data) -> dict[str, jax.Array]:
        return {}

    # ------------------------------------------------------------- helpers
    def make_teleop(self, **overrides):
        """This task's scripted operator; `overrides` replace fields of its default config."""
        cls = self.teleop_class
        return cls(self, dataclasses.replace(cls.config_class(), **overrides))

    def episode_labels(self, mode: int) -> dict:
        """Dataset labels of an episode in hidden mode `mode` (index and name)."""
        return {self.mode_key: int(mode), "mode": self.mode_names[int(mode)]}

    def mode_name_of(self, labels: dict) -> str:
        """An episode's hidden-mode name from its dataset labels (stored as index or as name)."""
        if self.mode_key not in labels:
            raise KeyError(f"episode labels {labels} lack the hidden mode {self.mode_key!r}")
        v = labels[self.mode_key]
        return self.mode_names[int(v)] if isinstance(v, int | np.integer) else str(v)

    def tcp_pos(self, data: mjx.Data) -> jax.Array:
        return data.site_xpos[self.robot.tcp_site]

    def start_command(self, rng) -> jax.Array:
        """The leader's first command: the start TCP (with noise; none for rng=None), tool down,
        gripper closed."""
        cfg = self.config
        p = jnp.asarray(cfg.start_tcp, jnp.float32)
        if rng is not None:
            p = p + jax.random.uniform(rng, (3,), minval=-cfg.start_tcp_noise,
                                       maxval=cfg.start_tcp_noise)
        q6 = self.kinematics.ik_tool_down(p)
        return jnp.concatenate([q6, jnp.array([robot_lib.GRIPPER_CLOSED])]).astype(jnp.float32)

    def _gravity_torque(self, q7: np.ndarray) -> np.ndarray:
        """Joint gravity torque (7,) at rest in pose q7 (C MuJoCo, host side)."""
        d = mujoco.MjData(self.mj_model)
        d.qpos[:] = np.asarray(self.robot.full_qpos(self.mj_model.qpos0, q7))
        mujoco.mj_forward(self.mj_model, d)
        return d.qfrc_bias[self.robot.dof_adr].astype(np.float32)

    def _observe(self, data: mjx.Data, info: dict, rng) -> dict[str, jax.Array]:
        scfg = self.config.servo
        seen = self._noisy_pose(self.env_state(data, info), info, rng).astype(jnp.float32)
        obs = {
            "qpos": servo_lib.quantize_position(scfg, self.robot.qpos(data)).astype(jnp.float32),
            "qvel": servo_lib.quantize_velocity(scfg, self.robot.qvel(data)).astype(jnp.float32),
            "effort": servo_lib.effort_reading(scfg, info["servo"].torque, rng).astype(jnp.float32),
            "env_state": seen,
        }
        if not self.config.observe_pose:  # a constant pose for the policy, the view for the operator
            obs["env_state"] = seen.at[:3].set(0.0)
            obs["operator_env_state"] = seen
        obs.update(self.images(data))
        return obs

    def _pose_error(self, rng, std) -> jax.Array:
        """(env_state_dim,) a normal error on (x, y, yaw), zero on the rest."""
        scale = jnp.zeros((self.env_state_dim,), jnp.float32).at[:3].set(
            jnp.array([std[0], std[0], std[1]], jnp.float32))
        return scale * jax.random.normal(rng, (self.env_state_dim,))

    def _noisy_pose(self, env_state, info, rng) -> jax.Array:
        """env_state with the configured camera error (the sensor-noise key folded: the effort
        reading's draws stay as they are; with the noise off env_state is returned unchanged)."""
        cfg = self.config
        if any(cfg.pose_noise_episode):
            env_state = env_state + info["pose_error"]
        if any(cfg.pose_noise_step):
            env_state = env_state + self._pose_error(jax.random.fold_in(rng, 0xCA3), cfg.pose_noise_step)
        return env_state

    # ---------------------------------------------------------------- API
    def reset(self, rng) -> State:
        r_cmd, r_task, r_obs, r_next = jax.random.split(rng, 4)
        goal = self.start_command(r_cmd)
        rb = self.robot
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=rb.full_qpos(self.mj_model.qpos0, goal))
        data, info = self.reset_task(r_task, data)
        m = self.model(info)
        # start in static equilibrium: the follower hangs below its goal by gravity / kp (gravity
        # torque of the nominal start pose, computed once on the host: keeps mjx.forward out of
        # the compiled reset; the first mjx.step recomputes every derived quantity anyway)
        gravity = jnp.asarray(self._start_gravity)
        q_follow = goal - gravity / jnp.asarray(self.config.servo.kp)
        data = mjx.kinematics(m, data.replace(qpos=rb.full_qpos(data.qpos, q_follow)))
        servo = servo_lib.init_state(goal).replace(torque=gravity)
        info = {**info, "rng": r_next, "step": jnp.int32(0), "servo": servo,
                "start_cmd": goal, "prev_tcp": self.tcp_pos(data)}
        if any(self.config.pose_noise_episode):  # a key folded out of the reset key: other draws unchanged
            info["pose_error"] = self._pose_error(jax.random.fold_in(rng, 0xCA3),
                                                  self.config.pose_noise_episode)
        info = self.update_task(data, info)
        obs = self._observe(data, info, r_obs)
        metrics = self._metrics(data, info)
        return State(data=data, obs=obs, reward=jnp.float32(0.0), done=jnp.bool_(False),
                     metrics=metrics, info=info)

    def step(self, state: State, action) -> State:
        cfg, rb = self.config, self.robot
        info = dict(state.info)
        m = self.model(info)
        rng, r_obs = jax.random.split(info["rng"])
        action = jnp.clip(jnp.asarray(action, jnp.float32), rb.jnt_range[:, 0], rb.jnt_range[:, 1])
        goal, servo = servo_lib.command(cfg.servo, info["servo"], action)

        def substep(carry, _):
            data, servo = carry
            tau, servo = servo_lib.torque(cfg.servo, servo, goal, rb.qpos(data), cfg.sim_dt)
            data = data.replace(ctrl=data.ctrl.at[rb.actuator_ids].set(tau),
                                qfrc_applied=self.applied_force(data, info))
            return (mjx.step(m, data), servo), None

        (data, servo), _ = jax.lax.scan(substep, (state.data, servo), None, length=self.n_substeps)
        info.update(rng=rng, step=info["step"] + 1, servo=servo)
        info = self.update_task(data, info)
        info["prev_tcp"] = self.tcp_pos(data)
        obs = self._observe(data, info, r_obs)
        metrics = self._metrics(data, info)
        done = (info["step"] >= self.episode_steps) | metrics["nan"]
        return State(data=data, obs=obs, reward=metrics["success"].astype(jnp.float32),
                     done=done, metrics=metrics, info=info)

    def _metrics(self, data, info) -> dict[str, jax.Array]:
        metrics = dict(self.task_metrics(data, info))
        metrics["nan"] = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        for k, v in metrics.items():  # an episode that went NaN fails every success metric
            if k.startswith("success"):
                metrics[k] = v & ~metrics["nan"]
        return metrics

    def place_bodies(self, placements: dict) -> dict[str, jax.Array]:
        """Per-episode model fields that put static bodies at new poses:
        `{"body": (pos (3,), quat (4,))}` -> `{"body_pos", "body_quat"}` for info["model_fields"].

        MJX does not move the children of mocap bodies (it overwrites mocap xpos after the tree
        pass), so objects with jointed parts are placed through the model's body_pos instead."""
        pos = jnp.asarray(self.mj_model.body_pos, jnp.float32)
        quat = jnp.asarray(self.mj_model.body_quat, jnp.float32)
        for name, (p, q) in placements.items():
            bid = body_index(self.mj_model, name)
            pos, quat = pos.at[bid].set(p), quat.at[bid].set(q)
        return {"body_pos": pos, "body_quat": quat}

    def model(self, info: dict) -> mjx.Model:
        """The MJX model of this episode: the shared one with info["model_fields"] replaced."""
        fields = info.get("model_fields")
        return self.mjx_model.replace(**fields) if fields else self.mjx_model

    def tcp_speed(self, data: mjx.Data, info: dict) -> jax.Array:
        """TCP speed over the last control step [m/s] (call in update_task, before prev_tcp moves)."""
        return jnp.linalg.norm(self.tcp_pos(data) - info["prev_tcp"]) / self.config.ctrl_dt

    def mode_of(self, info: dict) -> jax.Array:
        return info[self.mode_key]


def uniform_planar_pose(rng, center, half_range, yaw_range):
    """Object planar pose (x, y, yaw) drawn uniformly in a box around `center`."""
    r_xy, r_yaw = jax.random.split(rng)
    xy = jnp.asarray(center, jnp.float32) + jax.random.uniform(
        r_xy, (2,), minval=-1.0, maxval=1.0) * jnp.asarray(half_range, jnp.float32)
    yaw = jax.random.uniform(r_yaw, (), minval=-yaw_range, maxval=yaw_range)
    return xy, yaw


def yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)])


def body_index(m: mujoco.MjModel, body: str) -> int:
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid < 0:
        raise KeyError(f"body {body!r} not in the scene")
    return int(bid)


def joint_qpos_adr(m: mujoco.MjModel, joint: str) -> int:
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if jid < 0:
        raise KeyError(f"joint {joint!r} not in the scene")
    return int(m.jnt_qposadr[jid])


def joint_dof_adr(m: mujoco.MjModel, joint: str) -> int:
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if jid < 0:
        raise KeyError(f"joint {joint!r} not in the scene")
    return int(m.jnt_dofadr[jid])

