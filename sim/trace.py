"""Per-step traces of the operator, open-loop replays and trained policies in the same worlds.

    python -m sim.trace --runs RUN_A RUN_B ... [--episodes 12] [--seed 0] [--out DIR]
                        [--task-set FIELD=VALUE ...] [--runtime-set FIELD=VALUE ...]

The worlds are an evaluation's (sim.seeds.eval_keys(seed, episodes)), so every source below plays
the same boards, bottles, ...:
  demo            the scripted operator (sim.tasks.teleop) in those worlds
  replay_follower its recorded follower trajectory commanded open loop, follower_t at step t (the
                  cue report's follower replay, sim.cue)
  replay_next     follower_{t+1} at step t: exactly what an ACT-o policy is trained to command
                  (actjax.dataset.sampler: targets follower t+1..t+k), played open loop
  <variant>       each run's policy closed loop (sim.eval.evaluate_runs, one program for all),
                  its chunks played as its config's runtime says or as --runtime-set sets it
                  (temporal_ensemble=false n_action_steps=10: chunk execution; sim.sweep)
Per control step it records the command, the follower joints (the lag is their difference), the
effort, the TCP, the task's force, and the task's info fields `info_keys` (board_wipe: the eraser
face along the stroke and the per-cell removal work). Output: trace_<task>.png (one episode per
source overlaid, mode chosen by --mode), trace_<task>_all.png (median and quartiles over all
episodes), trace_<task>.json (per source, mean over episodes: rates,
forces, lags, stroke progress), trace_<task>.npz (everything: "<source>/traces/<name>", "<source>/metrics/<name>", "<source>/modes"),
with commit and versions.

`collect` and `summarize` are the reusable parts; `plot` draws what `collect` returned.
"""

from __future__ import annotations  # noqa: I001  (sim must be imported before jax runs)

import collections
import dataclasses
import itertools
import json
from collections.abc import Sequence
from pathlib import Path

import sim  # noqa: F401  (sets XLA_FLAGS before jax initialises)
import jax
import numpy as np

from actjax.checkpoint import read_config
from actjax.cli import UserError, entry_point
from sim import robot as robot_lib
from sim.cue import _versions, shift_earlier
from sim.report import pyplot
from sim.controllers import policy_controller
from sim.eval import ProgramCache, evaluate_controller, evaluate_runs
from sim.record import DemoRunner
from sim.rollout import pick_traces
from sim.runs import check_run, load_policy
from sim.seeds import eval_keys
from sim import sweep as sim_sweep
from sim.tasks import TASKS
from sim.tasks.base import ContactTask

# what every source records (sim.rollout trace names); the demo's own names are DemoRunner's
BASE = ("action", "qpos", "effort", "tcp", "force")
DEMO_NAMES = {"action": "leader_qpos", "qpos": "follower_qpos", "effort": "follower_effort",
              "tcp": "tcp", "force": "force"}
# task info fields worth tracing (sim.rollout's info: traces), per task
INFO_KEYS = {"board_wipe": ("face_prev", "ink_work", "board_top"),
             "bottle_press": ("max_compression",)}  # the running deepest compression
LAG_JOINTS = (1, 2, 4)  # shoulder, elbow, wrist_angle
DT = 0.02  # s per control step (50 Hz, every task's control rate)
MAX_WORLDS = 64  # MJX batch on a CPU (bench/RESULTS.md)


class TraceError(UserError, ValueError):
    """Bad arguments to sim.trace; the message names the fix."""


class LeadOffset:
    """A policy controller whose every command gets a constant joint offset added: params are
    {"policy": the policy's params, "offset": (7,)}. With the demonstrations' mean leader-follower
    lag as the offset, a follower-target policy commands what a leader would have."""

    def __init__(self, controller):
        self.controller = controller

    def init(self, batch_size: int):
        return self.controller.init(batch_size)

    def step(self, params, carry, obs):
        carry, action = self.controller.step(params["policy"], carry, obs)
        return carry, action + params["offset"]


