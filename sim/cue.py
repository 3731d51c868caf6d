"""The cue report: what the leader-follower lag and the effort reading carry, per task, no training.

    python -m sim.cue --task foam_stop board_wipe [--episodes 8] [--servo xm_motor sysid_p]
                      [--sweep position_p_gain=400,800,1600] [--out DIR] [--seed 0]
                      [--exact-operator] [--exact-perception]

For each task and servo preset (sim.servo.PRESETS) the scripted operator (sim.tasks.teleop) records
demonstrations through the task API; the same worlds are then replayed open loop with, as the
command, (a) the demo's leader trajectory, (b) the follower's recorded trajectory, (c) that
trajectory shifted earlier by the mean leader-follower lag (what a policy predicting future
follower states would command). Per hidden mode: success by the task's own metric, with a Wilson
95 % interval, and the contact force (the task's `force` metric) over the steps where the demo
was in contact. Per joint: R² of effort_t on kp·(leader_{t-1} - follower_t), alone and with the
joint velocity added. The servo's static stiffness at the demo's contact pose: diag(d tau / d q)
of the law mapped through the TCP Jacobian, (J K^-1 J^T)^-1, in N/m. A verdict per task: can a
policy that commands follower states succeed, and which signal would it need.

The tasks run as the project's defaults have them: operators with human variation
(sim.tasks.teleop.TeleopConfig) and camera-like env_state (TaskConfig.pose_noise_*, plug_insert's
lean at reset only). For comparison, `--exact-operator` records the demonstrations with the
deterministic operator (sim.tasks.teleop.EXACT_OPERATOR) and `--exact-perception` gives the tasks
perfect perception (sim.tasks.base.EXACT_POSE, plug_insert's live lean: leaks no camera gives).
Where a task reports `wiped` (board_wipe's marker removal, the paper's criterion) its rates stand
beside `success` and a second verdict judges by it.

`--sweep PARAM=v1,v2,...` repeats demonstrations and replays for each value of one field of the
first `--servo` preset (e.g. position_p_gain, friction_scale) or of the task config (a compliance:
stiffness, ...); a scalar given for a per-joint field sets every joint.

Output in `--out`: cue.json (everything, with commit and jax/mujoco versions), cue_<task>.png
(success, contact force, R² per preset) and sweep_<task>_<param>.png, plus the tables on the
terminal. One compiled program per task configuration: `jax.vmap` over episodes of one
`lax.scan` over the episode, the scripted operator and a command table in the same body and a flag
choosing which one drives the arm, so demonstrations and the three replays share one compile.
"""

from __future__ import annotations  # noqa: I001  (sim must be imported before jax runs)

import dataclasses
import datetime
import json
import subprocess
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

import sim  # noqa: F401  (sets XLA_FLAGS before jax initialises)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from actjax.cli import UserError, entry_point
from sim import robot as robot_lib
from sim import seeds
from sim import servo as servo_lib
from sim.report import wilson_interval
from sim.tasks import TASKS, make
from sim.tasks.base import EXACT_POSE
from sim.tasks.teleop import EXACT_OPERATOR

REPLAYS = ("leader", "follower", "follower_shifted")
VARIANTS = ("demo",) + REPLAYS
MAX_LAG = 50  # control ticks (1 s) searched for the mean leader-follower lag
CONTACT_FORCE = 1.0  # N: a step counts as "in contact" where the demo's task force exceeds this
# Boolean task metrics reported as success rates: the task's `success` and, where a task has it,
# the paper's own criterion (board_wipe's `wiped`: complete removal of the marking)
OUTCOMES = ("success", "wiped")
MAX_EPISODES = 64  # MJX on this CPU hangs at large batches (bench/RESULTS.md); keep it small


class CueError(UserError, ValueError):
    """Bad arguments to the cue report; the message names the fix."""


