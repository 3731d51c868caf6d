"""Foam Stop: descend onto a textureless compliant foam block and stop at light contact.

The block's height is one of `heights` (hidden mode, drawn uniformly); its planar pose is drawn in
a box and is observable (env_state = x, y, yaw: what the top camera gives). The foam top is a slide
joint with a spring, so the contact force is the spring force k * compression, read from the state.

Success (at the episode's end): the TCP has been at rest (speed < `rest_speed`) for the last
`rest_seconds` with the foam force inside `force_band` the whole time (in contact, neither floating
nor pushing through), and the compression never exceeded `max_compression`. The band is set around
the scripted demonstrations' equilibrium (measured figures in README / bench).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from sim.tasks import base, teleop


@dataclasses.dataclass(frozen=True)
class FoamStopConfig(base.TaskConfig):
    # s: the slowest varied operator (sim.tasks.teleop.TeleopConfig's speed factor 0.75: 15
    # mm/s descent) on the 4 cm block needs ~7.5 s with the sysid_p servos, whose follower hangs
    # only ~10 mm below the hovering leader (32 mm with xm_motor), so the leader travels ~80 mm:
    # approach <= 1.5 s, the follower coming to rest at the hover ~0.6 s, the descent ~5.3 s,
    # reaction, 0.5 s at rest (measured: the last settle began at 6.8 s of 48 varied episodes)
    episode_seconds: float = 8.0
    heights: tuple[float, ...] = (0.04, 0.06, 0.08)  # undeformed top [m], hidden mode
    center: tuple[float, float] = (0.36, 0.0)
    half_range: tuple[float, float] = (0.04, 0.06)  # uniform planar offset [m]
    yaw_range: float = 0.5  # rad
    stiffness: float = 3000.0  # N/m
    damping: float = 20.0  # N*s/m
    force_band: tuple[float, float] = (2.5, 15.0)  # N, success band
    max_compression: float = 0.012  # m; beyond this the gripper pushed through
    rest_speed: float = 0.01  # m/s
    rest_seconds: float = 0.5


# ----------------------------------------------------------------------- scripted teleoperator
@dataclasses.dataclass(frozen=True)
class FoamStopTeleopConfig(teleop.TeleopConfig):
    pause_s: tuple[float, float] = (0.2, 0.4)  # hover, the follower at rest, before descending
    # m: the leader hovers this far above the highest top, the follower hanging lower by the
    # servos' sag (at the hover, measured: up to 32 mm with xm_motor, 10 with sysid_p): 45 mm
    # leaves the follower >= 12 mm for `watch_own_descent`, arm_drop (3 mm) and one judging
    # window at the fastest descent (0.2 s at 44 mm/s)
    approach_clearance: float = 0.045
    # m: keep the follower this far below where it was seen when the stall was noticed ("light
    # contact": pressed visibly into the foam, 3-6 N of its 3000 N/m beyond the stall point), by
    # watching it. Above one encoder step at the tool (~0.5 mm, 1.5 N of foam), which the visual
    # servo cannot resolve: at 0-1 mm the stiffer sysid_p follower settled near the band's floor
    press_depth: tuple[float, float] = (0.001, 0.002)
    settle_gain: float = 0.15  # per tick, of the follower's height error fed to the leader
    settle_speed: float = 0.02  # m/s, fastest leader correction while settling


class FoamStopTeleop(teleop.ScriptedTeleop):
    """Hover above the block until the follower has come to rest there, descend at a steady speed,
    and when the follower visibly stalls on the foam (it slows to a fraction of its own descent
    speed: `watch_own_descent`), after a reaction time hold the follower `press_depth` below where
    it was seen to stall: the operator moves the leader by what they see of the follower's height
    (slow visual servo), never by force."""

    config_class = FoamStopTeleopConfig
    APPROACH, DESCEND, SETTLE = 0, 1, 2

    def draw_params(self, rng):
        c = self.config
        r = jax.random.split(rng, 3)
        p = super().draw_params(r[0])
        p["pause_ticks"] = jnp.round(teleop.draw(r[1], c.pause_s) / self.dt).astype(jnp.int32)
        p["press_depth"] = teleop.draw(r[2], c.press_depth)
        return p

    def plan(self, obs, ts):
        c, p, dt = self.config, ts.params, self.dt
        z_above = max(self.task.config.heights) + c.approach_clearance
        view = self.scene_view(obs)
        above = jnp.stack([view[0], view[1], jnp.float32(z_above)])
        down = jnp.array([0.0, 0.0, 1.0], jnp.float32)
        ph = ts.phase
        # the descent begins after the hover, with the follower at rest
        ts, descending, react = self.hover_then_watch(ts, self.DESCEND, p["pause_ticks"])

        tcp_approach = teleop.move_toward(ts.tcp, above, p["move_speed"] * dt)
        tcp_descend = ts.tcp - down * jnp.where(descending, p["descend_speed"] * dt, 0.0)
        seen_z = self.follower_seen(ts)[2]
        dz = jnp.clip(c.settle_gain * (ts.anchor[2] - p["press_depth"] - seen_z),
                      -c.settle_speed * dt, c.settle_speed * dt)
        tcp_settle = ts.tcp + down * dz
        tcp = jnp.where(ph == self.APPROACH, tcp_approach,
                        jnp.where(ph == self.DESCEND, tcp_descend, tcp_settle))

        ts = ts.replace(tcp=tcp)
        reached = (ph == self.APPROACH) & (jnp.linalg.norm(tcp_approach - above) < 1e-4)
        ts = self.enter(ts, reached, self.DESCEND)
        return self.enter(ts, descending & react, self.SETTLE)


# ---------------------------------------------------------------------------------------- the task
class FoamStop(base.ContactTask):
    name = "foam_stop"
    teleop_class = FoamStopTeleop
    reports_force_equilibrium = True  # the paper's Foam Stop figure: Fₓ equilibrium vs demos
    scene = "scene_foam_stop.xml"
    env_state_dim = 3
    mode_key = "height_mode"
    config_class = FoamStopConfig

    @property
    def mode_names(self) -> tuple[str, ...]:
        return tuple(f"{h * 100:.0f}cm" for h in self.config.heights)

    def build_model(self):
        m = super().build_model()
        self._foam_q = base.joint_qpos_adr(m, "foam_z")
        self._foam_dof = base.joint_dof_adr(m, "foam_z")
        jid = m.joint("foam_z").id
        m.jnt_stiffness[jid] = self.config.stiffness
        m.dof_damping[self._foam_dof] = self.config.damping
        return m

    def reset_task(self, rng, data):
        cfg = self.config
        r_pose, r_mode = jax.random.split(rng)
        xy, yaw = base.uniform_planar_pose(r_pose, cfg.center, cfg.half_range, cfg.yaw_range)
        mode = jax.random.randint(r_mode, (), 0, len(cfg.heights))
        height = jnp.asarray(cfg.heights, jnp.float32)[mode]
        fields = self.place_bodies({"foam_base": (jnp.concatenate([xy, height[None]]),
                                                  base.yaw_quat(yaw))})
        info = {"model_fields": fields, self.mode_key: mode.astype(jnp.int32), "height": height, "pose": jnp.append(xy, yaw),
                "rest_ticks": jnp.int32(0), "max_compression": jnp.float32(0.0),
                "force": jnp.float32(0.0), "tcp_speed": jnp.float32(0.0)}
        return data, info

    def env_state(self, data, info):
        return info["pose"]

    def compression(self, data):
        return jnp.maximum(-data.qpos[self._foam_q], 0.0)

    def update_task(self, data, info):
        cfg = self.config
        c = self.compression(data)
        force = cfg.stiffness * c
        speed = self.tcp_speed(data, info)
        lo, hi = cfg.force_band
        resting = (speed < cfg.rest_speed) & (force > lo) & (force < hi)
        return {**info, "force": force, "tcp_speed": speed,
                "rest_ticks": jnp.where(resting, info["rest_ticks"] + 1, 0),
                "max_compression": jnp.maximum(info["max_compression"], c)}

    def task_metrics(self, data, info):
        cfg = self.config
        hold = int(round(cfg.rest_seconds / cfg.ctrl_dt))
        pushed_through = info["max_compression"] > cfg.max_compression
        return {"success": (info["rest_ticks"] >= hold) & ~pushed_through,
                "force": info["force"], "compression": self.compression(data),
                "max_compression": info["max_compression"], "tcp_speed": info["tcp_speed"],
                "in_contact": info["force"] > cfg.force_band[0], "pushed_through": pushed_through}

    def failure_causes(self, final: Mapping[str, np.ndarray],
                       success: np.ndarray) -> dict[str, np.ndarray]:
        """Why each failed episode failed: {cause: (N,) bool}, every failure under exactly one
        cause (the first that holds, in this order), successes under none.

        `final`: the episodes' final metrics (`task_metrics` at the episode's end, as
        EvalOutcomes.final keeps them); `success`: their "success". Each cause is a term of the
        success definition itself, with the task's own limits, so no new threshold:

        1. "simulation NaN": the state went non-finite; the base task fails every success metric
           then (its other metrics are NaN, so no later cause could be read from them).
        2. "pushed through": the compression exceeded `max_compression` at some point (the
           task's `pushed_through`), which fails the episode whatever followed.
        3. "floating / stopped short": final force <= `force_band[0]` (not `in_contact`): above
           the foam, or touching it too lightly to be in the band.
        4. "pressing too hard": final force >= `force_band[1]`.
        5. "not at rest": force in the band, TCP speed >= `rest_speed`.
        Causes 3-5 each break the rest condition (speed < rest_speed with the force strictly
        inside the band) on the last tick, which resets the rest count, so each alone fails.
        6. "at rest too briefly": what remains of the failures, by the definition exactly: at
           rest in the band on the last tick, but for fewer than `rest_seconds`.
        """
        cfg = self.config
        failed = ~np.asarray(success, bool)
        terms = {"simulation NaN": final["nan"],
                 "pushed through": final["pushed_through"],
                 "floating / stopped short": ~final["in_contact"],
                 "pressing too hard": final["force"] >= cfg.force_band[1],
                 "not at rest": final["tcp_speed"] >= cfg.rest_speed}
        causes, left = {}, failed
        for cause, holds in terms.items():
            causes[cause] = left & np.asarray(holds, bool)
            left = left & ~causes[cause]
        causes["at rest too briefly"] = left
        return causes
