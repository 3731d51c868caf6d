"""Record scripted-teleop demonstrations in MJX and write them to an actjax EpisodeStore.

    python -m sim.record --task foam_stop --episodes 50 [--seed 0] [--out data/sim/foam_stop]
                         [--batch 64] [--plot] [--append]
                         [--cameras cam_high,cam_left_wrist --image-size 120x160]

The scripted operator (sim/tasks/teleop.py) and the task run batched on sim.rollout's engine:
`jax.vmap` over episodes and `jax.lax.scan` over a chunk of control steps, one compiled program
per task/batch/chunk, called chunk after chunk with a progress bar. Every episode stores leader
qpos (the operator's command), follower qpos/qvel/effort as the servos report them, env_state,
the hidden mode as labels and the task's success. `--plot` saves `<out>/cue_<task>.png`: effort
and leader-follower discrepancy over time, mean and spread per hidden mode. `<out>/summary.json`
holds the success rates per mode. `--cameras` adds the named cameras' frames to every episode
(the store's JPEG image path): the physics runs batched as without them, recording each world's
full qpos and model fields, and sim.render draws the frames on the host afterwards, episode by
episode (about 0.1-0.2 s a frame on a CPU: record few episodes, or on a machine with cores).

`DemoRunner` is the reusable part (tests and the cue replay use it): `run(keys)` plays the
scripted operator; `run(keys, leader=...)` replays given leader trajectories open loop in the same
worlds.
"""

from __future__ import annotations  # noqa: I001  (sim must be imported before jax runs)

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import sim  # noqa: F401  (sets XLA_FLAGS before jax initialises)
import jax
import jax.numpy as jnp
import numpy as np
import tyro
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from actjax.cli import UserError, entry_point
from actjax.dataset import DatasetMeta, Episode, EpisodeStore
from sim.controllers import TeleopOrReplay
from sim.render import HostRenderer, parse_cameras, parse_image_size
from sim.report import pyplot
from sim.robot import JOINT_NAMES
from sim.rollout import TRACES, Rollout
from sim.seeds import record_keys
from sim.tasks import TaskName, make

CHUNK = 25  # control steps per compiled scan call (0.5 s at 50 Hz)

# Episode arrays (dataset names) -> the rollout trace that records them.
DEMO_TRACES = {
    "leader_qpos": TRACES["action"],
    "follower_qpos": TRACES["qpos"],
    "follower_qvel": TRACES["qvel"],
    "follower_effort": TRACES["effort"],
    "env_state": TRACES["env_state"],
    "phase": lambda task, states, carry, action: carry[0].phase,  # the operator's, per task
    "tcp": TRACES["tcp"],
    "force": TRACES["force"],
}


MODEL_FIELD = "model/"  # trace name prefix of a per-world model field (info["model_fields"])


def _model_field_trace(name):
    return lambda task, states, carry, action: states.info["model_fields"][name]


def episode_images(renderer: HostRenderer, traj: dict, i: int) -> dict[str, np.ndarray]:
    """{camera: (T, H, W, 3)} of episode i of a DemoRunner(world=True) trajectory."""
    fields = {k[len(MODEL_FIELD):]: v[i] for k, v in traj.items() if k.startswith(MODEL_FIELD)}
    return renderer.render_qpos(traj["sim_qpos"][i], fields)


class RecordError(UserError, ValueError):
    """A recording request that cannot be met; the message says the fix."""