def demo_lag(demo: dict, f0: float) -> np.ndarray:
    """(7,) mean command - follower of the demonstrations over their steps with force above f0
    (the gripper's left at 0)."""
    lag = (demo["action"] - demo["qpos"])[demo["force"] > f0].mean(0)
    return np.concatenate([lag[:6], [0.0]]).astype(np.float32)


def run_labels(runs: Sequence[tuple[str, int | None]]) -> list[str]:
    """A source name per (variant, training seed): the variant, or "<variant> seed <s>" where
    several runs of one variant are traced together (else the later would overwrite the earlier)."""
    counts = collections.Counter(variant for variant, _ in runs)
    labels = [v if counts[v] == 1 else f"{v} seed {s}" for v, s in runs]
    if len(set(labels)) != len(labels):
        raise TraceError(f"two runs of the same variant and seed traced together ({labels}); "
                         "trace each once")
    return labels


def collect(task: ContactTask, run_dirs: Sequence[str | Path], episodes: int, seed: int = 0,
            lead_offset: bool = False, progress=print, runtime_set: Sequence[str] = (),
            step: int | None = None) -> dict[str, dict[str, np.ndarray]]:
    """source -> {"traces": {name: (N, T, ...)}, "metrics": {name: (N,)}, "modes": (N,)} for the
    demo, the two replays and every run (named by its variant), all in the worlds of
    eval_keys(seed, episodes). `lead_offset`: also every follower-target run with the demos'
    mean lag (`demo_lag`) added to its commands ("<variant>+lag", LeadOffset), a counterfactual:
    the lead a follower target lacks. The policies run in `task`'s physics, whatever they were
    trained in (a counterfactual where the two differ); `runtime_set`: FIELD=VALUE settings of
    every policy's runtime (sim.sweep.runtime_config), the +lag ones' too; `step`: the checkpoint
    step of every run (default: each one's best validation, else its latest)."""
    task_name = task.name
    info = tuple(f"info:{k}" for k in INFO_KEYS.get(task_name, ()))
    names = BASE + info
    worlds = eval_keys(seed, episodes)
    op_keys = jax.random.split(jax.random.key(seed), episodes)  # the operator's own draws
    extra = {k: pick_traces([k])[k] for k in info}
    runner = DemoRunner(task, batch=episodes, extra=extra)
    out = {}
    progress(f"{task_name}: operator demonstrations in {episodes} evaluation worlds ...")
    traj, metrics, modes = runner.run(op_keys, worlds=worlds)
    demo = {k: traj[DEMO_NAMES.get(k, k)] for k in names}
    demo["phase"] = traj["phase"]  # the operator's phase (the task's numbering)
    out["demo"] = {"traces": demo, "metrics": metrics, "modes": modes}
    for name, table in (("replay_follower", demo["qpos"]),
                        ("replay_next", shift_earlier(demo["qpos"], 1))):
        progress(f"{task_name}: {name} ...")
        traj, metrics, modes = runner.run(op_keys, leader=table, worlds=worlds, noise_seed=1)
        out[name] = {"traces": {k: traj[DEMO_NAMES.get(k, k)] for k in names},
                     "metrics": metrics, "modes": modes}
    if run_dirs:
        progress(f"{task_name}: {len(run_dirs)} policies closed loop ...")
        results = evaluate_runs(run_dirs, task=task, episodes=episodes, seed=seed, record=names,
                                max_worlds=MAX_WORLDS, runtime_set=runtime_set, step=step)
        names_of = list(task.mode_names)
        labels = run_labels([(r.outcomes.variant, r.outcomes.train_seed) for r in results])
        for r, label in zip(results, labels, strict=True):
            roll = r.outcomes
            out[label] = {"traces": r.traces, "metrics": dict(roll.success),
                          "modes": np.array([names_of.index(m) for m in roll.modes])}
        if lead_offset:
            offset = demo_lag(demo, getattr(task.config, "ink_force_floor", 1.0))
            programs = ProgramCache()
            for run, label in zip(run_dirs, labels, strict=True):
                policy = load_policy(check_run(run, step=step)[0], step)
                if policy.config.variant.target != "follower":
                    continue
                variant = f"{label}+lag"
                progress(f"{task_name}: {variant} (offset {np.round(offset, 3).tolist()} rad) ...")
                runtime = sim_sweep.runtime_config(policy.config, runtime_set).runtime
                ctrl, params = policy_controller(policy, runtime)
                r = evaluate_controller(task, LeadOffset(ctrl), {"policy": params, "offset": offset},
                                        episodes=episodes, seed=seed, variant=variant,
                                        obs_keys=policy.config.model.obs_keys(), record=names,
                                        show_progress=False, programs=programs,
                                        program_key=("lead_offset", policy.config.model, runtime))
                out[variant] = {"traces": r.traces, "metrics": dict(r.outcomes.success),
                                "modes": np.array([names_of.index(m) for m in r.outcomes.modes]),
                                "offset": offset}
    return out