@dataclasses.dataclass
class Episodes:
    """Per-step traces (N, T, ...) of a batch of episodes and their final metrics (N,)."""

    leader: np.ndarray  # command sent at step t (N, T, 7)
    qpos: np.ndarray  # follower as observed before step t
    qvel: np.ndarray
    effort: np.ndarray
    force: np.ndarray  # (N, T) the task's `force` metric after step t (0 where it has none)
    phase: np.ndarray  # (N, T) the scripted operator's phase at step t (its own numbering)
    metrics: dict[str, np.ndarray]  # final metrics (N,)
    modes: np.ndarray  # (N,) hidden mode index

    @property
    def success(self) -> np.ndarray:
        return np.asarray(self.metrics["success"], bool)


class CueProgram:
    """Demonstrations and open-loop replays of one task configuration, in one compiled program."""

    def __init__(self, task, teleop=None):
        self.task = task
        self.teleop = task.make_teleop() if teleop is None else teleop
        self._run = jax.jit(jax.vmap(self._episode, in_axes=(0, 0, 0, None)))

    def _episode(self, key, noise_key, given, use_given):
        task, teleop = self.task, self.teleop
        r_task, r_op = jax.random.split(key)
        state = task.reset(r_task)
        state = state.replace(info={**state.info, "rng": noise_key})  # fresh sensor noise per run
        ts = teleop.init(r_op, state.obs, state.info["start_cmd"])

        def body(carry, given_t):
            s, ts = carry
            cmd, ts = teleop.step(s.obs, ts)
            cmd = jnp.where(use_given, given_t, cmd)
            rec = {"leader": cmd, "qpos": s.obs["qpos"], "qvel": s.obs["qvel"],
                   "effort": s.obs["effort"], "phase": ts.phase}
            s = task.step(s, cmd)
            rec["force"] = s.metrics.get("force", jnp.float32(0.0))
            return (s, ts), rec

        (state, _), rec = jax.lax.scan(body, (state, ts), given)
        return rec, state.metrics, task.mode_of(state.info)

    def run(self, keys, commands=None, run_id: int = 0) -> Episodes:
        """Episodes from reset keys (N,): the operator drives the arm, or `commands` (N, T, 7)
        replayed open loop in the same worlds. `run_id` picks the sensor-noise stream."""
        n, steps = len(keys), self.task.episode_steps
        noise = jax.vmap(lambda k: jax.random.fold_in(k, 0x5E75 + run_id))(keys)
        if commands is None:
            given, use = jnp.zeros((n, steps, 7), jnp.float32), False
        else:
            given, use = jnp.asarray(commands, jnp.float32), True
            if given.shape != (n, steps, 7):
                raise ValueError(f"commands must be ({n}, {steps}, 7), got {given.shape}")
        rec, metrics, modes = jax.device_get(self._run(keys, noise, given, use))
        return Episodes(leader=rec["leader"], qpos=rec["qpos"], qvel=rec["qvel"],
                        effort=rec["effort"], force=rec["force"], phase=rec["phase"],
                        metrics={k: np.asarray(v) for k, v in metrics.items()},
                        modes=np.asarray(modes))


# ----------------------------------------------------------------------------- analysis (numpy)
def lag_per_episode(leader: np.ndarray, follower: np.ndarray, max_lag: int = MAX_LAG) -> np.ndarray:
    """(N,) ticks L minimising the mean squared distance of leader_t and follower_{t+L} (arm
    joints): how far the follower runs behind its command."""
    n, steps, _ = leader.shape
    lags = np.arange(min(max_lag, steps - 2) + 1)
    cost = np.stack([((leader[:, :steps - lag, :6] - follower[:, lag:, :6]) ** 2).mean((1, 2))
                     for lag in lags], 1)
    return lags[np.argmin(cost, 1)]


def shift_earlier(traj: np.ndarray, lag: int) -> np.ndarray:
    """traj_{t+lag} at step t (the last value held at the end)."""
    steps = traj.shape[1]
    return traj[:, np.minimum(np.arange(steps) + lag, steps - 1)]


def _r2(x: np.ndarray, y: np.ndarray) -> float:
    """R² of the least-squares fit y ~ x @ beta + c (x: (M, k))."""
    ss_tot = float(((y - y.mean()) ** 2).sum())
    if ss_tot <= 0:
        return float("nan")
    a = np.column_stack([x, np.ones(len(y))])
    beta, *_ = np.linalg.lstsq(a, y, rcond=None)
    return 1.0 - float(((y - a @ beta) ** 2).sum()) / ss_tot