class DemoRunner:
    """Batched, compiled scripted-teleop / replay rollouts of one task (fixed batch size)."""

    def __init__(self, task, batch: int = 16, chunk: int = CHUNK, world: bool = False,
                 extra: dict | None = None):
        """`world`: also trace each world's full qpos and model fields (what sim.render needs).
        `extra`: more traces (name -> sim.rollout Trace) beside DEMO_TRACES."""
        if task.episode_steps % chunk:
            raise ValueError(f"episode of {task.episode_steps} steps is not a multiple of the "
                             f"chunk ({chunk}); pick episode_seconds or chunk to divide evenly")
        self.task, self.batch, self.chunk = task, batch, chunk
        self.controller = TeleopOrReplay(task)
        self.teleop = self.controller.teleop
        traces = dict(DEMO_TRACES)
        if world:
            traces["sim_qpos"] = TRACES["sim_qpos"]
            fields = jax.eval_shape(task.reset, jax.random.key(0)).info.get("model_fields") or {}
            traces.update({f"{MODEL_FIELD}{name}": _model_field_trace(name) for name in fields})
        traces.update(extra or {})
        self.rollout = Rollout(task, self.controller, traces=traces)
        self._start = jax.jit(self._start_episodes)
        self._advance = jax.jit(functools.partial(self.rollout.advance, n_steps=chunk))

    def _start_episodes(self, keys, noise_keys, worlds=None):
        """Episode i: world and operator from keys[i], sensor noise from noise_keys[i] (so a
        replay can see fresh noise in the same world); `worlds[i]`, where given, is the world's
        own reset key instead (an evaluation's, sim.seeds.eval_keys)."""
        r_task, r_op = jax.vmap(jax.random.split, out_axes=1)(keys)
        states = jax.vmap(self.task.reset)(r_task if worlds is None else worlds)
        states = states.replace(info={**states.info, "rng": noise_keys})
        return states, self.controller.init_from_states(states, keys=r_op)

    def run(self, keys, leader=None, noise_seed: int = 0, progress: Progress | None = None,
            worlds=None):
        """Roll out len(keys) <= batch episodes. `leader` (N, T, 7): replay it open loop instead of
        the operator. `worlds` (N,): reset keys of the worlds as an evaluation draws them (default:
        from `keys`, as a recording does). Returns (trajectory dict of (N, T, ...) numpy arrays,
        final metrics dict, hidden modes (N,))."""
        n = len(keys)
        if n > self.batch:
            raise ValueError(f"{n} keys for a DemoRunner of batch {self.batch}")
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], self.batch - n, 0)])  # pad: one compile
        if worlds is not None:
            if len(worlds) != n:
                raise ValueError(f"{len(worlds)} worlds for {n} keys")
            worlds = jnp.concatenate([worlds, jnp.repeat(worlds[-1:], self.batch - n, 0)])
        noise = jax.random.split(jax.random.fold_in(jax.random.key(noise_seed), 7), self.batch)
        states, carry = self._start(keys, noise, worlds)
        T = self.task.episode_steps
        if leader is None:
            params = {"leader": jnp.zeros((self.batch, T, 7), jnp.float32), "replay": jnp.bool_(False)}
        else:
            leader = np.asarray(leader, np.float32)
            if leader.shape != (n, T, 7):
                raise ValueError(f"leader must be ({n}, {T}, 7), got {leader.shape}")
            params = {"leader": jnp.asarray(np.concatenate([leader, np.repeat(leader[-1:], self.batch - n, 0)])),
                      "replay": jnp.bool_(True)}
        recs = []
        task_id = progress.add_task("steps", total=T) if progress is not None else None
        for _ in range(0, T, self.chunk):
            (states, carry), rec = self._advance(params, states, carry)
            recs.append(jax.device_get(rec))
            if progress is not None:
                progress.advance(task_id, self.chunk)
        if progress is not None:
            progress.remove_task(task_id)
        traj = {k: np.concatenate([r[k] for r in recs], axis=1)[:n] for k in recs[0]}
        metrics = {k: np.asarray(v)[:n] for k, v in states.metrics.items()}
        modes = np.asarray(self.task.mode_of(states.info))[:n]
        return traj, metrics, modes


def get_demo_runner(task_name, batch: int, chunk: int = CHUNK, world: bool = False) -> DemoRunner:
    """Shared compiled runners (tests and the CLI reuse one per task and batch size). `task_name`:
    a registered name (default config), or a task object (e.g. sim.experiment's swept physics)."""
    return _demo_runner(task_name, batch, chunk, world)  # one cache key however called


@functools.lru_cache(maxsize=8)
def _demo_runner(task_name, batch: int, chunk: int, world: bool) -> DemoRunner:
    task = make(task_name) if isinstance(task_name, str) else task_name
    return DemoRunner(task, batch=batch, chunk=chunk, world=world)


_SOURCE = "sim.record scripted teleop (MJX); task config "  # DatasetMeta.source, then the JSON


def task_config_json(config) -> str:
    """A task config as the dataset's meta.source records it (sim.experiment compares it)."""
    return json.dumps(dataclasses.asdict(config), default=str)


def recorded_task_config(meta: DatasetMeta) -> str | None:
    """The task config JSON of a dataset this module recorded (None for any other dataset)."""
    return meta.source[len(_SOURCE):] if meta.source.startswith(_SOURCE) else None


def _config_diff(now: dict, then: dict, defaults: dict) -> dict:
    """The fields of `now` that `then` does not hold at the same value, nested dicts recursively.
    A field missing from `then` counts as held at `defaults`' value: it was added to the config
    after `then` was written, with the default that keeps the physics it had."""
    diff = {}
    for key, value in now.items():
        old = then[key] if key in then else defaults.get(key)
        if isinstance(value, dict) and isinstance(old, dict):
            sub = _config_diff(value, old, defaults.get(key) if isinstance(defaults.get(key), dict)
                               else {})
            if sub:
                diff[key] = sub
        elif json.loads(json.dumps(value, default=str)) != old:
            diff[key] = value
    return diff