def stroke_frame(task, tr: dict) -> dict[str, np.ndarray]:
    """board_wipe: (N, T) stroke coordinate s and eraser-face height above the undeformed board
    [m] (TCP height less the eraser's offset below it; the face is tool-down), clean fraction per
    cell at the end (N, cells)."""
    from sim.tasks.board_wipe import ERASER_BELOW_TCP

    cfg = task.config
    s = tr["info:face_prev"][..., 0]
    height = tr["tcp"][..., 2] - ERASER_BELOW_TCP - tr["info:board_top"]
    clean = np.minimum(tr["info:ink_work"][:, -1] / cfg.ink_clean_work, 1.0)
    return {"s": s, "height": height, "clean": clean}


def summarize(task: ContactTask, data: dict) -> dict:
    """Per source, means over episodes (and per hidden mode): success, force while bearing,
    leader-follower lag per joint while bearing, stroke progress, time of first contact."""
    task_name = task.name
    f0 = getattr(task.config, "ink_force_floor", 1.0)
    out = {}
    for src, d in data.items():
        tr, met = d["traces"], d["metrics"]
        force = tr["force"]
        bearing = force > f0
        lag = tr["action"] - tr["qpos"]  # command at t minus the follower it was computed from
        row = {"n": int(len(force)),
               "success": float(np.mean(met["success"])) if "success" in met else None,
               "force_bearing_N": _masked_mean(force, bearing),
               "force_peak_N": float(force.max(1).mean()),
               "bearing_steps": float(bearing.sum(1).mean()),
               "first_contact_s": _first(bearing),
               "lag_bearing_rad": {robot_lib.JOINT_NAMES[j]: _masked_mean(lag[..., j], bearing)
                                   for j in LAG_JOINTS},
               "lag_max_abs_rad": {robot_lib.JOINT_NAMES[j]: float(np.abs(lag[..., j]).max(1).mean())
                                   for j in LAG_JOINTS}}
        if task_name == "board_wipe":
            sf = stroke_frame(task, tr)
            half = task.config.stroke_half
            row["stroke_end_mm"] = float(sf["s"].max(1).mean() * 1e3)
            row["stroke_half_mm"] = half * 1e3
            row["clean_cells"] = float(sf["clean"].mean())
            row["height_bearing_mm"] = _masked_mean(sf["height"] * 1e3, bearing)
            row["min_height_mm"] = float((sf["height"].min(1) * 1e3).mean())
            on = (np.abs(sf["s"]) < half) & bearing
            speed = np.abs(np.diff(sf["s"], axis=1, prepend=sf["s"][:, :1])) / DT
            row["speed_bearing_mm_s"] = _masked_mean(speed * 1e3, on)
        per_mode = {}
        for i, m in enumerate(task.mode_names):
            sel = d["modes"] == i
            if sel.any() and "success" in met:
                per_mode[m] = {"n": int(sel.sum()),
                               "success": float(np.mean(np.asarray(met["success"])[sel])),
                               "force_bearing_N": _masked_mean(force[sel], bearing[sel])}
        row["modes"] = per_mode
        if "offset" in d:
            row["offset_rad"] = np.asarray(d["offset"]).tolist()
        out[src] = row
    return out


