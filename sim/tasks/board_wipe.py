"""Board Wipe: press an eraser onto a whiteboard and wipe a marker stroke with normal force.

The paper's task: grasp an eraser, lift it, press it on the board and wipe laterally with a clear
downward force. Here the eraser is already held: it is a box fixed in the gripper body
(`tool_eraser.xml`), a documented simplification of the grasp-and-lift phase, which MJX's contact
model makes fragile and which carries no force cue. Everything after it is real contact physics:
the eraser face is a box that collides only with the board face (one box-box pair), the board face
rides on a stiff vertical spring, and the follower presses only as hard as its position servos are
made to by a leader that goes *below* the surface (the implicit leader-follower cue).

Randomised per episode: the board's planar pose (x, y, yaw; observable, env_state) and its height
offset, one of `height_offsets` (the hidden mode: a few mm that a camera does not resolve) plus a
small uniform jitter.

Normal force = board spring stiffness * deflection. The marker stroke runs along the board's x
axis over [-stroke_half, +stroke_half], split into `n_cells` cells. A cell is wiped when the
eraser face's centre is over it (within `lateral_tol` of the stroke line) while the normal force is
above `force_threshold`. Success: at least `coverage_required` of the cells wiped.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco

from sim import robot as robot_lib
from sim.tasks import base

ERASER_SITE = "eraser_face"
ERASER_BELOW_TCP = 0.02  # m, eraser face beyond the fingertips along the tool axis (tool_eraser.xml)
ERASER_GRIP = 0.025 / robot_lib.FINGER_PER_RAD  # gripper angle [rad] whose pads touch the eraser


@dataclasses.dataclass(frozen=True)
class BoardWipeConfig(base.TaskConfig):
    episode_seconds: float = 6.0
    start_tcp: tuple[float, float, float] = (0.27, 0.0, 0.12)
    center: tuple[float, float] = (0.36, 0.0)  # board centre, uniform box around it [m]
    half_range: tuple[float, float] = (0.02, 0.05)
    yaw_range: float = 0.25  # rad
    board_height: float = 0.02  # nominal undeformed height of the board face [m]
    height_offsets: tuple[float, ...] = (-0.004, 0.0, 0.004)  # hidden mode [m]
    height_jitter: float = 0.001  # uniform +- within a mode [m]
    stiffness: float = 10000.0  # board spring [N/m]
    damping: float = 100.0  # N*s/m
    stroke_half: float = 0.06  # marker stroke half length along the board x axis [m]
    n_cells: int = 24
    lateral_tol: float = 0.02  # m
    force_threshold: float = 30.0  # N
    coverage_required: float = 0.8

    def __post_init__(self):
        super().__post_init__()
        if not self.height_offsets:
            raise ValueError("BoardWipeConfig.height_offsets needs at least one height mode")
        if self.n_cells < 1:
            raise ValueError(f"BoardWipeConfig.n_cells must be >= 1, got {self.n_cells}")


class BoardWipe(base.ContactTask):
    scene = "scene_board_wipe.xml"
    tool_xml = (Path(robot_lib.ASSETS_DIR) / "tool_eraser.xml").read_text()
    env_state_dim = 3  # board x, y, yaw
    mode_key = "height_mode"
    config_class = BoardWipeConfig

    @property
    def mode_names(self) -> tuple[str, ...]:
        return tuple(f"{h * 1000:+.0f}mm" for h in self.config.height_offsets)

    def build_model(self) -> mujoco.MjModel:
        m = super().build_model()
        self._board_q = base.joint_qpos_adr(m, "board_z")
        self._board_dof = base.joint_dof_adr(m, "board_z")
        self._mocap = base.mocap_index(m, "board_base")
        self._face_site = int(m.site(ERASER_SITE).id)
        m.jnt_stiffness[m.joint("board_z").id] = self.config.stiffness
        m.dof_damping[self._board_dof] = self.config.damping
        return m

    def start_command(self, rng):
        cmd = super().start_command(rng)
        return cmd.at[6].set(ERASER_GRIP)  # fingers resting on the held eraser

    def reset_task(self, rng, data):
        cfg = self.config
        r_pose, r_mode, r_jit = jax.random.split(rng, 3)
        xy, yaw = base.uniform_planar_pose(r_pose, cfg.center, cfg.half_range, cfg.yaw_range)
        mode = jax.random.randint(r_mode, (), 0, len(cfg.height_offsets))
        offset = jnp.asarray(cfg.height_offsets, jnp.float32)[mode] + jax.random.uniform(
            r_jit, (), minval=-cfg.height_jitter, maxval=cfg.height_jitter)
        top = jnp.float32(cfg.board_height) + offset
        data = data.replace(
            mocap_pos=data.mocap_pos.at[self._mocap].set(jnp.concatenate([xy, top[None]])),
            mocap_quat=data.mocap_quat.at[self._mocap].set(base.yaw_quat(yaw)))
        info = {self.mode_key: mode.astype(jnp.int32), "board_top": top,
                "pose": jnp.append(xy, yaw).astype(jnp.float32),
                "wiped": jnp.zeros((cfg.n_cells,), jnp.bool_),
                "force": jnp.float32(0.0), "max_force": jnp.float32(0.0)}
        return data, info

    def env_state(self, data, info):
        return info["pose"]

    # ------------------------------------------------------------------ task quantities
    def normal_force(self, data) -> jax.Array:
        """Board spring force [N] (quasi-static normal contact force of the eraser)."""
        return self.config.stiffness * jnp.maximum(-data.qpos[self._board_q], 0.0)

    def eraser_in_board_frame(self, data, info) -> jax.Array:
        """(s, lateral, height above the undeformed face) of the eraser face centre."""
        p = data.site_xpos[self._face_site]
        x, y, yaw = info["pose"][0], info["pose"][1], info["pose"][2]
        dx, dy = p[0] - x, p[1] - y
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        return jnp.stack([c * dx + s * dy, -s * dx + c * dy, p[2] - info["board_top"]])

    def update_task(self, data, info):
        cfg = self.config
        force = self.normal_force(data)
        s, lat, _ = self.eraser_in_board_frame(data, info)
        u = (s + cfg.stroke_half) / (2 * cfg.stroke_half)  # 0 ... 1 along the stroke
        cell = jnp.floor(u * cfg.n_cells).astype(jnp.int32)
        on_stroke = (u >= 0) & (u < 1) & (jnp.abs(lat) < cfg.lateral_tol)
        wiping = on_stroke & (force > cfg.force_threshold)
        hit = (jnp.arange(cfg.n_cells) == cell) & wiping
        return {**info, "force": force, "max_force": jnp.maximum(info["max_force"], force),
                "wiped": info["wiped"] | hit}

    def task_metrics(self, data, info):
        cfg = self.config
        coverage = jnp.mean(info["wiped"].astype(jnp.float32))
        return {"success": coverage >= cfg.coverage_required, "coverage": coverage,
                "force": info["force"], "max_force": info["max_force"],
                "in_contact": info["force"] > cfg.force_threshold}