def _as_json_dict(config) -> dict:
    return json.loads(task_config_json(config))


def config_matches(recorded: str, config) -> bool:
    """Whether a dataset's recorded task config JSON is the physics of `config` (fields added to
    the config class since the recording count as their defaults)."""
    defaults = _as_json_dict(type(config)())
    return not _config_diff(_as_json_dict(config), json.loads(recorded), defaults)


def physics_digest(config, default) -> str:
    """A short digest of how `config` differs from the task's `default` config: the suffix of a
    swept point's dataset name. Only the changed fields enter it, so adding a config field (at a
    default that keeps the physics) renames no dataset."""
    diff = _config_diff(_as_json_dict(config), _as_json_dict(default), {})
    return hashlib.sha1(json.dumps(diff, sort_keys=True).encode()).hexdigest()[:10]


def success_summary(task, metrics, modes) -> dict:
    out = {"episodes": int(len(modes)), "success": float(np.mean(metrics["success"])), "per_mode": {}}
    for i, name in enumerate(task.mode_names):
        sel = modes == i
        out["per_mode"][name] = {"episodes": int(sel.sum()),
                                 "success": float(np.mean(metrics["success"][sel])) if sel.any() else None}
    return out


def _aligned(y, onset, before, after):
    """Windows of y (N, T) from onset-before to onset+after (NaN outside the episode)."""
    n, T = y.shape
    out = np.full((n, before + after), np.nan)
    for i in range(n):
        idx = np.arange(onset[i] - before, onset[i] + after)
        ok = (idx >= 0) & (idx < T)
        out[i, ok] = y[i, idx[ok]]
    return out


