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
the top camera). The scripted operator does not read env_state's lean: it watches the plug itself
(obs["plug_lean"], the live lean, which no model obs_key reads and nothing records), `view_delay`
late and with an eye's error (`lean_view_noise`), as a person at the leader sees it.

Success: inserted (depth >= `insert_depth` with |lean| < `upright_tol`). The paper counts a
rollout as one or two press attempts, so the task counts attempts: an attempt starts when the
follower's fingertips come down on the plug's top (inside its footprint, at or below its upright
top) and ends when they rise `attempt_release` above it. Metrics: "success_1attempt" (inserted on
the first attempt), "success" = "success_2attempt" (inserted within <= 2 attempts; the report
shows both per-attempt rates), "attempts", "inserted".

Scripted operator (`PlugInsertTeleop`): pushes the leaning top from its high side until it looks
upright (with probability 0.2 it misjudges a 7-10 deg lean as upright), backs off, lifts, comes
down on the top (4 mm toward the robot of the socket centre, `press_bias`), and keeps pushing the leader down until the plug is seen
to drop in; the leader's own table is the only limit (`press_floor`), so how far below the plug
top the hand goes is whatever the servos need for the detent (about 30 mm with the sysID law).
Pressing a misjudged plug over the socket centre usually rights it before the pins engage; a plug
that still leans past `upright_tol` when they engage jams, and the operator then lifts, corrects
the lean and presses again (a second attempt); so does an operator who sees the plug leaning more
than it would ever accept as upright (`residual_bad`'s top) while pressing. Down the press the hand
keeps the pads where they came down (the same slow correction): pressed, the follower slides
forward on the plug's top, and a person who sees it slide aims the other way. Replaying the follower's own trajectory never reaches the detent force:
the plug stays out. The operator steers the follower as a person does at a passive leader
(`PlugInsertTeleop`): the hand aims where the follower should go plus the leader-follower offset
it has seen (the arm's sag), moves there, then corrects what is left slowly, and accepts a
waypoint once the follower is close enough and no longer moving.

The follower's press. Static balance at the plug's top (x = 0.33-0.39 m, z 3 mm below the top,
servo torque = kp x error capped at the stall torque, MJCF gravity, the TCP Jacobian):
with the leader on its table (80 mm below the top) `sysid_p` can give 130-160 N and `xm_motor`
(ALOHA's P 800: stall 10.6 N*m per XM540, 21.2 on the paired shoulder and elbow) 82-93 N if the
contact held the pads in x and pitch; it holds them only by friction (the plug's hinge and slide
take no x force or pitch moment). None of the joints reaches its stall torque.
What stalled xm_motor's presses was MuJoCo's soft friction, not the servos (plain MuJoCo, the
recorded leaders of record_keys(0, 4)'s episodes 0, 2, 3 replayed, 15 s): at MuJoCo's default
impratio 1 the pads crept 10-15 mm forward (+x) on the top over the 1.2 s press at |F_t| / F_n =
0.22-0.25 (mu = 1: a real pad would stick); at the detent's peak F_n 35-40 N at 2.6-3.1 mm depth,
shoulder 0.24-0.32 and elbow 0.29-0.32 of their stall torque, wrist angle 0.19-0.25 (errors
0.04-0.06, 0.08-0.09, 0.05-0.07 rad; the PWM saturates at 0.22), the leader 40-48 mm below the
top; the pads then bore on the top's edge, the lean grew 1.5 -> 5 deg (upright_tol), the pins
jammed and the plug tipped to 30-37 deg. 50 solver iterations changed nothing; `impratio` 10
(pyramidal or elliptic cone; episodes 0 and 3): the pads slid <= 3.4 mm, the lean stayed <= 3 deg,
F_n reached 44-72 N and both replays inserted.

Issue 14 (>= 90 % for the scripted operator under the realistic settings: the default operator,
camera-like pose noise, lean_observation="initial", 9 s): record_keys(0, 16) 16/16 (lean_back 8/8,
lean_forward 8/8), record_keys(1, 16) 15/16 (lean_back 6/7, lean_forward 9/9), all on the first
attempt. Why lean_back episodes failed: the push overshot. Slowing down only for the lean as seen
(a view delay late, then a reaction time), the pads (30-50 mm/s, the follower running on past the
stopping hand) pushed the plug 5-22 deg past upright in both modes. The press does not treat the
two sides alike: pressed, the follower slides forward (+x) on the top, so it rights a plug leaning
toward the robot (lean_forward's overshoot) and tips one leaning away further over (lean_back's:
17-45 deg as the press starts, a retry with too little time left): 12/16 on record_keys(0, 16)
(lean_back 4/8). Slowing the push for the lean it will see once it has reacted (the seen rate over
0.2 s carried on over view delay + reaction): 14/16 (record_keys(1, 16): 13/16). Starting the
slowdown at 0.3 rad instead of 0.15 (`push_slow_lean`: it then spans the follower's lag): 16/16,
14/16 (0.25 and 0.35: 16/16, 14/16; 0.45: 15/16, 13/16, lean_forward 14/17); with the pads
also coming down 4 mm toward the robot (`press_bias`, the slide seen during the descent; alone: 14/16,
14/16; 8 mm alone: 14/16, 13/16): 16/16, 15/16. The one failure still overshoots (+8 deg) and the
press tips it. One success (record_keys(1, 16)'s key 5) ends 8 deg over: after the plug dropped
in, the follower slid on 5-20 mm (+x) through the reaction time and the lift and knocked the
seated plug (the metric counts the insertion; ending upright too: 16/16, 14/16). A plug that went in under the descent itself (the follower never seen to stop, so
the hand went on down and the follower then slid and tipped the seated plug 18 deg: a success that
ended leaning, once in record_keys(2024, 12)) is now let go as soon as it is seen to drop in. Tried
and dropped: heading the hand for where the pads meet an upright plug's side
(the camera-like socket pose is off by up to 17 mm: pushes crept for 3-4 s, 13/16); re-pushing a
plug seen past upright before descending (the second push takes ~4 s and overshoots again: 11/16);
pressing against the seen lean (the aim moved 0.04 or 0.08 m per rad of it the other way:
14/16 + 13/16, 12/16 + 12/16); pushing higher on the plug (push_height 34 mm: 14/16, 11/16);
stopping the push for the lean it will see once it has reacted (with the 0.3 rad slowdown: 13/16,
14/16). The figures above were measured at impratio 1; at impratio 10 (the default):
record_keys(0, 16) 16/16, record_keys(1, 16) 16/16.
With `xm_motor` (15 s; at 9 s it cannot finish: its presses start at 7.9-11.9 s): impratio 1
record_keys(0, 16) 3/16, record_keys(1, 16) 3/16 (6 of the 20 presses started upright inserted);
impratio 10: 9/16, 9/16. Of these 32, 20 presses started with the plug upright (< 5 deg) and 16
of them inserted (4 still tipped at the detent's peak, 1.4-2.9 mm: the pads had come down 6-7 mm
forward of the top's centre on a plug leaning 2-3 deg, where F_n's lever and the pads' forward
push on the top beat the pins' centring torque, `align_stiffness`); 12 started leaning 5-22 deg
(as many at impratio 1): the push overshot (the follower lags more under xm_motor than
`push_slow_lean` spans) and the retry ran out of time. push_slow_lean 0.45 under xm_motor:
12/16, 14/16 (not the default: under sysid_p it gave 15/16, 13/16).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco

from sim import servo as servo_lib
from sim.tasks import base
from sim.tasks import teleop as teleop_lib

PLUG_HALF = (0.012, 0.018)  # plug footprint half sizes in the socket frame (x, y) [m]
PLUG_HEIGHT = 0.04  # from the strip face to the plug's top when upright [m]
PAD_HALF = 0.012  # closed finger block half width around the TCP [m]


@dataclasses.dataclass(frozen=True)
class PlugInsertConfig(base.TaskConfig):
    episode_seconds: float = 9.0
    # The one task that keeps the sysID P law (`sysid_p`) as its default. Under the X-series motor
    # model at ALOHA's P 800 (`xm_motor`, every other task's default) the presses stalled at the
    # detent because the pads crept off the plug's top (MuJoCo's soft friction; `impratio` below
    # fixes that: 3/16 + 3/16 -> 9/16 + 9/16 in 15 s), and the scripted operator still fails the
    # rest (module docstring): its push, paced for sysid_p's lag, overshoots, and 9 s is too short
    # for the slower arm. Open (issue 14), not a choice made for any variant.
    servo: servo_lib.ServoLaw = servo_lib.ServoConfig()
    start_tcp: tuple[float, float, float] = (0.32, 0.0, 0.12)
    center: tuple[float, float] = (0.36, 0.0)  # socket, uniform box around it [m]
    half_range: tuple[float, float] = (0.03, 0.05)
    yaw_range: float = 0.3  # rad
    tilt_range: tuple[float, float] = (0.17, 0.44)  # |initial lean| [rad] (10 ... 25 deg)
    # N, peak of the detent bump: the withdrawal-force limits of the standards, no insertion-force
    # figure found. IEC 60884-1 clause 22, Table 16: at most 40 N to withdraw the test plug from a
    # <= 10 A two-pole socket-outlet (50 N three-pole); UL 498 section 119 (NEMA 1-15/5-15
    # receptacles): more than 13 N and at most 67 N. 40 N = IEC's upper limit, UL's mid-range: a
    # new, stiff strip (kept from before the sources were found; not tuned to any servo law)
    detent_force: float = 40.0
    detent_rise: float = 0.003  # m of travel to the peak
    detent_fall: float = 0.003  # m of travel from the peak to free sliding
    jam_gain: float = 4.0  # extra bump multiple when the lean exceeds upright_tol
    upright_tol: float = 0.087  # rad (5 deg)
    align_stiffness: float = 5.0  # N*m/rad centring torque of the pins once they engage
    engage_depth: float = 0.0005  # m of travel at which the pins engage
    insert_depth: float = 0.010  # m (seated is 0.014)
    attempt_release: float = 0.01  # m above the top that ends a press attempt
    lean_observation: str = "initial"  # env_state's lean: "initial" (at reset) or "live" (a leak)
    # TaskConfig.impratio, raised here. At MuJoCo's default 1 the friction of a soft contact gives
    # way under a sustained tangential load far below mu * F_n: pressed, the pads crept 10-15 mm
    # forward on the plug's top at |F_t| / F_n = 0.22-0.25 (mu = 1), came down on its edge and
    # tipped it past upright_tol at the detent's peak.
    # "Settings larger than 1 cause friction forces to be 'harder' than normal forces, having the
    # general effect of preventing slip, without increasing the actual friction coefficient"
    # (MuJoCo XML reference, option/impratio). 10 = MuJoCo Menagerie's ALOHA (aloha/aloha.xml:
    # cone="elliptic" impratio="10"; its MJX version mjx_aloha.xml keeps impratio 10 with the
    # pyramidal cone used here), the model the arm's sysID values come from. (The reference
    # advises against high impratio with pyramidal cones; replayed presses behaved alike with
    # either cone: module docstring.) 1 = MuJoCo's default, the contact before this field.
    impratio: float = 10.0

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
# looks over which the operator judges how fast the plug's lean changes (0.2 s: at full push speed
# the lean changes 10-15 deg in it, several eye errors' worth)
LEAN_RATE_TICKS = 10
TO_SIDE, SIDE_DOWN, PUSH, LIFT, OVER, DESCEND, PRESS, RETREAT, RETRY = range(9)


@dataclasses.dataclass(frozen=True)
class PlugInsertTeleopConfig(teleop_lib.TeleopConfig):
    push_speed: tuple[float, float] = (0.025, 0.04)  # m/s, slowing down as the plug nears upright
    # near upright the hand creeps at this fraction of the push speed (2.5-4 mm/s: the pads move
    # under 1 mm, 1.5 deg of lean, in the operator's 0.2 s reaction time)
    push_slow: float = 0.1
    # ... and slows down in proportion to the lean still to right once it is below this (0.3 rad =
    # 17 deg). At full push speed the follower trails the hand by ~8 mm more than at rest (its
    # servo lag, ~0.25 s, in the traces), and at the push height 1 deg of lean is ~0.5 mm of pad
    # travel: a slowdown that starts 0.15 rad (4 mm of travel) from upright leaves the lagging
    # follower to run on 5-20 deg past it; from 0.3 rad (8 mm) it spans the lag.
    push_slow_lean: float = 0.3  # rad
    approach_clearance: float = 0.015  # m above the plug's top before coming down on it
    push_height: float = 0.028  # fingertips above the strip while pushing the plug's side [m]
    # m between the pads and the leaning plug where they come down beside it: about twice the
    # waypoint tolerance near_tol, so that a follower anywhere within it still comes down clear of
    # the plug; the push closes the gap
    side_clearance: float = 0.015
    # The operator judges "upright" by eye: usually within ~1 deg, but with probability `p_misjudge`
    # stops at a visible 7-10 deg lean (pressing over the socket centre then mostly rights it; if it
    # jams instead, the operator lifts and corrects: a second attempt).
    p_misjudge: float = 0.2
    residual_good: tuple[float, float] = (0.005, 0.02)  # rad
    residual_bad: tuple[float, float] = (0.12, 0.17)  # rad
    # The press: the hand keeps pushing the leader down (press_speed_gain x the approach speed)
    # until the plug is seen to drop in. Nothing but the leader's own table stops it: its
    # fingertips cannot go below `press_floor` (the table plane z = 0; the leader stands on the
    # same layout as the follower). How far that is below the follower is whatever the servos need
    # for the detent; the operator does not know the force.
    press_floor: float = 0.0  # m
    press_patience_s: float = 0.3  # the hand on its table this long without insertion = jammed
    seated_drop: float = 0.008  # fingertips seen this far below the plug's top = it went in [m]
    retreat: float = 0.05  # m
    # Down the press the follower slides forward (+x) on the plug's top (2-5 mm while it comes
    # down, more while pressing: the arm's kinematics under the servos' tracking error). A person
    # who sees the arm slide aims the other way: the pads come down and press this far toward the
    # robot (socket -x) of the top's centre, the slide seen during the descent, so that they end
    # over the centre (the top's half width is 12 mm: they still cover it)
    press_bias: float = 0.004  # m
    # The operator watches the plug itself (not env_state: the policy's camera-like view): the live
    # lean, `view_delay` late, with an eye's error per frame of this std [rad]. People set a line to
    # vertical within about +-2.5 deg (the normal range of the subjective visual vertical,
    # M. Dieterich, T. Brandt, "Ocular torsion and tilt of subjective visual vertical are sensitive
    # brainstem signs", Ann. Neurol. 33(3), 1993): ~2 std, so 1.2 deg per look.
    lean_view_noise: float = 0.02  # rad
    # Steering. A person moving the follower through a passive leader puts the hand where the
    # follower should go plus the leader-follower offset they have seen (the arm's sag), lets the
    # arm arrive, then corrects what is left, and accepts a waypoint once the follower is close
    # enough and no longer moving. None of this depends on the servo law:
    # - close enough: a third of the pads' 24 mm width (over the top they then still cover two
    #   thirds of it, at the push height they still meet the plug's 40 mm side);
    near_tol: float = 0.008  # m
    # - no longer moving: it would not leave that tolerance within a second (near_tol per second);
    still_speed: float = 0.008  # m/s
    # - the fine correction moves the aim by the seen error at this rate: a person corrects what
    #   is left over about a second, slower than the arm's lag (0.15-0.3 s) plus their view delay
    #   (0.15-0.25 s), so the correction never chases either (an integrator of gain K behind a
    #   delay T stays well damped while K T < 0.5);
    correction_rate: float = 1.0  # 1/s
    # - ... and only once the hand has arrived and the follower moves slower than a fifth of the
    #   transfer speed (faster, it is still catching up with the hand: correcting then would
    #   integrate its lag and overshoot).
    correct_speed: float = 0.025  # m/s


class PlugInsertTeleop(teleop_lib.ScriptedTeleop):
    """Push the leaning plug's side until it looks upright, back off, lift, come down on its top,
    keep pushing the leader down until the plug is seen to drop in; if it does not go in (it
    jammed), lift and correct the lean again. Sees the socket pose and the lean (env_state; a still
    socket's pose as the mean of the frames seen so far) and the follower's pose, never the force
    or the depth. Steering (the config's comments): the hand aims at a waypoint plus the
    leader-follower offset (`params["offset"]`, first the sag seen at the start), and the offset
    takes up what the follower is seen to miss once the hand has arrived."""

    config_class = PlugInsertTeleopConfig

    def draw_params(self, rng):
        r = jax.random.split(rng, 7)
        c = self.config
        miss = jax.random.uniform(r[1]) < c.p_misjudge
        first = jnp.where(miss, teleop_lib.draw(r[2], c.residual_bad),
                          teleop_lib.draw(r[3], c.residual_good))
        return {**super().draw_params(r[0]), "residual_first": first,
                "residual_retry": teleop_lib.draw(r[4], c.residual_good),
                "push_speed": teleop_lib.draw(r[5], c.push_speed),
                "attempt": jnp.int32(0), "side": jnp.float32(1.0),
                # operator memory: the socket pose seen so far, the leader-follower offset last seen
                # with the arm at rest, the last tick the hand moved
                "scene": jnp.zeros((3,), jnp.float32), "offset": jnp.zeros((3,), jnp.float32),
                "hand_moved": jnp.int32(0),
                # the plug's lean as seen (newest last, for the view delay) and the eye's noise seed
                "lean_hist": jnp.zeros((self.max_delay + 1 + LEAN_RATE_TICKS,), jnp.float32),
                "eye_seed": jax.random.randint(r[6], (), 0, 2**31 - 1)}

    def init(self, rng, obs, start_cmd):
        ts = super().init(rng, obs, start_cmd)
        # the episode starts at rest (static equilibrium): the sag is seen before anything moves
        lean = jnp.broadcast_to(obs["plug_lean"], ts.params["lean_hist"].shape).astype(jnp.float32)
        return ts.replace(params={**ts.params, "offset": ts.tcp - ts.follower_hist[-1],
                                  "lean_hist": lean})

    def seen_lean(self, obs, ts):
        """(lean history, the lean the operator sees now, how fast it is seen changing [rad/s]):
        the plug's live lean `view_delay` late, with the eye's per-look error; the rate over the
        last `LEAN_RATE_TICKS` looks (each with its error)."""
        p = ts.params
        hist = jnp.concatenate([p["lean_hist"][1:], obs["plug_lean"][None].astype(jnp.float32)])
        i = self.max_delay + LEAN_RATE_TICKS - p.get("view_delay", 0)
        eye = jax.random.fold_in(jax.random.PRNGKey(p["eye_seed"]), ts.tick)
        err = self.config.lean_view_noise * jax.random.normal(eye, (2,))
        late, before = hist[i] + err[0], hist[i - LEAN_RATE_TICKS] + err[1]
        return hist, late, (late - before) / (LEAN_RATE_TICKS * self.dt)

    def plan(self, obs, ts):
        c, p = self.config, ts.params
        dt = self.dt
        # a still socket looks still: the operator's estimate is the mean of every frame seen
        scene = p["scene"] + (self.scene_view(obs)[:3] - p["scene"]) / (ts.tick + 1).astype(jnp.float32)
        center = scene[:2]
        u = jnp.stack([jnp.cos(scene[2]), jnp.sin(scene[2])])  # socket x axis: the lean direction
        lean_hist, tilt, tilt_rate = self.seen_lean(obs, ts)  # the operator watches the plug (not env_state)
        face = jnp.float32(self.task.mj_model.body("socket").pos[2])
        top = face + PLUG_HEIGHT  # where the upright plug's top is seen
        above = top + c.approach_clearance
        sgn = jnp.where(tilt >= 0, 1.0, -1.0)  # the side the top leans to, now
        side = p["side"]  # the side the current push started from (fixed during the push)
        f = ts.follower_hist[-1]
        v = self.follower_velocity(ts)
        f_local = jnp.dot(f[:2] - center, u)
        f_lateral = jnp.linalg.norm(f[:2] - center - u * f_local)
        ph = ts.phase
        residual = jnp.where(p["attempt"] == 0, p["residual_first"], p["residual_retry"])
        still = jnp.linalg.norm(v) < c.still_speed
        near = lambda g, axes: jnp.linalg.norm(axes * (f - g)) < c.near_tol  # noqa: E731
        xy, z, xyz = (jnp.array([1.0, 1.0, 0.0]), jnp.array([0.0, 0.0, 1.0]), jnp.ones(3))
        high = f[2] >= above - c.near_tol

        # waypoints. TO_SIDE: above, beside the leaning top's high side (well clear of it);
        # SIDE_DOWN: down to the pushing height there
        lean_x = PLUG_HEIGHT * jnp.sin(jnp.abs(tilt)) + PLUG_HALF[0] * jnp.cos(tilt)
        side_xy = center + u * sgn * (lean_x + PAD_HALF + c.side_clearance)
        goal_side = jnp.concatenate([side_xy, above[None]])
        goal_down = jnp.concatenate([side_xy, (face + c.push_height)[None]])
        # LIFT: first off the plug's side (side_clearance clear of an upright plug), then up clear
        # of its top: rising swings the follower sideways (its sag turns with the pose), so it
        # rises only once it is seen clear
        upright = PLUG_HALF[0] + PAD_HALF - 0.0005  # pad centre beside an upright plug's side
        clear = side * f_local >= upright + c.side_clearance - c.near_tol
        goal_lift = jnp.concatenate([center + u * side * (upright + c.side_clearance), above[None]])
        # OVER / DESCEND: above the top, press_bias toward the robot of its centre, then down onto it
        goal_over = jnp.concatenate([center - u * c.press_bias, above[None]])
        goal_up = f.at[2].set(above)  # RETRY: straight up clear of the top
        goal_away = f.at[2].set(above + c.retreat)  # RETREAT: straight up and stay
        goal, axes = self._select(ph, [
            (TO_SIDE, goal_side, xyz), (SIDE_DOWN, goal_down, xyz), (PUSH, goal_down, z),
            (LIFT, goal_lift, xy + clear * z), (OVER, goal_over, xyz),
            (DESCEND, goal_over, xy), (PRESS, goal_over, xy), (RETRY, goal_up, z),
            (RETREAT, goal_away, z)])
        # the correction of the seen error (PRESS: the pads kept where they came down, press_bias
        # toward the robot: pressing down, the follower slides forward on the plug's top and would
        # tip it over)
        err = axes * (goal - f)
        arrived = jnp.linalg.norm(axes * (goal + p["offset"] - ts.tcp)) < 1e-3
        fine = arrived & (jnp.linalg.norm(axes * v) < c.correct_speed)
        offset = p["offset"] + jnp.where(fine, c.correction_rate * dt * err, 0.0)
        tcp_steer = teleop_lib.move_toward(ts.tcp, jnp.where(axes > 0, goal + offset, ts.tcp),
                                           p["move_speed"] * dt)

        # PUSH: toward upright, slowing down as the lean shrinks, until the plug looks upright (its
        # lean as seen). The pads are seen `view_delay` late: a person judges where they are now by
        # carrying the motion seen on over that delay (their own lag, not the arm's)
        ahead = v[:2] * (p.get("view_delay", 0) * dt)
        # ... and slows down for the lean the same way: for a plug seen righting itself, where it
        # will be once the hand has reacted (its seen rate carried on over the view delay and the
        # reaction time). Slowing down for the lean as seen, the push (1-1.5 rad/s of lean at full
        # speed) stops 15-25 deg past upright.
        horizon = (p.get("view_delay", 0) + p["reaction_ticks"]) * dt
        coming = side * tilt + jnp.minimum(side * tilt_rate, 0.0) * horizon  # lean left to right
        speed = p["push_speed"] * jnp.clip(coming / c.push_slow_lean, c.push_slow, 1.0)
        looks_upright = side * tilt <= residual
        # once decided, the hand stops where it holds the pads where they looked upright (anchor,
        # plus the offset) while the reaction time runs: the follower, lagging under the push,
        # would otherwise catch up with the hand and push past upright
        holding = ts.notice_tick >= 0
        hand_s = jnp.dot(ts.tcp[:2] - center, u)
        hold_s = jnp.dot(ts.anchor[:2] + offset[:2] - center, u)
        back = p["move_speed"] * dt
        step_s = jnp.where(holding, jnp.clip(hold_s - hand_s, -back, back), -side * speed * dt)
        tcp_push = jnp.concatenate([ts.tcp[:2] + step_s * u, tcp_steer[2:]])
        # DESCEND: straight down onto the top (xy still corrected) until the pads are seen to stay
        # put while the hand goes on down (they had been seen moving down first: not a stuck start)
        tcp_desc = tcp_steer.at[2].set(ts.tcp[2] - p["descend_speed"] * dt)
        armed = ts.armed | (-v[2] > c.still_speed)
        stopped = armed & still & (ts.tcp[2] - offset[2] < f[2] - c.near_tol)
        # PRESS: keep pushing the leader down until the plug goes in (or the hand is on its table)
        press_speed = c.press_speed_gain * p["descend_speed"]
        tcp_press = tcp_steer.at[2].set(jnp.maximum(c.press_floor, ts.tcp[2] - press_speed * dt))
        # ... unless the plug is seen tipping over under the pads: lift and correct it (a retry)
        tipping = jnp.abs(tilt) > c.residual_bad[1]
        went_in = (f[2] < top - c.seated_drop) & (f_lateral < PLUG_HALF[1]) & (
            jnp.abs(f_local) < PLUG_HALF[0])
        tcp = jnp.select([ph == PUSH, ph == DESCEND, ph == PRESS], [tcp_push, tcp_desc, tcp_press],
                         tcp_steer)

        # the push's "looks upright", the descent's stop and the press's "went in" each start the
        # operator's reaction timer
        first = ts.notice_tick < 0
        seen = jnp.select([ph == PUSH, ph == DESCEND, ph == PRESS],
                          [looks_upright, stopped, went_in], False)
        notice = jnp.where(first & seen, ts.tick, ts.notice_tick)
        reacted = (notice >= 0) & (ts.tick - notice >= p["reaction_ticks"])
        # (down the press: the xy corrections do not count, the hand is on its table)
        hand_moved = jnp.where(jnp.abs(tcp[2] - ts.tcp[2]) > 1e-5, ts.tick, p["hand_moved"])
        ts = ts.replace(tcp=tcp, armed=jnp.where(ph == DESCEND, armed, ts.armed),
                        notice_tick=notice,
                        anchor=jnp.where(first & seen, f.at[:2].add(jnp.where(ph == PUSH, ahead, 0.0)),
                                         ts.anchor))
        on_table = (tcp[2] <= c.press_floor + 1e-6) & (
            (ts.tick - p["hand_moved"]) * dt >= c.press_patience_s)
        there = lambda g: near(g, xyz) & still  # noqa: E731
        transitions = [
            ((ph == TO_SIDE) & near(goal_side, xy) & high & still, SIDE_DOWN),
            ((ph == SIDE_DOWN) & there(goal_down), PUSH),
            ((ph == PUSH) & reacted, LIFT),
            ((ph == LIFT) & clear & high, OVER),
            ((ph == OVER) & near(goal_over, xy) & high & still, DESCEND),
            ((ph == DESCEND) & reacted, PRESS),
            # the plug seen to drop in under the descent already: the press sees it and lets go
            ((ph == DESCEND) & went_in, PRESS),
            ((ph == PRESS) & reacted, RETREAT),
            ((ph == PRESS) & (notice < 0) & (on_table | tipping), RETRY),
            ((ph == RETRY) & high, TO_SIDE),
        ]
        for cond, target in transitions:
            ts = self.enter(ts, cond, target)
        changed = ts.phase != ph
        ts = self.reset_watch(ts, changed)
        retry = changed & (ph == RETRY)
        start_push = changed & (ph == TO_SIDE)
        return ts.replace(params={**p, "attempt": p["attempt"] + retry.astype(jnp.int32),
                                  "side": jnp.where(start_push, sgn, side), "scene": scene,
                                  "offset": offset, "hand_moved": hand_moved,
                                  "lean_hist": lean_hist})

    @staticmethod
    def _select(phase, table):
        """(goal, axes) of the current phase from [(phase, goal, axes), ...]; none elsewhere."""
        goal = jnp.select([phase == ph for ph, _, _ in table], [g for _, g, _ in table], jnp.zeros(3))
        axes = jnp.select([phase == ph for ph, _, _ in table], [a for _, _, a in table], jnp.zeros(3))
        return goal, axes


# ---------------------------------------------------------------------------------------- the task
class PlugInsert(base.ContactTask):
    name = "plug_insert"
    teleop_class = PlugInsertTeleop
    scene = "scene_plug_insert.xml"
    env_state_dim = 4  # socket x, y, yaw, plug lean
    mode_key = "tilt_side"
    mode_names = ("lean_back", "lean_forward")  # lean toward / away from the robot (socket -x / +x)
    config_class = PlugInsertConfig
    # observation keys beyond the architecture's four, for the scripted operator only (no model
    # obs_key reads them, nothing records them): name -> shape
    operator_obs = {"plug_lean": ()}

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

    def _observe(self, data, info, rng):
        # the plug's live lean, for the scripted operator only (a person looking at the plug): no
        # model obs_key reads it and nothing records it; env_state stays camera-like
        return {**super()._observe(data, info, rng), "plug_lean": self.tilt(data).astype(jnp.float32)}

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