def effort_r2(eps: Episodes, kp) -> dict[str, list[float]]:
    """Per joint R² of effort_t on kp·(leader_{t-1} - follower_t), and with follower velocity_t as
    a second regressor (what back-EMF adds to a motor's current)."""
    kp = np.asarray(kp, np.float64)
    lag = kp * (eps.leader[:, :-1] - eps.qpos[:, 1:])
    y, v = eps.effort[:, 1:], eps.qvel[:, 1:]
    r_lag, r_both = [], []
    for j in range(7):
        yj = y[..., j].ravel().astype(np.float64)
        xj, vj = lag[..., j].ravel(), v[..., j].ravel().astype(np.float64)
        r_lag.append(_r2(xj[:, None], yj))
        r_both.append(_r2(np.column_stack([xj, vj]), yj))
    return {"lag": r_lag, "lag_and_velocity": r_both}


def _tcp_kinematics(task, qpos7: np.ndarray) -> tuple[mujoco.MjData, np.ndarray]:
    """(MjData at pose qpos7, (3, 6) positional TCP Jacobian over the six arm joints)."""
    m, rb = task.mj_model, task.robot
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(rb.full_qpos(m.qpos0, np.asarray(qpos7, np.float64)))
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, None, rb.tcp_site)
    return d, jacp[:, rb.arm_dof_adr]


def tcp_jacobian(task, qpos7: np.ndarray) -> np.ndarray:
    """(3, 6) positional TCP Jacobian over the six arm joints at pose qpos7 (a joint-space lag
    J @ dq is the TCP displacement it amounts to)."""
    return _tcp_kinematics(task, qpos7)[1]


def tool_stiffness(task, kp, qpos7: np.ndarray) -> dict[str, float]:
    """Static translational stiffness at the TCP [N/m] of joint stiffnesses `kp` at pose qpos7:
    K = (J K_q^-1 J^T)^-1 with J the TCP's positional Jacobian over the 6 arm joints (moments
    free). Returns its vertical value, its value along the tool axis and its smallest eigenvalue."""
    rb = task.robot
    d, jp = _tcp_kinematics(task, qpos7)
    compliance = jp @ np.diag(1.0 / np.asarray(kp, np.float64)[:6]) @ jp.T
    tool_axis = d.site_xmat[rb.tcp_site].reshape(3, 3)[:, 0]
    return {"vertical": float(1.0 / compliance[2, 2]),
            "tool_axis": float(1.0 / (tool_axis @ compliance @ tool_axis)),
            "softest": float(1.0 / np.linalg.eigvalsh(compliance).max())}


def phase_onsets(eps: Episodes) -> dict[str, float | None]:
    """Per operator phase: the mean control tick at which the episodes entered it (None where
    none did), and the fraction that did: where a scripted demonstration went wrong."""
    out = {}
    for ph in range(int(eps.phase.max()) + 1):
        hit = (eps.phase == ph).any(1)
        first = np.argmax(eps.phase == ph, 1)
        out[str(ph)] = {"reached": float(hit.mean()),
                        "tick": float(first[hit].mean()) if hit.any() else None}
    return out


def contact_steps(demo: Episodes) -> np.ndarray:
    """(N, T) bool: the demo presses (task force above CONTACT_FORCE)."""
    return demo.force > CONTACT_FORCE