def plot_cue(task, traj, modes, path: Path, joint: int = 1) -> Path:
    """Per hidden mode (mean and sd): `joint`'s effort and leader-follower discrepancy and the
    object force, over the episode (left) and aligned on first contact, relative to the value at
    contact (right: where the modes separate)."""
    plt = pyplot()
    dt = task.config.ctrl_dt
    t = np.arange(traj["follower_effort"].shape[1]) * dt
    rows = {f"{JOINT_NAMES[joint]} effort [N·m]": traj["follower_effort"][..., joint],
            f"leader − follower {JOINT_NAMES[joint]} [mrad]":
                (traj["leader_qpos"] - traj["follower_qpos"])[..., joint] * 1e3,
            "object force (sim truth) [N]": traj["force"]}
    touched = (traj["force"] > 0.05).any(1)
    onset = np.where(touched, np.argmax(traj["force"] > 0.05, axis=1), 0)
    before, after = int(0.4 / dt), int(1.0 / dt)
    ta = (np.arange(before + after) - before) * dt
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex="col")
    for i, name in enumerate(task.mode_names):
        sel = modes == i
        if not sel.any():
            continue
        for r, y in enumerate(rows.values()):
            mu, sd = y[sel].mean(0), y[sel].std(0)
            line, = axes[r, 0].plot(t, mu, label=f"{name} (n={sel.sum()})")
            axes[r, 0].fill_between(t, mu - sd, mu + sd, color=line.get_color(), alpha=0.2)
            sel_t = sel & touched
            if sel_t.any():
                ya = _aligned(y[sel_t], onset[sel_t], before, after)
                ya = ya - ya[:, before:before + 1]
                mu, sd = np.nanmean(ya, 0), np.nanstd(ya, 0)
                axes[r, 1].plot(ta, mu, color=line.get_color(), label=f"{name} (n={sel_t.sum()})")
                axes[r, 1].fill_between(ta, mu - sd, mu + sd, color=line.get_color(), alpha=0.2)
    for r, label in enumerate(rows):
        axes[r, 0].set_ylabel(label)
        axes[r, 1].axvline(0.0, color="k", lw=0.5)
    axes[2, 0].set_xlabel("time [s]")
    axes[2, 1].set_xlabel("time since first contact [s] (change since contact)")
    axes[0, 0].legend()
    axes[0, 1].legend()
    fig.suptitle(f"{type(task).__name__}: the implicit cue per hidden mode (mean ± sd)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def record(task_name, episodes: int, seed: int, out: Path, batch: int, plot: bool,
           exist_ok: bool = False, cameras: tuple[str, ...] = (),
           image_size: tuple[int, int] = (120, 160), worlds: int | None = None) -> dict:
    """Record `episodes` demonstrations of `task_name` (a registered name or a task object).

    `worlds`: episodes simulated together (default min(batch, episodes)); recordings of several
    episode counts of one task that pass the same `worlds` share one compiled program (the worlds
    beyond the last episode are simulated and dropped). Episode i is the same world whatever the
    count: its reset and sensor-noise keys are the i-th of a split whose first keys do not depend
    on the split's length (jax's partitionable threefry). Its numbers agree to float32 rounding:
    XLA compiles each batch width on its own (CPU, 1 s of Foam Stop: 4, 5 and 12 worlds gave
    bit-identical episodes, 17 worlds a leader command 4e-9 rad off); summary.json names `worlds`."""
    if episodes < 1:
        raise RecordError(f"--episodes must be >= 1, got {episodes}")
    keys = record_keys(seed, episodes)  # refuses evaluation's seeds before anything is written
    worlds = min(batch, episodes) if worlds is None else worlds
    if worlds < 1:
        raise RecordError(f"worlds must be >= 1, got {worlds}")
    runner = get_demo_runner(task_name, worlds, world=bool(cameras))
    task = runner.task
    task_name = task.name
    # a wrong camera name or size fails here, before the store is created
    renderer = HostRenderer(task, cameras, image_size) if cameras else None
    meta = DatasetMeta(fps=1.0 / task.config.ctrl_dt, task=task_name, robot="aloha_solo_mjx",
                       env_state_dim=task.env_state_dim, camera_names=tuple(cameras),
                       image_size=tuple(image_size) if cameras else None,
                       source=_SOURCE + task_config_json(task.config))
    store = EpisodeStore.create(out, meta, exist_ok=exist_ok)
    all_traj, all_metrics, all_modes = [], [], []
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns) as progress:
        ep_bar = progress.add_task(f"{task_name} episodes", total=episodes)
        for b0 in range(0, episodes, runner.batch):
            traj, metrics, modes = runner.run(keys[b0:b0 + runner.batch], progress=progress)
            for i in range(len(modes)):
                images = episode_images(renderer, traj, i) if renderer is not None else None
                store.append(Episode(
                    follower_qpos=traj["follower_qpos"][i], follower_qvel=traj["follower_qvel"][i],
                    follower_effort=traj["follower_effort"][i], leader_qpos=traj["leader_qpos"][i],
                    env_state=traj["env_state"][i], images=images,
                    labels=task.episode_labels(modes[i]),
                    success=bool(metrics["success"][i])))
            progress.advance(ep_bar, len(modes))
            all_traj.append({k: v for k, v in traj.items() if k in DEMO_TRACES})
            all_metrics.append(metrics), all_modes.append(modes)
    if renderer is not None:
        renderer.close()
    modes = np.concatenate(all_modes)
    metrics = {k: np.concatenate([m[k] for m in all_metrics]) for k in all_metrics[0]}
    summary = success_summary(task, metrics, modes)
    summary["seed"], summary["worlds"] = seed, runner.batch
    (Path(out) / "summary.json").write_text(json.dumps(summary, indent=2))
    if plot:
        traj = {k: np.concatenate([t[k] for t in all_traj]) for k in all_traj[0]}
        summary["plot"] = str(plot_cue(task, traj, modes, Path(out) / f"cue_{task_name}.png"))
    return summary


@dataclasses.dataclass
class Args:
    """Record scripted-teleop demonstrations of a simulated task into an actjax dataset."""

    task: TaskName
    episodes: int = 50
    seed: int = 0
    """Root seed of the episodes, in [0, 2**20) (evaluation episodes use the roots above)."""
    out: Path | None = None
    """Dataset folder (default data/sim/<task>)."""
    batch: int = 64
    """Episodes simulated together."""
    plot: bool = False
    """Save <out>/cue_<task>.png."""
    append: bool = False
    """Add to an existing dataset of the same task."""
    cameras: str = ""
    """Comma-separated cameras to record, e.g. cam_high,cam_left_wrist (of cam_high, cam_low,
    cam_left_wrist); empty: no images."""
    image_size: str = "120x160"
    """HxW of the recorded frames (at most 480x640)."""


def main(argv=None) -> dict:
    a = tyro.cli(Args, args=argv, prog="python -m sim.record")
    out = a.out if a.out is not None else Path("data/sim") / a.task
    summary = record(a.task, a.episodes, a.seed, out, a.batch, a.plot, exist_ok=a.append,
                     cameras=parse_cameras(a.cameras), image_size=parse_image_size(a.image_size))
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    entry_point(main)
