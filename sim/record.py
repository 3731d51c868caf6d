"""Record scripted-teleop demonstrations in MJX and write them to an actjax EpisodeStore.

    python -m sim.record --task foam_stop --episodes 50 [--seed 0] [--out data/sim/foam_stop]
                         [--batch 64] [--plot]

The scripted operator (sim/teleop.py) and the task run batched: `jax.vmap` over episodes and
`jax.lax.scan` over a chunk of control steps, one compiled program per task/batch/chunk, called
chunk after chunk with a progress bar. Every episode stores leader qpos (the operator's command),
follower qpos/qvel/effort as the servos report them, env_state, the hidden mode as labels and the
task's success. `--plot` saves `<out>/cue_<task>.png`: effort and leader-follower discrepancy over
time, mean and spread per hidden mode. `<out>/summary.json` holds the success rates per mode.

`Rollout` is the reusable part (tests and the cue replay use it): `run(keys)` plays the scripted
operator; `run(keys, leader=...)` replays given leader trajectories open loop in the same worlds.
"""

from __future__ import annotations  # noqa: I001  (sim must be imported before jax runs)

import argparse
import dataclasses
import functools
import json
from pathlib import Path

import sim  # noqa: F401  (sets XLA_FLAGS before jax initialises)
import jax
import jax.numpy as jnp
import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from sim.tasks import TASKS, make
from sim.teleop import make_teleop

CHUNK = 25  # control steps per compiled scan call (0.5 s at 50 Hz)
# Root seeds of recordings stay below this; sim.eval draws evaluation episodes from roots >= it,
# so a policy is never evaluated on the worlds it was trained on.
RECORD_SEED_LIMIT = 2**20


class Rollout:
    """Batched, compiled scripted-teleop / replay rollouts of one task (fixed batch size)."""

    def __init__(self, task, teleop=None, batch: int = 16, chunk: int = CHUNK):
        if task.episode_steps % chunk:
            raise ValueError(f"episode of {task.episode_steps} steps is not a multiple of the "
                             f"chunk ({chunk}); pick episode_seconds or chunk to divide evenly")
        self.task, self.teleop = task, make_teleop(task) if teleop is None else teleop
        self.batch, self.chunk = batch, chunk
        self._init = jax.jit(jax.vmap(self._init_one))
        self._chunk = jax.jit(jax.vmap(self._chunk_one, in_axes=(0, 0, 0, None)))

    def _init_one(self, key, noise_key):
        r_task, r_op = jax.random.split(key)
        state = self.task.reset(r_task)
        # a separate key for the sensor noise, so a replay can see fresh noise in the same world
        state = state.replace(info={**state.info, "rng": noise_key})
        return state, self.teleop.init(r_op, state.obs, state.info["start_cmd"])

    def _chunk_one(self, state, ts, given, use_given):
        task = self.task

        def body(carry, given_t):
            s, ts = carry
            cmd, ts = self.teleop.step(s.obs, ts)
            cmd = jnp.where(use_given, given_t, cmd)
            rec = {"leader_qpos": cmd, "follower_qpos": s.obs["qpos"],
                   "follower_qvel": s.obs["qvel"], "follower_effort": s.obs["effort"],
                   "env_state": s.obs["env_state"], "phase": ts.phase,
                   "tcp": task.tcp_pos(s.data), "force": s.metrics.get("force", jnp.float32(0.0))}
            return (task.step(s, cmd), ts), rec

        return jax.lax.scan(body, (state, ts), given)

    def run(self, keys, leader=None, noise_seed: int = 0, progress: Progress | None = None):
        """Roll out len(keys) <= batch episodes. `leader` (N, T, 7): replay it open loop instead of
        the operator. Returns (trajectory dict of (N, T, ...) numpy arrays, final metrics dict,
        hidden modes (N,))."""
        n = len(keys)
        if n > self.batch:
            raise ValueError(f"{n} keys for a Rollout of batch {self.batch}")
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], self.batch - n, 0)])  # pad: one compile
        noise = jax.random.split(jax.random.fold_in(jax.random.key(noise_seed), 7), self.batch)
        state, ts = self._init(keys, noise)
        T = self.task.episode_steps
        if leader is None:
            given, use = jnp.zeros((self.batch, T, 7), jnp.float32), False
        else:
            leader = np.asarray(leader, np.float32)
            if leader.shape != (n, T, 7):
                raise ValueError(f"leader must be ({n}, {T}, 7), got {leader.shape}")
            given = jnp.asarray(np.concatenate([leader, np.repeat(leader[-1:], self.batch - n, 0)]))
            use = True
        recs = []
        task_id = progress.add_task("steps", total=T) if progress is not None else None
        for c0 in range(0, T, self.chunk):
            (state, ts), rec = self._chunk(state, ts, given[:, c0:c0 + self.chunk], use)
            recs.append(jax.device_get(rec))
            if progress is not None:
                progress.advance(task_id, self.chunk)
        if progress is not None:
            progress.remove_task(task_id)
        traj = {k: np.concatenate([r[k] for r in recs], axis=1)[:n] for k in recs[0]}
        metrics = {k: np.asarray(v)[:n] for k, v in state.metrics.items()}
        modes = np.asarray(self.task.mode_of(state.info))[:n]
        return traj, metrics, modes