def _mean_where(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-episode mean of x over mask (NaN where the mask is empty)."""
    count = mask.sum(1)
    total = np.where(mask, x, 0.0).sum(1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _rate(success: np.ndarray) -> dict:
    n, k = int(success.size), int(success.sum())
    if n == 0:
        return {"n": 0, "rate": None, "ci95": None}
    lo, hi = wilson_interval(k, n)
    return {"n": n, "rate": k / n, "ci95": [lo, hi]}


def _nanmean(x) -> float | None:
    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else None


def summarize(task, eps: Episodes, in_contact: np.ndarray) -> dict:
    """Success and force of one run, overall and per hidden mode."""
    force_contact = _mean_where(eps.force, in_contact)
    out = {}
    groups = [("all", np.ones(len(eps.modes), bool))] + [
        (name, eps.modes == i) for i, name in enumerate(task.mode_names)]
    for name, sel in groups:
        if not sel.any():
            continue
        out[name] = {**{k: _rate(np.asarray(eps.metrics[k], bool)[sel])
                        for k in OUTCOMES if k in eps.metrics},
                     "force_in_contact": _nanmean(force_contact[sel]),
                     "force_peak": float(eps.force[sel].max(1).mean()),
                     "metrics": {k: float(np.asarray(v[sel], np.float64).mean())
                                 for k, v in eps.metrics.items() if np.ndim(v) == 1}}
    return out


def verdict(result: dict, outcome: str = "success") -> str:
    """Can a policy commanding follower states succeed by `outcome` (one of OUTCOMES the task
    reports), from the replays, and what it needs."""
    runs = result["runs"]
    rate = {v: runs[v]["all"][outcome]["rate"] for v in VARIANTS}
    force = {v: runs[v]["all"]["force_in_contact"] for v in VARIANTS}
    demo = rate["demo"]
    lag_ms = result["lag_ticks"] * 20
    good = 0.8 * demo if demo else 0.5

    def f(v):
        return "n/a" if force[v] is None else f"{force[v]:.1f} N"

    if demo == 0:
        return (f"undecided: the scripted operator fails with this configuration (demo force "
                f"{f('demo')}; leader replay {rate['leader']:.0%}, follower replay "
                f"{rate['follower']:.0%} at {f('follower')}); the task or its operator has to be "
                "retuned before the replays say anything about a policy")
    if rate["follower"] >= good:
        return (f"yes: commanding the recorded follower trajectory succeeds ({rate['follower']:.0%} "
                f"vs demo {demo:.0%}; force {f('follower')} vs {f('demo')}), so the physics does not "
                "rule out follower targets; the policy still has to tell where the hidden mode puts "
                "the contact, from the follower's stall (qpos) or from effort")
    if rate["follower_shifted"] >= good:
        return (f"yes, if the policy commands the follower {result['lag_ticks']} ticks "
                f"({lag_ms} ms) ahead: the shifted follower trajectory succeeds "
                f"({rate['follower_shifted']:.0%}); the lag is recoverable from kinematics")
    k = result["stiffness_at_contact"]["vertical"]
    depth = None if force["demo"] is None or k is None else force["demo"] / k * 1e3
    need = f"≈ {depth:.1f} mm (demo force / vertical stiffness {k:.0f} N/m)" if depth else "a margin"
    r2 = result["effort_r2"]["lag"]
    return (f"no: follower targets press with {f('follower')} ({rate['follower']:.0%} success), "
            f"shifted by the mean lag with {f('follower_shifted')} "
            f"({rate['follower_shifted']:.0%}), against the demo's {f('demo')} ({demo:.0%}); the "
            f"command must lie beyond the follower by the servo deflection, {need}, which a "
            "follower-state target never does. It needs the lag itself: leader commands, or "
            f"effort (R² with kp·lag {r2[1]:.2f} / {r2[2]:.2f} at shoulder / elbow) turned into an "
            "offset of the targets (effort / kp)")


# ------------------------------------------------------------------------------------ running
def task_options(task_name: str, exact_perception: bool) -> dict:
    """Task-config overrides of perfect perception, for comparison (none by default): the exact
    pose and, where the task has it, the live lean (plug_insert)."""
    if not exact_perception:
        return {}
    fields = {f.name for f in dataclasses.fields(TASKS[task_name].config_class)}
    return {**EXACT_POSE, **({"lean_observation": "live"} if "lean_observation" in fields else {})}


def cue_task(task, keys, *, exact_operator: bool = False, progress=print) -> dict:
    """Demonstrations, the three replays and the analysis of one task configuration
    (`exact_operator`: the scripted operator without variation, EXACT_OPERATOR)."""
    program = CueProgram(task, task.make_teleop(**(EXACT_OPERATOR if exact_operator else {})))
    scfg = task.config.servo
    progress(f"  demonstrations ({len(keys)} episodes; the first call compiles the program) ...")
    demo = program.run(keys, run_id=0)
    lags = lag_per_episode(demo.leader, demo.qpos)
    lag = int(round(float(lags.mean())))
    commands = {"leader": demo.leader, "follower": demo.qpos,
                "follower_shifted": shift_earlier(demo.qpos, lag)}
    runs = {"demo": demo}
    for i, name in enumerate(REPLAYS, start=1):
        progress(f"  replay: {name} ...")
        runs[name] = program.run(keys, commands[name], run_id=i)
    in_contact = contact_steps(demo)
    has_force = bool(in_contact.any())
    # the demo's contact pose: where it pressed hardest (the last step for tasks without a force)
    at = np.argmax(demo.force, 1) if has_force else np.full(len(keys), demo.qpos.shape[1] - 1)
    poses = demo.qpos[np.arange(len(keys)), at]
    stiff = [tool_stiffness(task, scfg.kp, q) for q in poses]
    kin = task.kinematics
    z_gap = (np.asarray(kin.fk(demo.leader)[0])[..., 2] - np.asarray(kin.fk(demo.qpos)[0])[..., 2])
    result = {
        "servo": _servo_summary(task),
        "lag_ticks": lag, "lag_ticks_per_episode": lags.tolist(),
        "runs": {v: summarize(task, e, in_contact) for v, e in runs.items()},
        "effort_r2": effort_r2(demo, scfg.kp),
        "stiffness_at_contact": {k: float(np.mean([s[k] for s in stiff])) for k in stiff[0]},
        "contact_poses": poses.tolist(),
        "leader_below_follower_mm": _nanmean(-_mean_where(z_gap, in_contact) * 1e3)
        if has_force else None,
        "has_force_metric": has_force,
        "operator_phases": phase_onsets(demo),
    }
    result["verdict"] = verdict(result)
    for k in OUTCOMES[1:]:
        if k in demo.metrics:
            result[f"verdict_{k}"] = verdict(result, k)
    result["_traces"] = runs  # for the figures; not written to JSON
    return result


def _servo_summary(task) -> dict:
    """The servo law's per-joint figures, beside the joint damping the MJCF gives the integrator."""
    scfg = task.config.servo
    out = {"preset": servo_lib.preset_name(scfg), "law": type(scfg).__name__,
           "kp": [round(float(k), 2) for k in scfg.kp],
           "joint_damping_mjcf": [round(float(x), 3) for x in
                                  task.mj_model.dof_damping[task.robot.dof_adr]],
           "joint_frictionloss_mjcf": [round(float(x), 3) for x in
                                       task.mj_model.dof_frictionloss[task.robot.dof_adr]]}
    if isinstance(scfg, servo_lib.MotorServoConfig):
        out.update(stall_torque=[round(x, 2) for x in scfg.stall_torque],
                   back_emf_damping=[round(x, 2) for x in scfg.back_emf_damping],
                   saturation_error=[round(x, 4) for x in scfg.saturation_error],
                   position_p_gain=list(scfg.position_p_gain), friction_scale=scfg.friction_scale,
                   motors={m: {"resistance": round(servo_lib.MOTORS[m].resistance, 4),
                               "kt": round(servo_lib.MOTORS[m].kt, 4),
                               "ke": round(servo_lib.MOTORS[m].ke, 4),
                               "efficiency": round(servo_lib.MOTORS[m].efficiency, 3),
                               "no_load_speed": round(servo_lib.MOTORS[m].no_load_speed, 3)}
                           for m in sorted(set(scfg.motors))})
    else:
        out["torque_limit"] = list(scfg.torque_limit)
    return out


def parse_sweep(spec: str, task_name: str, servo_cfg) -> tuple[str, str, list[float]]:
    """"PARAM=v1,v2,..." -> (where: "servo" | "task", PARAM, values)."""
    if "=" not in spec:
        raise CueError(f"--sweep {spec!r}: write PARAM=v1,v2,... (e.g. position_p_gain=400,800,1600)")
    param, _, vals = spec.partition("=")
    param = param.strip()
    try:
        values = [float(v) for v in vals.split(",") if v.strip()]
    except ValueError:
        raise CueError(f"--sweep {spec!r}: the values must be numbers separated by commas") from None
    if len(values) < 2:
        raise CueError(f"--sweep {spec!r}: give at least two values, e.g. {param}=0.5,1,2")
    servo_fields = {f.name for f in dataclasses.fields(servo_cfg)}
    task_fields = {f.name for f in dataclasses.fields(TASKS[task_name].default_config())} - {"servo"}
    if param in servo_fields:
        where = "servo"
    elif param in task_fields:
        where = "task"
    else:
        raise CueError(f"--sweep: {param!r} is neither a field of the {type(servo_cfg).__name__} "
                       f"servo config ({sorted(servo_fields)}) nor of the {task_name} task config "
                       f"({sorted(task_fields)})")
    return where, param, values


def _with_value(obj, param: str, value: float):
    """`obj` (a frozen dataclass) with `param` set to value (every joint for a per-joint field)."""
    old = getattr(obj, param)
    if isinstance(old, tuple):
        new = (type(old[0])(value),) * len(old)
    elif isinstance(old, bool) or not isinstance(old, int | float):
        raise CueError(f"--sweep: {param} is not a number (it is {old!r})")
    else:
        new = type(old)(value)
    try:
        return dataclasses.replace(obj, **{param: new})
    except ValueError as err:
        raise CueError(f"--sweep {param}={value}: {err}") from None


def sweep_task(task_name: str, servo_cfg, where: str, param: str, values, keys, *,
               base_result: dict | None = None, task_overrides: dict | None = None,
               exact_operator: bool = False, progress=print) -> list[dict]:
    """Demonstrations and replays for each value of one parameter (one compile each; a value
    that leaves the configuration as it was reuses `base_result`)."""
    rows = []
    default = TASKS[task_name].default_config()
    for value in values:
        scfg, overrides = servo_cfg, {}
        if where == "servo":
            scfg = _with_value(servo_cfg, param, value)
        else:
            overrides = {param: getattr(_with_value(default, param, value), param)}
        if base_result is not None and scfg == servo_cfg and all(
                getattr(default, k) == v for k, v in overrides.items()):
            res = base_result
        else:
            progress(f"[bold]{task_name}[/bold] sweep {param}={value:g}")
            res = cue_task(make(task_name, servo=scfg, **{**(task_overrides or {}), **overrides}),
                           keys, exact_operator=exact_operator, progress=progress)
        rows.append({"value": value, **{k: v for k, v in res.items() if k != "_traces"}})
    return rows


# ------------------------------------------------------------------------------------ figures
def plot_task(task_name: str, results: dict[str, dict], path: Path) -> Path:
    """Success and contact force per replay and preset, R² per joint, and the force over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = list(results)
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    width = 0.8 / len(presets)
    x = np.arange(len(VARIANTS))
    for i, p in enumerate(presets):
        runs = results[p]["runs"]
        rates = [runs[v]["all"]["success"]["rate"] for v in VARIANTS]
        ci = np.array([runs[v]["all"]["success"]["ci95"] for v in VARIANTS])
        axes[0, 0].bar(x + i * width, rates, width, label=p,
                       yerr=[np.array(rates) - ci[:, 0], ci[:, 1] - np.array(rates)], capsize=3)
        force = [runs[v]["all"]["force_in_contact"] or 0.0 for v in VARIANTS]
        axes[0, 1].bar(x + i * width, force, width, label=p)
        r2 = results[p]["effort_r2"]
        axes[1, 0].plot(robot_lib.JOINT_NAMES[:6], r2["lag"][:6], "o-", label=f"{p}: kp·lag")
        axes[1, 0].plot(robot_lib.JOINT_NAMES[:6], r2["lag_and_velocity"][:6], "x--",
                        label=f"{p}: kp·lag + velocity")
    for ax, title in ((axes[0, 0], "success (Wilson 95 %)"),
                      (axes[0, 1], "task force over the demo's contact steps [N]")):
        ax.set_xticks(x + 0.4 - width / 2, VARIANTS)
        ax.set_title(title)
        ax.legend()
    axes[1, 0].set_title("R² of effort on kp·(leader$_{t-1}$ − follower$_t$)")
    axes[1, 0].set_ylim(-0.05, 1.05)
    axes[1, 0].legend(fontsize=7)
    ax = axes[1, 1]
    dt = 0.02
    for p, style in zip(presets, ("-", "--", ":", "-."), strict=False):
        traces = results[p]["_traces"]
        for v, color in zip(VARIANTS, ("k", "C0", "C1", "C2"), strict=True):
            f = traces[v].force.mean(0)
            wide = {"lw": 4, "alpha": 0.3} if v == "demo" else {}  # the leader replay lies on it
            ax.plot(np.arange(len(f)) * dt, f, style, color=color, label=f"{p}: {v}", **wide)
    ax.set_title("task force, mean over episodes [N]")
    ax.set_xlabel("time [s]")
    ax.legend(fontsize=7, ncol=2)
    fig.suptitle(f"{task_name}: the cue report (no training)")
    return _save(fig, path)


def plot_sweep(task_name: str, param: str, rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = [r["value"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for v, style in zip(VARIANTS, ({"marker": "o", "ms": 10, "alpha": 0.5}, {"marker": "x"},
                                   {"marker": "s", "ms": 8, "alpha": 0.5}, {"marker": "+"}),
                        strict=True):  # demo / leader and follower / shifted often coincide
        axes[0].plot(values, [r["runs"][v]["all"]["success"]["rate"] for r in rows], label=v,
                     **style)
        axes[1].plot(values, [r["runs"][v]["all"]["force_in_contact"] or np.nan for r in rows],
                     label=v, **style)
    axes[2].plot(values, [r["stiffness_at_contact"]["vertical"] for r in rows], "o-")
    for ax, title in zip(axes, ("success", "task force in contact [N]",
                                "vertical servo stiffness at contact [N/m]"), strict=True):
        ax.set_xlabel(param)
        ax.set_title(title)
    axes[0].legend()
    fig.suptitle(f"{task_name}: sweep of {param}")
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------ the CLI
@dataclasses.dataclass
class Args:
    """The cue report: replays of scripted demonstrations, per task and servo preset."""

    task: tuple[str, ...] = ("foam_stop",)
    """Task name(s) (sim.tasks.TASKS)."""
    episodes: int = 8
    """Episodes per task (one batch; at most 64 on a CPU)."""
    servo: tuple[str, ...] = ("xm_motor", "sysid_p")
    """Servo preset(s) (sim.servo.PRESETS; xm_motor is every task's default but plug_insert's); a
    sweep varies the first."""
    sweep: str | None = None
    """PARAM=v1,v2,...: a field of the first servo preset or of the task config."""
    out: str | None = None
    """Results folder; default runs/cue-<date>."""
    seed: int = 0
    """Root seed of the episodes' reset keys (< 2**20, the recording range)."""
    exact_operator: bool = False
    """The deterministic scripted operator, for comparison: no human variation
    (sim.tasks.teleop.EXACT_OPERATOR)."""
    exact_perception: bool = False
    """Perfect perception, for comparison: env_state poses without the camera-like error and
    plug_insert's live lean (leaks no camera gives)."""


def _versions() -> dict:
    out = {}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                       text=True, check=True, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        out["commit"] = None
    return out


def check_args(args: Args) -> None:
    """Refuse bad arguments before anything is compiled."""
    unknown = [t for t in args.task if t not in TASKS]
    if unknown:
        raise CueError(f"unknown task(s) {unknown}; choose from {sorted(TASKS)}")
    for name in args.servo:
        servo_lib.preset(name)  # raises PresetError (a UserError) naming the presets
    if not args.task or not args.servo:
        raise CueError("give at least one --task and one --servo preset")
    if not 1 <= args.episodes <= MAX_EPISODES:
        raise CueError(f"--episodes must be in [1, {MAX_EPISODES}], got {args.episodes}")
    seeds.check_record_seed(args.seed)  # demos come from the recording range
    if args.sweep:
        for t in args.task:
            parse_sweep(args.sweep, t, servo_lib.preset(args.servo[0]))


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if not k.startswith("_")}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    return x