def _masked_mean(x, mask) -> float | None:
    return float(x[mask].mean()) if mask.any() else None


def _first(mask) -> float | None:
    hit = mask.any(1)
    return float(np.argmax(mask, 1)[hit].mean() * DT) if hit.any() else None


COLORS = {"demo": "k", "replay_follower": "C0", "replay_next": "C9", "act": "C1", "act_tau": "C3",
          "act_o": "C2", "act_o_tau": "C4", "act_o+lag": "C6", "act_o_tau+lag": "C8"}
# sources COLORS does not name ("act_tau seed 2", several seeds of one variant): colours no named
# source uses (nor C7, the grey of the translucent demo line), in order, so that no two lines share one
SPARE_COLORS = ("C5", "tab:olive", "navy", "magenta", "maroon", "darkgoldenrod")


def source_colors(sources) -> dict[str, str]:
    spare = itertools.cycle(SPARE_COLORS)
    return {src: COLORS[src] if src in COLORS else next(spare) for src in sources}


def plot(task: ContactTask, data: dict, episode: int, path: Path) -> Path:
    """One episode per source overlaid: stroke progress, face height, force, per-cell cleaning,
    and command vs follower / lag on shoulder, elbow, wrist."""
    plt = pyplot()

    task_name = task.name
    fig, axes = plt.subplots(3, 3, figsize=(16, 11))
    t = np.arange(task.episode_steps) * DT
    f0 = getattr(task.config, "ink_force_floor", None)
    colors = source_colors(list(data))
    for src, d in data.items():
        tr, c = d["traces"], colors[src]
        wide = {"lw": 3, "alpha": 0.4} if src == "demo" else {"lw": 1.2}
        if task_name == "board_wipe":
            sf = stroke_frame(task, tr)
            axes[0, 0].plot(t, sf["s"][episode] * 1e3, color=c, label=src, **wide)
            axes[0, 1].plot(t, sf["height"][episode] * 1e3, color=c, label=src, **wide)
            n_cells = sf["clean"].shape[1]
            cell_s = ((np.arange(n_cells) + 0.5) / n_cells * 2 - 1) * task.config.stroke_half * 1e3
            axes[1, 0].plot(cell_s, sf["clean"][episode], "o-", ms=3, color=c, label=src, **wide)
        else:  # the other tasks: how high the tool is (the first panel; two stay empty)
            axes[0, 0].plot(t, tr["tcp"][episode, :, 2] * 1e3, color=c, label=src, **wide)
        axes[0, 2].plot(t, tr["force"][episode], color=c, label=src, **wide)
        for col, j in enumerate(LAG_JOINTS):
            lag = tr["action"][episode, :, j] - tr["qpos"][episode, :, j]
            axes[2, col].plot(t, lag, color=c, label=src, **wide)
        axes[1, 1].plot(t, tr["qpos"][episode, :, 1], color=c, label=f"{src} follower", **wide)
        axes[1, 1].plot(t, tr["action"][episode, :, 1], "--", color=c, lw=0.8)
        axes[1, 2].plot(t, tr["qpos"][episode, :, 2], color=c, label=f"{src} follower", **wide)
        axes[1, 2].plot(t, tr["action"][episode, :, 2], "--", color=c, lw=0.8)
    if task_name == "board_wipe":
        half = task.config.stroke_half * 1e3
        for y in (-half, half):
            axes[0, 0].axhline(y, color="grey", lw=0.6, ls=":")
        axes[0, 0].set(title="eraser face along the stroke s [mm] (dotted: stroke ends)",
                       xlabel="time [s]")
        axes[0, 1].axhline(0, color="grey", lw=0.6, ls=":")
        axes[0, 1].set(title="face height above the undeformed board [mm]", xlabel="time [s]",
                       ylim=(-6, 30))
        axes[1, 0].set(title="cell cleaned (removal work / clean work, capped at 1)",
                       xlabel="cell centre s [mm]", ylim=(-0.05, 1.1))
    else:
        axes[0, 0].set(title="TCP height [mm]", xlabel="time [s]")
        axes[0, 1].set_visible(False)
        axes[1, 0].set_visible(False)
    if f0 is not None:
        axes[0, 2].axhline(f0, color="grey", lw=0.6, ls=":")
    axes[0, 2].set(title="normal force [N] (dotted: F0)", xlabel="time [s]")
    axes[1, 1].set(title="shoulder: follower (solid), command (dashed) [rad]", xlabel="time [s]")
    axes[1, 2].set(title="elbow: follower (solid), command (dashed) [rad]", xlabel="time [s]")
    for col, j in enumerate(LAG_JOINTS):
        axes[2, col].axhline(0, color="grey", lw=0.6, ls=":")
        axes[2, col].set(title=f"{robot_lib.JOINT_NAMES[j]}: command − follower [rad]",
                         xlabel="time [s]")
    axes[0, 0].legend(fontsize=8)
    mode = task.mode_names[int(data["demo"]["modes"][episode])]
    fig.suptitle(f"{task_name}, evaluation world {episode} (hidden mode {mode}): operator, open-loop "
                 "follower replays and policies in the same world")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_all(task: ContactTask, data: dict, path: Path) -> Path:
    """Every episode of every source: median and interquartile band over episodes of the stroke
    progress (board_wipe) and the force, and the command - follower lag on the shoulder."""
    plt = pyplot()

    task_name = task.name
    panels = (["s"] if task_name == "board_wipe" else []) + ["force", "lag"]
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.5))
    t = np.arange(task.episode_steps) * DT
    colors = source_colors(list(data))
    for src, d in data.items():
        tr, c = d["traces"], colors[src]
        series = {"force": tr["force"], "lag": tr["action"][..., 1] - tr["qpos"][..., 1]}
        if task_name == "board_wipe":
            series["s"] = stroke_frame(task, tr)["s"] * 1e3
        for ax, key in zip(axes, panels, strict=True):
            lo, med, hi = np.percentile(series[key], [25, 50, 75], axis=0)
            ax.plot(t, med, color=c, label=f"{src} ({float(np.mean(d['metrics']['success'])):.0%})",
                    lw=2.5 if src == "demo" else 1.2)
            ax.fill_between(t, lo, hi, color=c, alpha=0.12)
    titles = {"s": "eraser face along the stroke s [mm]", "force": "normal force [N]",
              "lag": "shoulder command − follower [rad]"}
    for ax, key in zip(axes, panels, strict=True):
        ax.set(title=titles[key] + ": median, IQR", xlabel="time [s]")
        if key == "s":
            for y in (-task.config.stroke_half * 1e3, task.config.stroke_half * 1e3):
                ax.axhline(y, color="grey", lw=0.6, ls=":")
    axes[0].legend(fontsize=8, title="source (success)")
    n = len(data["demo"]["modes"])
    fig.suptitle(f"{task_name}: all {n} evaluation worlds per source")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def build_task(task_name: str, task_set: Sequence[str] = ()) -> ContactTask:
    """The task with the FIELD=VALUE settings of `task_set` (sim.sweep) applied to its config."""
    return TASKS[task_name](sim_sweep.task_config(
        task_name, [sim_sweep.split_assignment(a, "--task-set") for a in task_set]))


