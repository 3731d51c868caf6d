"""Plug Insert: push a tilted plug upright in its socket, then press it in past a detent.

The paper's task: a plug rests tilted on a power strip; the gripper lightly pushes it until it
stands vertical, then presses down with enough force to overcome the socket's friction and seat it.
Here the plug hangs under the socket on a vertical slide (insertion depth) and a
hinge (lean about the socket's y axis). The closed finger pads are the only geoms that touch it:
they push its side to right it and press its top to insert it (real contacts, box-box).

The socket, a force law on the plug's joints (`applied_force`, every physics substep):
* a detent bump: the upward force rises to `detent_force` over the first `detent_rise` of travel
  and falls to zero over the next `detent_fall`; plus the slide's Coulomb friction (MJCF);
* jamming: the bump is `jam_gain` times stronger when the lean exceeds `upright_tol` (a tilted
  plug's pins bind), so an uncorrected plug cannot be pressed in;
* once the pins engage, they centre a plug within the tolerance (a torque on the hinge).
The follower only produces `detent_force` if its leader is commanded well below the plug top:
the force comes from the position servos' tracking error (the implicit leader-follower cue).

Randomised per episode: the socket's planar pose (x, y, yaw) and the initial lean, |lean| in
`tilt_range` with a random side (the mode, observable). env_state = (x, y, yaw, lean). The lean
is the lean at reset (`lean_observation="initial"`, the default), the one estimate a camera
makes of a still plug before the gripper reaches it (once the fingers are on it they hide it from
the top camera); `lean_observation="live"` gives the exact live hinge angle every step instead, a
leak no camera gives, kept for comparison only. The scripted operator reads the same env_state, so
with "initial" it judges "upright" from where the follower's pads are (its second rule) and its
retry side from the initial lean.

Success: inserted (depth >= `insert_depth` with |lean| < `upright_tol`). The paper counts a
rollout as one or two press attempts, so the task counts attempts: an attempt starts when the
follower's fingertips come down on the plug's top (inside its footprint, at or below its upright
top) and ends when they rise `attempt_release` above it. Metrics: "success_1attempt" (inserted on
the first attempt), "success" = "success_2attempt" (inserted within <= 2 attempts; the report
shows both per-attempt rates), "attempts", "inserted".

Scripted operator (`PlugInsertTeleop`): pushes the leaning top from its high side until it looks
upright (with probability 0.2 it misjudges a 7-10 deg lean as upright), lifts, comes down on the
top, centred over the socket, and keeps pushing the leader 35-45 mm below it until the plug is
seen to drop in. Pressing a misjudged plug over the socket centre usually rights it before the
pins engage; a plug that still leans past `upright_tol` when they engage jams, and the operator
then lifts, corrects the lean and presses again (a second attempt). Replaying the follower's own
trajectory never reaches the detent force: the plug stays out.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco

from sim.tasks import base
from sim.tasks import teleop as teleop_lib

PLUG_HALF = (0.012, 0.018)  # plug footprint half sizes in the socket frame (x, y) [m]
PLUG_HEIGHT = 0.04  # from the strip face to the plug's top when upright [m]
PAD_HALF = 0.012  # closed finger block half width around the TCP [m]


@dataclasses.dataclass(frozen=True)
class PlugInsertConfig(base.TaskConfig):
    episode_seconds: float = 9.0
    start_tcp: tuple[float, float, float] = (0.32, 0.0, 0.12)
    center: tuple[float, float] = (0.36, 0.0)  # socket, uniform box around it [m]
    half_range: tuple[float, float] = (0.03, 0.05)
    yaw_range: float = 0.3  # rad
    tilt_range: tuple[float, float] = (0.17, 0.44)  # |initial lean| [rad] (10 ... 25 deg)
    detent_force: float = 40.0  # N, peak of the detent bump
    detent_rise: float = 0.003  # m of travel to the peak
    detent_fall: float = 0.003  # m of travel from the peak to free sliding
    jam_gain: float = 4.0  # extra bump multiple when the lean exceeds upright_tol
    upright_tol: float = 0.087  # rad (5 deg)
    align_stiffness: float = 5.0  # N*m/rad centring torque of the pins once they engage
    engage_depth: float = 0.0005  # m of travel at which the pins engage
    insert_depth: float = 0.010  # m (seated is 0.014)
    attempt_release: float = 0.01  # m above the top that ends a press attempt
    lean_observation: str = "initial"  # env_state's lean: "initial" (at reset) or "live" (a leak)

    def __post_init__(self):
        super().__post_init__()
        if self.lean_observation not in ("live", "initial"):
            raise ValueError(f"PlugInsertConfig.lean_observation must be 'live' or 'initial', got "
                             f"{self.lean_observation!r}")
        lo, hi = self.tilt_range
        if not 0 <= lo <= hi < 0.6:
            raise ValueError(f"PlugInsertConfig.tilt_range must satisfy 0 <= lo <= hi < 0.6 rad "
                             f"(the hinge range), got {self.tilt_range}")


# ---------------------------------------------------------------------- scripted teleoperator
TO_SIDE, SIDE_DOWN, PUSH, LIFT, OVER, DESCEND, PRESS, RETREAT, RETRY = range(9)


@dataclasses.dataclass(frozen=True)
class PlugInsertTeleopConfig(teleop_lib.TeleopConfig):
    push_speed: tuple[float, float] = (0.025, 0.04)  # m/s, slowing down as the plug nears upright
    approach_clearance: float = 0.015  # m above the plug's top before coming down on it
    push_height: float = 0.028  # fingertips above the strip while pushing the plug's side [m]
    side_clearance: float = 0.005  # m between the pads and the leaning plug before the push
    # The operator judges "upright" by eye: usually within ~1 deg, but with probability `p_misjudge`
    # stops at a visible 7-10 deg lean (pressing over the socket centre then mostly rights it; if it
    # jams instead, the operator lifts and corrects: a second attempt).
    p_misjudge: float = 0.2
    residual_good: tuple[float, float] = (0.005, 0.02)  # rad
    residual_bad: tuple[float, float] = (0.12, 0.17)  # rad
    press_depth: tuple[float, float] = (0.035, 0.045)  # leader below the plug's top [m]
    press_speed_gain: float = 2.0  # the press goes down this much faster than the approach
    press_patience_s: float = 0.3  # pressing this long at full depth without insertion = jammed
    seated_drop: float = 0.008  # fingertips seen this far below the plug's top = it went in [m]
    ease_back_speed: float = 0.01  # m/s, the hand backs off once the plug looks upright
    ease_back_ticks: int = 10
    retreat: float = 0.05  # m
    steer_gain: float = 0.15  # per tick, leader correction toward putting the follower on target
    settle_tol: float = 0.003  # m, the follower is "there" within this


class PlugInsertTeleop(teleop_lib.ScriptedTeleop):
    """Push the leaning plug's side until it looks upright, lift, come down on its top, keep
    pushing the leader `press_depth` below the contact until the plug is seen to drop in; if it
    does not go in (it jammed), lift and correct the lean again. Sees the socket pose and the lean
    (env_state) and the follower's pose, never the force or the depth."""

    config_class = PlugInsertTeleopConfig

    def draw_params(self, rng):
        r = jax.random.split(rng, 6)
        c = self.config
        miss = jax.random.uniform(r[1]) < c.p_misjudge
        first = jnp.where(miss, teleop_lib.draw(r[2], c.residual_bad),
                          teleop_lib.draw(r[3], c.residual_good))
        return {**super().draw_params(r[0]), "residual_first": first,
                "residual_retry": teleop_lib.draw(r[4], c.residual_good),
                "push_speed": teleop_lib.draw(r[5], c.push_speed),
                "press_depth": teleop_lib.draw(jax.random.fold_in(r[5], 1), c.press_depth),
                "attempt": jnp.int32(0), "side": jnp.float32(1.0)}

    def steer(self, ts, f, target, speed, mask=(1.0, 1.0, 1.0)):
        """Leader TCP moved so that the *follower* approaches `target` (the operator corrects by
        eye for the follower's sag and lag), at most `speed` [m/s], on the axes in `mask`."""
        m = jnp.asarray(mask, jnp.float32)
        gain = self.config.steer_gain
        if "view_delay" in ts.params:
            # one who sees d ticks late corrects slower: 1/(e (d + 1)) per tick is the largest gain
            # of an integrator behind a d-tick delay that does not overshoot (never below
            # steer_gain without a delay: 1/e > 0.15)
            gain = jnp.minimum(gain, 1.0 / (jnp.e * (1.0 + ts.params["view_delay"])))
        goal = ts.tcp + m * gain * (target - f)
        return teleop_lib.move_toward(ts.tcp, goal, speed * self.dt)

    def plan(self, obs, ts):
        c, p = self.config, ts.params
        dt = self.dt
        x, y, yaw, tilt = (obs["env_state"][i] for i in range(4))
        center = jnp.stack([x, y])
        u = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])  # the socket's x axis: the lean direction
        face = jnp.float32(self.task.mj_model.body("socket").pos[2])
        above = face + PLUG_HEIGHT + c.approach_clearance
        sgn = jnp.where(tilt >= 0, 1.0, -1.0)  # the side the top leans to, now
        side = p["side"]  # the side the current push started from (fixed during the push)
        f = ts.follower_hist[-1]
        f_local = jnp.dot(f[:2] - center, u)
        f_lateral = jnp.linalg.norm(f[:2] - center - u * f_local)
        ph, age = ts.phase, ts.tick - ts.phase_tick
        residual = jnp.where(p["attempt"] == 0, p["residual_first"], p["residual_retry"])
        there = lambda target: jnp.linalg.norm(f - target) < c.settle_tol  # noqa: E731

        # TO_SIDE / SIDE_DOWN: beside the leaning top, then down to the pushing height
        lean_x = PLUG_HEIGHT * jnp.sin(jnp.abs(tilt)) + PLUG_HALF[0] * jnp.cos(tilt)
        side_xy = center + u * sgn * (lean_x + PAD_HALF + c.side_clearance)
        goal_side = jnp.concatenate([side_xy, above[None]])
        tcp_side = self.steer(ts, f, goal_side, p["move_speed"])
        goal_down = jnp.concatenate([side_xy, (face + c.push_height)[None]])
        tcp_down = self.steer(ts, f, goal_down, p["move_speed"])
        # PUSH: toward upright, slowing down as the lean shrinks, until it looks upright or the
        # follower's pads are where an upright plug's side is
        upright = PLUG_HALF[0] + PAD_HALF - 0.0005
        speed = p["push_speed"] * jnp.clip(jnp.abs(tilt) / 0.15, 0.3, 1.0)
        looks_upright = (side * tilt <= residual) | (side * f_local <= upright)
        # once decided, the hand eases back while the reaction time runs (the follower, lagging
        # under the push, would otherwise catch up and push past upright)
        holding = ts.notice_tick >= 0
        back = jnp.where(ts.tick - ts.notice_tick <= c.ease_back_ticks, c.ease_back_speed, 0.0)
        step_xy = jnp.where(holding, side * back * dt, -side * speed * dt) * u
        tcp_push = ts.tcp.at[:2].add(step_xy)
        # LIFT / OVER: up, then above the plug's top
        # LIFT: up and away from the plug's side (not dragging it further over)
        goal_lift = jnp.concatenate([center + u * side * (upright + c.side_clearance + 0.005),
                                     above[None]])
        tcp_lift = self.steer(ts, f, goal_lift, p["move_speed"])
        tcp_retry = self.steer(ts, f, f.at[2].set(above), p["move_speed"], (0.0, 0.0, 1.0))
        goal_over = jnp.concatenate([center, above[None]])
        tcp_over = self.steer(ts, f, goal_over, p["move_speed"])
        # DESCEND: onto the top, still centring by eye, until the fingertips are seen to stop
        tcp_desc = self.steer(ts, f, goal_over, p["move_speed"], (1.0, 1.0, 0.0))
        tcp_desc = tcp_desc.at[2].add(-p["descend_speed"] * dt)
        ts_w, react = self.watch_descent(ts, p["descend_speed"])
        # PRESS: keep pushing the leader below the top
        top = face + PLUG_HEIGHT  # where the upright plug's top is seen
        press_z = jnp.minimum(ts.anchor[2], top) - p["press_depth"]
        press_speed = c.press_speed_gain * p["descend_speed"]
        tcp_press = ts.tcp.at[2].set(jnp.maximum(press_z, ts.tcp[2] - press_speed * dt))
        went_in = (f[2] < top - c.seated_drop) & (f_lateral < PLUG_HALF[1]) & (
            jnp.abs(f_local) < PLUG_HALF[0])
        # RETREAT: straight up and stay
        tcp_up = self.steer(ts, f, f.at[2].set(above + c.retreat), p["move_speed"], (0.0, 0.0, 1.0))

        tcp = jnp.select(
            [ph == TO_SIDE, ph == SIDE_DOWN, ph == PUSH, ph == LIFT, ph == OVER, ph == DESCEND,
             ph == PRESS, ph == RETRY],
            [tcp_side, tcp_down, tcp_push, tcp_lift, tcp_over, tcp_desc, tcp_press, tcp_retry],
            tcp_up)
        # the push's "looks upright", the descent's stall and the press's "went in" each start the
        # operator's reaction timer
        notice_push = jnp.where((ph == PUSH) & (ts.notice_tick < 0) & looks_upright, ts.tick,
                                ts.notice_tick)
        notice_press = jnp.where((ph == PRESS) & (ts.notice_tick < 0) & went_in, ts.tick,
                                 ts.notice_tick)
        notice = jnp.select([ph == DESCEND, ph == PUSH, ph == PRESS],
                            [ts_w.notice_tick, notice_push, notice_press], ts.notice_tick)
        armed = jnp.where(ph == DESCEND, ts_w.armed, ts.armed)
        reacted = (notice >= 0) & (ts.tick - notice >= p["reaction_ticks"])
        ts = ts.replace(tcp=tcp, armed=armed, notice_tick=notice,
                        anchor=jnp.where((ph == DESCEND) & react, f, ts.anchor))
        full_depth = age * dt > p["press_depth"] / press_speed + c.press_patience_s
        high = f[2] >= above - c.settle_tol
        transitions = [
            ((ph == TO_SIDE) & there(goal_side), SIDE_DOWN),
            ((ph == SIDE_DOWN) & there(goal_down), PUSH),
            ((ph == PUSH) & reacted, LIFT),
            ((ph == LIFT) & high, OVER),
            ((ph == OVER) & there(goal_over), DESCEND),
            ((ph == DESCEND) & react, PRESS),
            ((ph == PRESS) & reacted, RETREAT),
            ((ph == PRESS) & (notice < 0) & full_depth, RETRY),
            ((ph == RETRY) & high, TO_SIDE),
        ]
        for cond, target in transitions:
            ts = self.enter(ts, cond, target)
        changed = ts.phase != ph
        ts = self.reset_watch(ts, changed)
        retry = changed & (ph == RETRY)
        start_push = changed & (ph == TO_SIDE)
        return ts.replace(params={**p, "attempt": p["attempt"] + retry.astype(jnp.int32),
                                  "side": jnp.where(start_push, sgn, side)})