def print_tables(report: dict, console) -> None:
    from rich.table import Table

    for task_name, per_preset in report["tasks"].items():
        t = Table(title=f"{task_name}: success (n) and task force in contact [N]")
        t.add_column("preset")
        t.add_column("mode")
        for v in VARIANTS:
            t.add_column(v)
        for p, res in per_preset.items():
            for mode in res["runs"]["demo"]:
                cells = []
                for v in VARIANTS:
                    row = res["runs"][v].get(mode)
                    if row is None:
                        cells.append("-")
                        continue
                    s, f = row["success"], row["force_in_contact"]
                    cells.append(f"{s['rate']:.0%} ({s['n']})"
                                 + "".join(f", {k} {row[k]['rate']:.0%}" for k in OUTCOMES[1:]
                                           if k in row)
                                 + ("" if f is None else f", {f:.1f} N"))
                t.add_row(p, mode, *cells)
        console.print(t)
        r = Table(title=f"{task_name}: R² of effort on kp·lag (+ velocity), stiffness, lag")
        r.add_column("preset")
        for j in robot_lib.JOINT_NAMES[:6]:
            r.add_column(j)
        r.add_column("K_z at contact [N/m]")
        r.add_column("lag [ticks]")
        for p, res in per_preset.items():
            lag, both = res["effort_r2"]["lag"], res["effort_r2"]["lag_and_velocity"]
            r.add_row(p, *[f"{a:.3f} ({b:.3f})" for a, b in zip(lag[:6], both[:6], strict=True)],
                      f"{res['stiffness_at_contact']['vertical']:.0f}", str(res["lag_ticks"]))
        console.print(r)
        for p, res in per_preset.items():
            console.print(f"[bold]{task_name} / {p}[/bold]: {res['verdict']}")
            for k in OUTCOMES[1:]:
                if f"verdict_{k}" in res:
                    console.print(f"[bold]{task_name} / {p}, by {k}[/bold]: {res[f'verdict_{k}']}")