@dataclasses.dataclass
class Args:
    """Traces of the operator, follower replays and trained policies in the same worlds."""

    runs: tuple[str, ...] = ()
    """Run folders of one task (their policies run closed loop; none: demo and replays only)."""
    task: str | None = None
    """Task name; default: the runs' task."""
    episodes: int = 12
    """Worlds (evaluation episodes); at most 64 / number of runs on a CPU."""
    seed: int = 0
    """Evaluation seed of the worlds (sim.seeds.eval_keys)."""
    episode: int | None = None
    """The episode the figure shows; default: the first of hidden mode --mode."""
    mode: int = 1
    """Hidden mode of the episode the figure shows (index into the task's mode names)."""
    lead_offset: bool = False
    """Also run each follower-target policy with the demos' mean lag added to its commands
    (a counterfactual; one more compile per model config)."""
    task_set: tuple[str, ...] = ()
    """FIELD=VALUE settings of the task config (sim.sweep), e.g. servo.position_p_gain=400: the
    physics of a swept study point, for the demos, the replays and the policies alike."""
    runtime_set: tuple[str, ...] = ()
    """FIELD=VALUE settings of every policy's runtime (actjax.config.RuntimeConfig, sim.sweep), e.g.
    temporal_ensemble=false n_action_steps=10 (chunk execution, a query every 10 steps) or
    ensemble_k=0.1; default: each run's own."""
    step: int | None = None
    """Checkpoint step of every run; default: each one's best validation, else its latest."""
    out: str = "runs/trace"