@functools.lru_cache(maxsize=8)
def get_rollout(task_name: str, batch: int, chunk: int = CHUNK) -> Rollout:
    """Shared compiled rollouts (tests and the CLI reuse one per task and batch size)."""
    return Rollout(make(task_name), batch=batch, chunk=chunk)


def episode_keys(seed: int, n: int):
    return jax.random.split(jax.random.key(seed), n)


def success_summary(task, metrics, modes) -> dict:
    out = {"episodes": int(len(modes)), "success": float(np.mean(metrics["success"])), "per_mode": {}}
    for i, name in enumerate(task.mode_names):
        sel = modes == i
        out["per_mode"][name] = {"episodes": int(sel.sum()),
                                 "success": float(np.mean(metrics["success"][sel])) if sel.any() else None}
    return out


def labels_for(task, mode: int) -> dict:
    return {task.mode_key: int(mode), "mode": task.mode_names[int(mode)]}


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim.robot import JOINT_NAMES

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


def record(task_name: str, episodes: int, seed: int, out: Path, batch: int, plot: bool,
           exist_ok: bool = False) -> dict:
    from actjax.dataset import DatasetMeta, Episode, EpisodeStore

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    rollout = get_rollout(task_name, min(batch, episodes))
    task = rollout.task
    meta = DatasetMeta(fps=1.0 / task.config.ctrl_dt, task=task_name, robot="aloha_solo_mjx",
                       env_state_dim=task.env_state_dim,
                       source="sim.record scripted teleop (MJX); task config "
                              f"{json.dumps(dataclasses.asdict(task.config), default=str)}")
    store = EpisodeStore.create(out, meta, exist_ok=exist_ok)
    keys = episode_keys(seed, episodes)
    all_traj, all_metrics, all_modes = [], [], []
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns) as progress:
        ep_bar = progress.add_task(f"{task_name} episodes", total=episodes)
        for b0 in range(0, episodes, rollout.batch):
            traj, metrics, modes = rollout.run(keys[b0:b0 + rollout.batch], progress=progress)
            for i in range(len(modes)):
                store.append(Episode(
                    follower_qpos=traj["follower_qpos"][i], follower_qvel=traj["follower_qvel"][i],
                    follower_effort=traj["follower_effort"][i], leader_qpos=traj["leader_qpos"][i],
                    env_state=traj["env_state"][i], labels=labels_for(task, modes[i]),
                    success=bool(metrics["success"][i])))
            progress.advance(ep_bar, len(modes))
            all_traj.append(traj), all_metrics.append(metrics), all_modes.append(modes)
    modes = np.concatenate(all_modes)
    metrics = {k: np.concatenate([m[k] for m in all_metrics]) for k in all_metrics[0]}
    summary = success_summary(task, metrics, modes)
    summary["seed"] = seed
    (Path(out) / "summary.json").write_text(json.dumps(summary, indent=2))
    if plot:
        traj = {k: np.concatenate([t[k] for t in all_traj]) for k in all_traj[0]}
        summary["plot"] = str(plot_cue(task, traj, modes, Path(out) / f"cue_{task_name}.png"))
    return summary


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m sim.record", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="dataset folder (default data/sim/<task>)")
    p.add_argument("--batch", type=int, default=64, help="episodes simulated together")
    p.add_argument("--plot", action="store_true", help="save <out>/cue_<task>.png")
    p.add_argument("--append", action="store_true", help="add to an existing dataset of the same task")
    a = p.parse_args(argv)
    if not 0 <= a.seed < RECORD_SEED_LIMIT:
        p.error(f"--seed must be in [0, {RECORD_SEED_LIMIT}); larger root seeds are reserved for "
                "evaluation episodes (sim.eval)")
    if not 0 <= a.seed < 2**20:  # sim.eval draws evaluation episodes from root seeds >= 2**20
        p.error("--seed must be in [0, 2**20) so demos never share reset keys with sim.eval's episodes")
    out = a.out if a.out is not None else Path("data/sim") / a.task
    summary = record(a.task, a.episodes, a.seed, out, a.batch, a.plot, exist_ok=a.append)
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    from actjax import compile_cache

    compile_cache.enable()
    main()