# ---------------------------------------------------------------------------------------- the task
class PlugInsert(base.ContactTask):
    name = "plug_insert"
    teleop_class = PlugInsertTeleop
    scene = "scene_plug_insert.xml"
    env_state_dim = 4  # socket x, y, yaw, plug lean
    mode_key = "tilt_side"
    mode_names = ("lean_back", "lean_forward")  # lean toward / away from the robot (socket -x / +x)
    config_class = PlugInsertConfig

    def build_model(self) -> mujoco.MjModel:
        m = super().build_model()
        self._z_q = base.joint_qpos_adr(m, "plug_z")
        self._z_dof = base.joint_dof_adr(m, "plug_z")
        self._t_q = base.joint_qpos_adr(m, "plug_tilt")
        self._t_dof = base.joint_dof_adr(m, "plug_tilt")
        self._nv = int(m.nv)
        return m

    def start_command(self, rng):
        return super().start_command(rng)  # gripper closed: the pads form a pusher

    def reset_task(self, rng, data):
        cfg = self.config
        r_pose, r_side, r_tilt = jax.random.split(rng, 3)
        xy, yaw = base.uniform_planar_pose(r_pose, cfg.center, cfg.half_range, cfg.yaw_range)
        side = jax.random.randint(r_side, (), 0, 2)
        mag = jax.random.uniform(r_tilt, (), minval=cfg.tilt_range[0], maxval=cfg.tilt_range[1])
        tilt = jnp.where(side == 1, mag, -mag)
        face = jnp.float32(self.mj_model.body("socket").pos[2])
        fields = self.place_bodies({"socket": (jnp.concatenate([xy, face[None]]), base.yaw_quat(yaw))})
        data = data.replace(qpos=data.qpos.at[self._t_q].set(tilt))
        info = {"model_fields": fields, self.mode_key: side.astype(jnp.int32), "pose": jnp.append(xy, yaw).astype(jnp.float32),
                "face_z": face, "tilt0": tilt, "pressing": jnp.bool_(False),
                "attempts": jnp.int32(0), "inserted_attempt": jnp.int32(0),
                "max_depth": jnp.float32(0.0)}
        return data, info

    def env_state(self, data, info):
        lean = info["tilt0"] if self.config.lean_observation == "initial" else data.qpos[self._t_q]
        return jnp.append(info["pose"], lean)

    # ------------------------------------------------------------------ socket mechanics
    def depth(self, data) -> jax.Array:
        return jnp.maximum(-data.qpos[self._z_q], 0.0)

    def tilt(self, data) -> jax.Array:
        return data.qpos[self._t_q]

    def detent(self, depth, tilt) -> jax.Array:
        """Upward resisting force of the socket [N] at insertion depth `depth` [m]."""
        cfg = self.config
        rise = cfg.detent_force * depth / cfg.detent_rise
        fall = cfg.detent_force * jnp.clip(1.0 - (depth - cfg.detent_rise) / cfg.detent_fall, 0.0, 1.0)
        bump = jnp.where(depth < cfg.detent_rise, rise, fall)
        excess = jnp.clip((jnp.abs(tilt) - cfg.upright_tol) / cfg.upright_tol, 0.0, 1.0)
        return jnp.where(depth > 0, bump * (1.0 + cfg.jam_gain * excess), 0.0)

    def applied_force(self, data, info):
        cfg = self.config
        d, t = self.depth(data), self.tilt(data)
        # engaged pins centre a near-upright plug; a plug leaning past the tolerance binds instead
        engaged = jnp.clip(d / cfg.engage_depth, 0.0, 1.0) * (jnp.abs(t) < cfg.upright_tol)
        align = -cfg.align_stiffness * t * engaged
        return (jnp.zeros((self._nv,), jnp.float32)
                .at[self._z_dof].set(self.detent(d, t))
                .at[self._t_dof].set(align))

    def tcp_in_socket_frame(self, data, info) -> jax.Array:
        p = self.tcp_pos(data)
        x, y, yaw = info["pose"][0], info["pose"][1], info["pose"][2]
        dx, dy = p[0] - x, p[1] - y
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        return jnp.stack([c * dx + s * dy, -s * dx + c * dy, p[2] - info["face_z"]])

    def inserted(self, data) -> jax.Array:
        cfg = self.config
        return (self.depth(data) >= cfg.insert_depth) & (jnp.abs(self.tilt(data)) < cfg.upright_tol)

    def update_task(self, data, info):
        cfg = self.config
        lx, ly, lz = self.tcp_in_socket_frame(data, info)
        over_top = (jnp.abs(lx) < PLUG_HALF[0] + PAD_HALF / 2) & (jnp.abs(ly) < PLUG_HALF[1] + PAD_HALF / 2)
        down = over_top & (lz <= PLUG_HEIGHT + 0.002)
        released = lz > PLUG_HEIGHT + cfg.attempt_release
        starts = down & ~info["pressing"]
        pressing = jnp.where(starts, True, jnp.where(released, False, info["pressing"]))
        attempts = info["attempts"] + starts.astype(jnp.int32)
        ins = self.inserted(data)
        first = ins & (info["inserted_attempt"] == 0)
        # an insertion seen with no attempt counted (cannot happen with a gripper) counts as one
        inserted_attempt = jnp.where(first, jnp.maximum(attempts, 1), info["inserted_attempt"])
        return {**info, "pressing": pressing, "attempts": attempts,
                "inserted_attempt": inserted_attempt,
                "max_depth": jnp.maximum(info["max_depth"], self.depth(data))}

    def task_metrics(self, data, info):
        n = info["inserted_attempt"]
        within_two = (n >= 1) & (n <= 2)
        return {"success": within_two, "success_1attempt": n == 1, "success_2attempt": within_two,
                "inserted": n >= 1,
                "attempts": info["attempts"], "inserted_attempt": n, "depth": self.depth(data),
                "max_depth": info["max_depth"], "tilt": self.tilt(data)}