def main(argv: Sequence[str] | None = None) -> dict:
    import tyro
    from rich.console import Console

    args = tyro.cli(Args, args=argv)
    check_args(args)
    console = Console(width=max(Console().width, 150))  # the tables have 8 columns
    out = Path(args.out) if args.out else Path("runs") / f"cue-{datetime.date.today():%Y-%m-%d}"
    keys = seeds.record_keys(args.seed, args.episodes)
    report = {"meta": {**_versions(), "args": dataclasses.asdict(args),
                       "contact_force_threshold_N": CONTACT_FORCE}, "tasks": {}, "sweeps": {}}
    figures = []
    for task_name in args.task:
        results = {}
        for name in args.servo:
            console.print(f"[bold]{task_name}[/bold] with servo preset {name}")
            results[name] = cue_task(make(task_name, servo=servo_lib.preset(name),
                                          **task_options(task_name, args.exact_perception)),
                                     keys, exact_operator=args.exact_operator,
                                     progress=console.print)
        report["tasks"][task_name] = results
        figures.append(plot_task(task_name, results, out / f"cue_{task_name}.png"))
        if args.sweep:
            base = servo_lib.preset(args.servo[0])
            where, param, values = parse_sweep(args.sweep, task_name, base)
            rows = sweep_task(task_name, base, where, param, values, keys,
                              base_result=results[args.servo[0]],
                              task_overrides=task_options(task_name, args.exact_perception),
                              exact_operator=args.exact_operator, progress=console.print)
            report["sweeps"][task_name] = {"param": param, "of": where, "servo": args.servo[0],
                                           "rows": rows}
            figures.append(plot_sweep(task_name, param, rows, out / f"sweep_{task_name}_{param}.png"))
    out.mkdir(parents=True, exist_ok=True)
    clean = _jsonable(report)
    (out / "cue.json").write_text(json.dumps(clean, indent=1))
    print_tables(report, console)
    console.print(f"cue report in {out}/: cue.json, " + ", ".join(p.name for p in figures))
    return clean


if __name__ == "__main__":
    entry_point(main)
