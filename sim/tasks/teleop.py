"""Scripted teleoperator: the leader-arm trajectory a human would produce, as a pure JAX policy.

`teleop = task.make_teleop()`; `ts = teleop.init(rng, state.obs, state.info["start_cmd"])`;
`cmd, ts = teleop.step(obs, ts)` (jit/vmap/scan-able). The operator moves a Cartesian TCP target
(waypoints at speeds and reaction delays drawn per episode); the leader joints are its tool-down IK.
It sees only what a person watching the follower sees: the follower's pose (forward kinematics of
the observed qpos, velocity over a short window) and the object's planar pose (`scene_view(obs)`:
env_state, or obs["operator_env_state"] where the task hides the pose from the policy). It never
reads effort and never writes the follower: the follower tracks the leader through its servos, so
any lag under contact, and the effort cue, come from the physics.

Task scripts live next to their task (e.g. `sim/tasks/foam_stop.py`), subclass `ScriptedTeleop`,
implement `plan(obs, ts) -> ts` (update `ts.tcp`, `ts.gripper`, `ts.phase`, ...) and are named by
their task's `teleop_class`. Helpers: `follower_tcp`, `follower_velocity`, `follower_seen`,
`follower_at_rest`, `scene_view`, `watch_descent`, `start_watch` + `watch_own_descent` (a stall judged by the
follower's own descent, not by a ratio to the leader's speed: it holds whatever the servo law's
lag and sag), `hover_then_watch` (both, after a hover), `lift_until_seen`, `enter`,
`move_toward`.

Operator variation (on by default, at the documented values of TeleopConfig; `EXACT_OPERATOR`
turns it off for comparison, `task.make_teleop(**EXACT_OPERATOR)`): per-episode scale factors on
every drawn speed (`*_speed`) and depth (`*_depth`) parameter, physiological tremor on the TCP
command, a per-episode wrist orientation offset, and a view delay (the operator acts on what the
follower did `view_delay` ago: the delay of seeing the arm, on top of each script's reaction time
after a noticed event). Their draws come from keys folded out of the episode's operator key, so
switching them off leaves every other draw of the episode as it was.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from sim.tasks.base import ContactTask

WINDOW = 10  # control ticks (200 ms) over which the operator judges the follower's speed


@struct.dataclass
class TeleopState:
    tcp: jax.Array  # (3,) Cartesian target of the leader's TCP
    gripper: jax.Array  # () leader gripper, follower units [rad]
    phase: jax.Array  # () int32, meaning per task
    tick: jax.Array  # () int32, control ticks since init
    phase_tick: jax.Array  # () int32, tick at which the phase began
    follower_hist: jax.Array  # (WINDOW, 3) follower TCP positions, oldest first
    armed: jax.Array  # () bool: the follower has been seen moving with the leader
    notice_tick: jax.Array  # () int32, tick at which a stall was first seen, -1 if none
    anchor: jax.Array  # (3,) a remembered position (e.g. where contact was noticed)
    # watch_own_descent: tick and seen follower position where the watched descent began, then
    # where it armed (the follower `arm_drop` lower); watch_tick -1 while no descent is watched
    watch_tick: jax.Array  # () int32
    watch_pos: jax.Array  # (3,)
    params: dict[str, jax.Array]  # per-episode draws (speeds, delays, depths)


@dataclasses.dataclass(frozen=True)
class TeleopConfig:
    """Ranges of the per-episode draws (uniform) common to the task scripts."""

    move_speed: tuple[float, float] = (0.10, 0.14)  # m/s, free-space transfer
    descend_speed: tuple[float, float] = (0.02, 0.035)  # m/s, approaching contact
    reaction_s: tuple[float, float] = (0.06, 0.2)  # s after the stall is visible
    # once in contact the hand pushes on this much faster than it approached: the approach is slow
    # because the operator watches for the contact, the push is one deliberate motion
    press_speed_gain: float = 2.0
    stall_ratio: float = 0.35  # follower speed / leader speed below which it "stalls"
    arm_ratio: float = 0.85  # ... above which it is "moving with the leader"
    approach_clearance: float = 0.035  # m above the highest possible object top
    # --- the follower's own descent (start_watch / watch_own_descent, follower_at_rest)
    # m: watched once the follower has gone this far down from where it was at rest (6 encoder
    # steps at the TCP: a movement anyone sees, past the quantisation of the reading); from then on
    # the speed it keeps is its own descent speed, whatever lag and sag the servos give it
    arm_drop: float = 0.003
    # stalled when its speed over the window falls below this fraction of its mean descent speed
    # since it armed: "visibly slowed to half". Chosen between what contact does and what the
    # reading's quantisation does: contact with an object much stiffer than the servo (foam, the
    # locked bottle) slows it to ~1/3 or less (series springs k_z / (k_z + k_object), k_z the
    # servo's vertical stiffness, 500-1300 N/m in the cue report); one encoder step (~0.5 mm) in
    # the 180 ms window is ~3 mm/s, a quarter of the slowest steady descent seen (~10 mm/s)
    slowdown_ratio: float = 0.5
    # m/s: the follower "at rest" to the eye (< 1 mm over the 200 ms window; two encoder steps
    # in the window still read as rest, tremor of 0.3 mm too)
    rest_speed: float = 0.006
    # --- variation (EXACT_OPERATOR below turns all of it off)
    # per-episode factor U(1 - s, 1 + s) on every *_speed / *_depth draw: people move and press
    # differently from one try to the next (the issue asks for it; 0.25 a judgement, not measured)
    speed_spread: float = 0.25
    depth_spread: float = 0.25
    # TCP tremor amplitude [m] per axis at a per-episode frequency in 8-12 Hz, the band of
    # physiological hand tremor (Elble & Koller, "Tremor", 1990); the amplitude (0.3 mm) is a
    # judgement for a hand guiding a leader arm, not a measurement
    tremor: float = 0.0003
    # std [rad] of a per-episode offset of the wrist_angle and wrist_rotate commands (~1 deg: the
    # tool held not exactly vertical)
    wrist_jitter: float = 0.017
    # range [s] of the per-episode view delay: a human's visuomotor delay, 150-250 ms (the issue;
    # simple visual reaction times are of this order)
    view_delay_s: tuple[float, float] = (0.15, 0.25)


# The deterministic operator (no variation), for comparison and for tests of a mechanism that needs
# it: task.make_teleop(**EXACT_OPERATOR)
EXACT_OPERATOR = {"speed_spread": 0.0, "depth_spread": 0.0, "tremor": 0.0, "wrist_jitter": 0.0,
                  "view_delay_s": (0.0, 0.0)}


def move_toward(cur, goal, max_step):
    """Step `cur` straight toward `goal` by at most `max_step` (same units)."""
    d = goal - cur
    n = jnp.linalg.norm(d)
    return cur + d * jnp.minimum(1.0, max_step / jnp.maximum(n, 1e-9))


def draw(rng, lo_hi):
    lo, hi = lo_hi
    return jax.random.uniform(rng, (), minval=lo, maxval=hi)


class ScriptedTeleop:
    config_class = TeleopConfig

    def __init__(self, task: ContactTask, config: TeleopConfig | None = None):
        self.task = task
        self.kin = task.kinematics
        self.dt = task.config.ctrl_dt
        self.config = c = self.config_class() if config is None else config
        lo, hi = c.view_delay_s
        if not 0.0 <= lo <= hi or min(c.speed_spread, c.depth_spread, c.tremor, c.wrist_jitter) < 0:
            raise ValueError(f"{type(c).__name__}: spreads, tremor and wrist_jitter must be >= 0 and "
                             f"view_delay_s (lo, hi) with 0 <= lo <= hi, got {c}")
        if max(c.speed_spread, c.depth_spread) >= 1.0:
            raise ValueError(f"{type(c).__name__}: speed_spread and depth_spread must be < 1 (a factor "
                             f"1 - spread that stays positive), got {c.speed_spread}, {c.depth_spread}")
        # ticks of follower history kept beyond the judging window, for the view delay
        self.max_delay = int(round(hi / self.dt))

    # hooks --------------------------------------------------------------
    def draw_params(self, rng) -> dict[str, jax.Array]:
        c = self.config
        r = jax.random.split(rng, 3)
        return {"move_speed": draw(r[0], c.move_speed),
                "descend_speed": draw(r[1], c.descend_speed),
                "reaction_ticks": jnp.round(draw(r[2], c.reaction_s) / self.dt).astype(jnp.int32)}

    def plan(self, obs, ts: TeleopState) -> TeleopState:
        raise NotImplementedError(f"{type(self).__name__} must implement plan(obs, ts)")

    # framework ----------------------------------------------------------
    @staticmethod
    def scene_view(obs) -> jax.Array:
        """What the operator sees of the scene, env_state's layout: env_state itself, or the view
        a task that hides the object's pose from the policy keeps for the operator
        (TaskConfig.observe_pose=False: obs["operator_env_state"])."""
        return obs.get("operator_env_state", obs["env_state"])

    def follower_tcp(self, obs) -> jax.Array:
        return self.kin.fk(obs["qpos"])[0]

    def follower_velocity(self, ts: TeleopState) -> jax.Array:
        """Follower TCP velocity over the window [m/s] (what an onlooker can judge)."""
        return (ts.follower_hist[-1] - ts.follower_hist[0]) / ((WINDOW - 1) * self.dt)

    def init(self, rng, obs, start_cmd) -> TeleopState:
        tcp0 = self.kin.fk(start_cmd)[0]
        f = self.follower_tcp(obs)
        return TeleopState(tcp=tcp0.astype(jnp.float32), gripper=jnp.float32(start_cmd[6]),
                           phase=jnp.int32(0), tick=jnp.int32(0), phase_tick=jnp.int32(0),
                           follower_hist=jnp.broadcast_to(
                               f, (WINDOW + self.max_delay, 3)).astype(jnp.float32),
                           armed=jnp.bool_(False), notice_tick=jnp.int32(-1),
                           anchor=f.astype(jnp.float32),
                           watch_tick=jnp.int32(-1), watch_pos=f.astype(jnp.float32),
                           params=self.vary(jax.random.fold_in(rng, 0x7EA),
                                            self.draw_params(rng)))

    def vary(self, rng, params: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """The variation options' per-episode draws, on top of the script's own `params`
        (returned unchanged where every option is off)."""
        c = self.config
        r = jax.random.split(rng, 6)
        params = dict(params)
        for suffix, spread, key in (("_speed", c.speed_spread, r[0]), ("_depth", c.depth_spread, r[1])):
            if spread > 0:
                factor = jax.random.uniform(key, (), minval=1.0 - spread, maxval=1.0 + spread)
                params.update({k: v * factor for k, v in params.items() if k.endswith(suffix)})
        if c.tremor > 0:
            params["tremor_hz"] = jax.random.uniform(r[2], (), minval=8.0, maxval=12.0)
            params["tremor_phase"] = jax.random.uniform(r[3], (3,), maxval=2 * jnp.pi)
        if c.wrist_jitter > 0:
            params["wrist_offset"] = c.wrist_jitter * jax.random.normal(r[4], (2,))
        if self.max_delay > 0:
            params["view_delay"] = jnp.round(draw(r[5], c.view_delay_s) / self.dt).astype(jnp.int32)
        return params

    def step(self, obs, ts: TeleopState) -> tuple[jax.Array, TeleopState]:
        f = self.follower_tcp(obs)
        hist = jnp.concatenate([ts.follower_hist[1:], f[None].astype(jnp.float32)])
        if self.max_delay > 0:  # the script judges the window that ends `view_delay` ticks ago
            start = self.max_delay - ts.params["view_delay"]
            seen = jax.lax.dynamic_slice(hist, (start, 0), (WINDOW, 3))
            ts = self.plan(obs, ts.replace(follower_hist=seen)).replace(follower_hist=hist)
        else:
            ts = self.plan(obs, ts.replace(follower_hist=hist))
        ts = ts.replace(tick=ts.tick + 1)
        return self.command(ts), ts

    def command(self, ts: TeleopState) -> jax.Array:
        c, p = self.config, ts.params
        tcp = ts.tcp
        if c.tremor > 0:
            t = ts.tick.astype(jnp.float32) * self.dt
            tcp = tcp + c.tremor * jnp.sin(2 * jnp.pi * p["tremor_hz"] * t + p["tremor_phase"])
        q6 = self.kin.ik_tool_down(tcp)
        if c.wrist_jitter > 0:
            q6 = q6.at[4:6].add(p["wrist_offset"])
        return jnp.concatenate([q6, ts.gripper[None]]).astype(jnp.float32)

    def enter(self, ts: TeleopState, cond, phase: int) -> TeleopState:
        """Switch to `phase` where `cond` holds (jnp.where, no Python branching)."""
        return ts.replace(phase=jnp.where(cond, phase, ts.phase),
                          phase_tick=jnp.where(cond, ts.tick, ts.phase_tick))

    def watch_descent(self, ts: TeleopState, leader_speed) -> tuple[TeleopState, jax.Array]:
        """Track whether the follower keeps up with a descending leader. Returns the state (arming,
        first stall tick) and whether the operator reacts now (stall seen + reaction time passed)."""
        c = self.config
        down = -self.follower_velocity(ts)[2]
        armed = ts.armed | (down > c.arm_ratio * leader_speed)
        stall = armed & (down < c.stall_ratio * leader_speed)
        notice = jnp.where((ts.notice_tick < 0) & stall, ts.tick, ts.notice_tick)
        react = (notice >= 0) & (ts.tick - notice >= ts.params["reaction_ticks"])
        return ts.replace(armed=armed, notice_tick=notice), react

    def reset_watch(self, ts: TeleopState, cond) -> TeleopState:
        return ts.replace(armed=jnp.where(cond, False, ts.armed),
                          notice_tick=jnp.where(cond, -1, ts.notice_tick))

    def follower_seen(self, ts: TeleopState) -> jax.Array:
        """Where the follower's TCP is seen now: a glance, the last three samples of the view, not
        one encoder sample."""
        return ts.follower_hist[-3:].mean(0)

    def follower_at_rest(self, ts: TeleopState) -> jax.Array:
        """The follower is seen at rest (speed over the window below `rest_speed`)."""
        return jnp.linalg.norm(self.follower_velocity(ts)) < self.config.rest_speed

    def lift_until_seen(self, ts: TeleopState, z_min, speed) -> jax.Array:
        """The leader's TCP target raised by `speed` * dt where the follower is seen below height
        `z_min` (a glance), else where it is: pull up until the follower is seen high enough."""
        low = self.follower_seen(ts)[2] < z_min
        return ts.tcp.at[2].add(jnp.where(low, speed * self.dt, 0.0))

    def start_watch(self, ts: TeleopState, cond) -> TeleopState:
        """Where `cond` holds: a descent begins now; `watch_own_descent` judges it from the
        follower's position now (`follower_seen`)."""
        return self.reset_watch(ts, cond).replace(
            watch_tick=jnp.where(cond, ts.tick, ts.watch_tick),
            watch_pos=jnp.where(cond, self.follower_seen(ts), ts.watch_pos))

    def watch_own_descent(self, ts: TeleopState) -> tuple[TeleopState, jax.Array]:
        """Stall detector of a descent begun by `start_watch`, judged by the follower alone, as a
        person watching it would: armed once it has gone `arm_drop` down from where it started;
        from `WINDOW` ticks after that, stalled when its speed over the window falls below
        `slowdown_ratio` of its mean descent speed since it armed; `ts.anchor` is set to where it
        was seen then. Returns the state and whether the operator reacts now (stall seen +
        reaction time passed), as `watch_descent`."""
        c = self.config
        seen = self.follower_seen(ts)
        arm_now = (ts.watch_tick >= 0) & ~ts.armed & (ts.watch_pos[2] - seen[2] >= c.arm_drop)
        watch_tick = jnp.where(arm_now, ts.tick, ts.watch_tick)
        watch_pos = jnp.where(arm_now, seen, ts.watch_pos)
        armed = ts.armed | arm_now
        since = ts.tick - watch_tick
        mean_down = (watch_pos[2] - seen[2]) / (jnp.maximum(since, 1) * self.dt)
        down = -self.follower_velocity(ts)[2]
        stall = armed & (since >= WINDOW) & (down < c.slowdown_ratio * mean_down)
        first = (ts.notice_tick < 0) & stall
        notice = jnp.where(first, ts.tick, ts.notice_tick)
        # the reaction time runs from the event: seen `view_delay` late, that much of it has
        # passed when the stall is seen (event to response: max(reaction, view delay), the 150-250
        # ms of a human's visual reaction at TeleopConfig's defaults, not their sum)
        wait = ts.params["reaction_ticks"] - ts.params.get("view_delay", 0)
        react = (notice >= 0) & (ts.tick - notice >= wait)
        return ts.replace(armed=armed, notice_tick=notice, watch_tick=watch_tick,
                          watch_pos=watch_pos, anchor=jnp.where(first, seen, ts.anchor)), react

    def hover_then_watch(self, ts: TeleopState, phase: int, pause_ticks):
        """A descent watched by `watch_own_descent` that begins once the script has been in `phase`
        for `pause_ticks` and the follower is seen at rest (the soft servos let it sink on after
        the leader stopped: a slowdown judged while it still sinks would be none). Returns the
        state, whether the descent is on (the leader may move down), and whether the operator
        reacts to a stall now."""
        begin = ((ts.phase == phase) & (ts.watch_tick < 0)
                 & (ts.tick - ts.phase_tick >= pause_ticks) & self.follower_at_rest(ts))
        ts = self.start_watch(ts, begin)
        on = (ts.phase == phase) & (ts.watch_tick >= 0)
        watched, react = self.watch_own_descent(ts)
        return jax.tree.map(lambda a, b: jnp.where(on, a, b), watched, ts), on, react
