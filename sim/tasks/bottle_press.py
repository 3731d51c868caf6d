"""Soft Bottle Press: press a collapsible bottle that is in one of two visually identical modes.

Hidden mode (drawn with P(soft) = `soft_fraction`): *stiff* (locked: a linear spring of
`k_stiff`) or *soft* (vented: `k_soft` up to a buckling peak at `buckle_depth`, then a drop to
`plateau_force` and collapse down to the slide's limit). The cap force law acts through
qfrc_applied. env_state is the bottle's planar pose (x, y, yaw), which a camera gives; the mode
is not observable except through the arm's response.

Success: stiff -> the contact force never exceeded `max_force`, the compression stayed below
`stiff_max_compression` and the TCP ended at least `retreat_height` above the cap top;
soft -> the bottle was collapsed to `collapse_depth` without exceeding `max_force`.

`bottle_press_hidden_pose` (issue 17's task where vision is necessary) is this task with
`observe_pose=False`: env_state reads (0, 0, 0) whatever the bottle's pose, so a policy can find
the bottle only through a camera; the world, the operator (who still sees the bottle) and every
random draw are bottle_press's, so its demonstrations are bottle_press's with env_state zeroed. The
pose range is bottle_press's own (x ±4 cm, y ±6 cm against a 6 cm wide cap: a trajectory that
ignores the pose misses the cap in most episodes), not widened for the camera's sake.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sim.tasks import base, teleop

STIFF, SOFT = 0, 1


@dataclasses.dataclass(frozen=True)
class BottlePressConfig(base.TaskConfig):
    # s: with the motor-model servos and the varied operators (sim.tasks.teleop.TeleopConfig)
    # the follower needs ~1.5 s from the end of the approach to the cap (coming to rest at the
    # hover, then ~20 mm of leader travel before it moves) and lifts off ~40 mm behind the leader
    episode_seconds: float = 6.0
    top: float = 0.10  # undeformed cap top [m] (visible)
    center: tuple[float, float] = (0.36, 0.0)
    half_range: tuple[float, float] = (0.04, 0.06)
    yaw_range: float = 0.5
    soft_fraction: float = 0.5
    k_stiff: float = 6000.0  # N/m, locked bottle
    k_soft: float = 600.0  # N/m, vented bottle before buckling
    buckle_depth: float = 0.005  # m, soft peak at k_soft * buckle_depth
    plateau_force: float = 1.5  # N, after buckling
    buckle_width: float = 0.007  # m over which the force drops to the plateau
    max_force: float = 25.0  # N, limit in both modes
    stiff_max_compression: float = 0.010  # m
    collapse_depth: float = 0.025  # m, soft-mode target
    retreat_height: float = 0.03  # m above the cap top at the end (stiff)
    touch_force: float = 1.0  # N: the stiff bottle must have been pressed (no credit for never touching it)


def cap_force(cfg: BottlePressConfig, compression, soft):
    """Upward force of the bottle on its cap [N] as a function of compression [m]."""
    x = jnp.maximum(compression, 0.0)
    peak = cfg.k_soft * cfg.buckle_depth
    drop = jnp.clip((x - cfg.buckle_depth) / cfg.buckle_width, 0.0, 1.0)
    f_soft = jnp.where(x < cfg.buckle_depth, cfg.k_soft * x, peak - (peak - cfg.plateau_force) * drop)
    return jnp.where(soft, f_soft, cfg.k_stiff * x)


# ----------------------------------------------------------------------- scripted teleoperator
@dataclasses.dataclass(frozen=True)
class BottlePressTeleopConfig(teleop.TeleopConfig):
    pause_s: tuple[float, float] = (0.2, 0.4)  # hover, the follower at rest, before pressing
    # m above the cap: the follower's room to descend before contact, as Foam Stop (see there)
    approach_clearance: float = 0.045
    collapse_margin: float = 0.005  # m: press until the cap is seen this far past collapse_depth
    # m: pull back until the follower is seen this far above where the resistance was noticed
    # (twice the task's retreat_height: clearly off the bottle, whatever the servos' sag)
    retreat_to: float = 0.06


class BottlePressTeleop(teleop.ScriptedTeleop):
    """Hover above the bottle until the follower has come to rest there, press down at a steady
    speed; if the follower visibly stalls on the bottle (it resists: it slows to a fraction of its
    own descent speed, `watch_own_descent`), pull back after a reaction time until the follower is
    seen well clear of it; if the bottle gives way, keep pressing until it is seen collapsed, then
    hold. The vented bottle barely slows the follower before it buckles (k_soft = 600 N/m against
    the servos' 500-1300 N/m vertical stiffness), the locked one (6000 N/m) stops it."""

    config_class = BottlePressTeleopConfig
    APPROACH, PRESS, HOLD, RETREAT = 0, 1, 2, 3

    def draw_params(self, rng):
        c = self.config
        r = jax.random.split(rng, 2)
        p = super().draw_params(r[0])
        p["pause_ticks"] = jnp.round(teleop.draw(r[1], c.pause_s) / self.dt).astype(jnp.int32)
        return p

    def plan(self, obs, ts):
        c, p, dt, tc = self.config, ts.params, self.dt, self.task.config
        view = self.scene_view(obs)
        above = jnp.stack([view[0], view[1],
                           jnp.float32(tc.top + c.approach_clearance)])
        up = jnp.array([0.0, 0.0, 1.0], jnp.float32)
        ph = ts.phase
        seen = self.follower_seen(ts)
        # the press begins after the hover, with the follower at rest
        ts, pressing, react = self.hover_then_watch(ts, self.PRESS, p["pause_ticks"])

        tcp_approach = teleop.move_toward(ts.tcp, above, p["move_speed"] * dt)
        tcp_press = ts.tcp - up * jnp.where(pressing, p["descend_speed"] * dt, 0.0)
        # pulling back off the bottle is a free-space move: at the transfer speed
        tcp_retreat = self.lift_until_seen(ts, ts.anchor[2] + c.retreat_to, p["move_speed"])
        tcp = jnp.select([ph == self.APPROACH, ph == self.PRESS, ph == self.HOLD],
                         [tcp_approach, tcp_press, ts.tcp], tcp_retreat)

        ts = ts.replace(tcp=tcp)
        reached = (ph == self.APPROACH) & (jnp.linalg.norm(tcp_approach - above) < 1e-4)
        ts = self.enter(ts, reached, self.PRESS)
        collapsed = (ph == self.PRESS) & (seen[2] <= tc.top - tc.collapse_depth - c.collapse_margin)
        ts = self.enter(ts, collapsed, self.HOLD)
        return self.enter(ts, pressing & react & ~collapsed, self.RETREAT)


# ---------------------------------------------------------------------------------------- the task
class BottlePress(base.ContactTask):
    name = "bottle_press"
    teleop_class = BottlePressTeleop
    scene = "scene_bottle_press.xml"
    env_state_dim = 3
    mode_key = "stiffness_mode"
    mode_names = ("stiff", "soft")
    config_class = BottlePressConfig

    def build_model(self):
        m = super().build_model()
        self._cap_q = base.joint_qpos_adr(m, "bottle_z")
        self._cap_dof = base.joint_dof_adr(m, "bottle_z")
        return m

    def reset_task(self, rng, data):
        cfg = self.config
        r_pose, r_mode = jax.random.split(rng)
        xy, yaw = base.uniform_planar_pose(r_pose, cfg.center, cfg.half_range, cfg.yaw_range)
        soft = jax.random.bernoulli(r_mode, cfg.soft_fraction)
        fields = self.place_bodies({"bottle_base": (jnp.append(xy, cfg.top), base.yaw_quat(yaw))})
        info = {"model_fields": fields, self.mode_key: soft.astype(jnp.int32),
                "pose": jnp.append(xy, yaw), "force": jnp.float32(0.0),
                "max_force": jnp.float32(0.0), "max_compression": jnp.float32(0.0)}
        return data, info

    def env_state(self, data, info):
        return info["pose"]

    def compression(self, data):
        return jnp.maximum(-data.qpos[self._cap_q], 0.0)

    def applied_force(self, data, info):
        f = cap_force(self.config, self.compression(data), info[self.mode_key] == SOFT)
        return jnp.zeros_like(data.qfrc_applied).at[self._cap_dof].set(f)

    def update_task(self, data, info):
        c = self.compression(data)
        f = cap_force(self.config, c, info[self.mode_key] == SOFT)
        return {**info, "force": f, "max_force": jnp.maximum(info["max_force"], f),
                "max_compression": jnp.maximum(info["max_compression"], c)}

    def task_metrics(self, data, info):
        cfg = self.config
        soft = info[self.mode_key] == SOFT
        within = info["max_force"] <= cfg.max_force
        retreated = self.tcp_pos(data)[2] >= cfg.top + cfg.retreat_height
        ok_stiff = within & (info["max_compression"] < cfg.stiff_max_compression) & retreated
        ok_stiff = ok_stiff & (info["max_force"] >= cfg.touch_force)  # it was pressed at all
        ok_soft = within & (info["max_compression"] >= cfg.collapse_depth)
        return {"success": jnp.where(soft, ok_soft, ok_stiff), "force": info["force"],
                "max_force": info["max_force"], "compression": self.compression(data),
                "max_compression": info["max_compression"], "retreated": retreated}


class BottlePressHiddenPose(BottlePress):
    """bottle_press with the bottle's pose hidden from env_state (module docstring)."""

    name = "bottle_press_hidden_pose"

    @classmethod
    def default_config(cls) -> BottlePressConfig:
        return dataclasses.replace(super().default_config(), observe_pose=False)