def main(argv: Sequence[str] | None = None) -> dict:
    import tyro
    from rich.console import Console

    args = tyro.cli(Args, args=argv)
    console = Console()
    checked = {str(r): check_run(r, step=args.step) for r in args.runs}  # a missing step refused here
    tasks = {task for _, task in checked.values()}
    if args.task is not None:
        tasks.add(args.task)
    if len(tasks) != 1:
        raise TraceError(f"give runs of one task or --task (got {sorted(tasks) or 'none'})")
    task_name = tasks.pop()
    task = build_task(task_name, args.task_set)
    runtimes = {r: sim_sweep.runtime_config(read_config(run_dir, args.step), args.runtime_set).runtime
                for r, (run_dir, _) in checked.items()}  # refused here, before anything compiles
    if not 1 <= args.episodes * max(1, len(args.runs)) <= MAX_WORLDS:
        raise TraceError(f"--episodes × runs must be in [1, {MAX_WORLDS}] on a CPU")
    data = collect(task, args.runs, args.episodes, args.seed, lead_offset=args.lead_offset,
                   progress=console.print, runtime_set=args.runtime_set, step=args.step)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    modes = data["demo"]["modes"]
    episode = args.episode
    if episode is None:
        hit = np.flatnonzero(modes == args.mode)
        episode = int(hit[0]) if len(hit) else 0
    summary = {"meta": {**_versions(), "args": dataclasses.asdict(args), "episode_plotted": episode,
                        "runtime": {r: dataclasses.asdict(rt) for r, rt in runtimes.items()}},
               "sources": summarize(task, data)}
    (out / f"trace_{task_name}.json").write_text(json.dumps(summary, indent=1))
    np.savez_compressed(out / f"trace_{task_name}.npz", **{
        f"{src}/{part}/{k}": np.asarray(v) for src, d in data.items()
        for part in ("traces", "metrics") for k, v in d[part].items()},
        **{f"{src}/modes": d["modes"] for src, d in data.items()})
    fig = plot(task, data, episode, out / f"trace_{task_name}.png")
    plot_all(task, data, out / f"trace_{task_name}_all.png")
    console.print_json(json.dumps(summary["sources"]))
    console.print(f"traces in {out}/: {fig.name}, trace_{task_name}.json, trace_{task_name}.npz")
    return summary


if __name__ == "__main__":
    entry_point(main)
