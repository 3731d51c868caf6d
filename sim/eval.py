"""Batched closed-loop evaluation in MJX: `python -m sim.eval --checkpoint RUN`.

One jitted program runs a whole evaluation: `lax.scan` over the control steps of a batch of N
environments (`vmap`ped `task.reset` / `task.step`), carrying the env states, the policy
controller's carry (temporal-ensembling buffer or the current chunk) and the traces it records.
The policy's compiled chunk inference runs inside the scan through `ctrl.step`, which is
batch-native, so the transformer sees all N observations as one batch instead of N vmapped
copies. Success metrics are read from the final states.

Seeds: evaluation episodes never reuse a recording's reset keys. Recording episode keys come from
root seeds below `RECORD_SEED_LIMIT` (2**20); evaluation with `--seed S` draws its keys from the
root seed `EVAL_SEED_OFFSET + S` (2**20 + S). See `eval_keys`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import sim  # noqa: F401  (sets the MJX CPU XLA flag before jax initialises)

import jax
import jax.numpy as jnp
import numpy as np

from sim.report import Rollouts, write_report

# Root seeds of recorded demonstrations stay below this; evaluation roots start at it.
RECORD_SEED_LIMIT = 2**20
EVAL_SEED_OFFSET = RECORD_SEED_LIMIT


def eval_keys(seed: int, n: int) -> jax.Array:
    """Reset keys of evaluation episodes 0..n-1 for `--seed seed` (disjoint from recording's)."""
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    return jax.random.split(jax.random.PRNGKey(EVAL_SEED_OFFSET + seed), n)


class Controller(Protocol):
    """What the scan steps: actjax.policy's controller, or a scripted/constant stand-in in tests."""

    def init(self, batch_size: int) -> Any: ...

    def step(self, params: Any, carry: Any, obs: dict[str, jax.Array]) -> tuple[Any, jax.Array]: ...


# Traces the rollout can record per control step, each (T, N, ...) inside the scan.
TRACE_KEYS = ("action", "qpos", "effort", "force_x")


def build_rollout(task, controller: Controller, n_steps: int, *, obs_keys: Sequence[str] | None = None,
                  record: Sequence[str] = (), force_x_fn: Callable | None = None,
                  progress: Callable[[int], None] | None = None, progress_every: int = 25):
    """The jitted evaluation program `rollout(params, keys) -> (final_state, traces)`.

    `obs_keys` limits what the controller sees to the keys the policy reads (None: everything).
    `record` picks traces from TRACE_KEYS; they come back batch-major, (N, T, ...).
    `force_x_fn(state_batch) -> (N,)` computes the end-effector Fₓ proxy, needed for "force_x".
    `progress(t)` is called from the host every `progress_every` control steps.
    """
    unknown = set(record) - set(TRACE_KEYS)
    if unknown:
        raise ValueError(f"unknown trace(s) {sorted(unknown)}; choose from {TRACE_KEYS}")
    if "force_x" in record and force_x_fn is None:
        raise ValueError("recording 'force_x' needs force_x_fn (the task's wrench proxy)")
    reset = jax.vmap(task.reset)
    step = jax.vmap(task.step)

    def policy_obs(obs):
        return dict(obs) if obs_keys is None else {k: obs[k] for k in obs_keys}

    def rollout(params, keys):
        states = reset(keys)
        carry = controller.init(keys.shape[0])

        def body(c, t):
            states, carry = c
            carry, action = controller.step(params, carry, policy_obs(states.obs))
            action = action.astype(jnp.float32)
            states = step(states, action)
            trace = {}
            if "action" in record:
                trace["action"] = action
            if "qpos" in record:
                trace["qpos"] = states.obs["qpos"]
            if "effort" in record:
                trace["effort"] = states.obs["effort"]
            if "force_x" in record:
                trace["force_x"] = force_x_fn(states)
            if progress is not None:
                jax.lax.cond((t + 1) % progress_every == 0,
                             lambda: jax.debug.callback(progress, t + 1), lambda: None)
            return (states, carry), trace

        (states, _), traces = jax.lax.scan(body, (states, carry), jnp.arange(n_steps))
        return states, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traces)

    return jax.jit(rollout)


class EvalError(ValueError):
    """A checkpoint that cannot be evaluated on the requested task; the message says the fix."""


def resolve_run(checkpoint: str | Path, runs_root: str | Path = "runs") -> Path:
    """A run folder from `--checkpoint`: a path, or "latest" (the newest run under runs/)."""
    if str(checkpoint) == "latest":
        root = Path(runs_root)
        runs = [p for p in root.glob("*") if (p / "checkpoints").is_dir()] if root.is_dir() else []
        if not runs:
            raise EvalError(f"--checkpoint latest: no run folders with checkpoints under {root}/; "
                            "train one first (python -m actjax.train)")
        return max(runs, key=lambda p: (p / "checkpoints").stat().st_mtime)
    path = Path(checkpoint).expanduser()
    if not path.exists():
        raise EvalError(f"checkpoint {path} does not exist; pass a run folder "
                        "(runs/<config>-<timestamp>) or --checkpoint latest")
    return path.resolve()


def check_compatible(config, task_name: str, task) -> None:
    """Refuse checkpoints the state-only simulated task cannot feed, naming the fix."""
    m = config.model
    if m.camera_names:
        raise EvalError(
            f"checkpoint config {config.name!r} reads cameras {list(m.camera_names)}, but sim "
            f"task {task_name!r} is evaluated state-only (no camera rendering in sim.eval). "
            f"Train a state-only config instead, e.g. python -m actjax.train --config "
            f"{task_name}_{config.variant.value}")
    env_dim = task_env_state_dim(task)
    if m.env_state_dim not in (0, env_dim):
        raise EvalError(
            f"checkpoint config {config.name!r} expects env_state of {m.env_state_dim} values but "
            f"task {task_name!r} provides {env_dim}; was it trained on another task's dataset?")
    if m.joint_dim != 7 or m.action_dim != 7:
        raise EvalError(f"checkpoint config {config.name!r} has joint_dim {m.joint_dim} / "
                        f"action_dim {m.action_dim}; the simulated ViperX-300s has 7 joints")


def task_env_state_dim(task) -> int:
    spec = jax.eval_shape(task.reset, jax.random.PRNGKey(0))
    return int(spec.obs["env_state"].shape[-1])


def obs_keys_for(config) -> tuple[str, ...]:
    keys = ["qpos"]
    if config.model.effort_dim:
        keys.append("effort")
    if config.model.env_state_dim:
        keys.append("env_state")
    return tuple(keys)


def infer_task(config, task: str | None) -> str:
    from sim.tasks import TASKS

    if task:
        if task not in TASKS:
            raise EvalError(f"unknown task {task!r}; known tasks: {sorted(TASKS)}")
        return task
    for name in sorted(TASKS, key=len, reverse=True):
        if config.name.startswith(name):
            return name
    raise EvalError(f"cannot tell the task from config name {config.name!r}; pass --task "
                    f"(one of {sorted(TASKS)})")


@dataclasses.dataclass(frozen=True)
class EvalResult:
    rollouts: Rollouts
    seconds_compile: float
    seconds_run: float
    control_steps: int  # N × T


def outcomes(task, states) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(hidden-mode name per episode, success metrics per episode) from the final batched states.

    Every boolean metric whose name starts with "success" is a success metric (plug insertion adds
    its 1-attempt / <=2-attempt ones); an episode that went NaN counts as a failure (base task)."""
    names = np.asarray(task.mode_names)
    modes = names[np.asarray(task.mode_of(states.info))]
    success = {k: np.asarray(v) for k, v in states.metrics.items()
               if k.startswith("success") and np.asarray(v).dtype == bool}
    return modes, success


def mode_label(task, labels: dict) -> str:
    """An episode's hidden-mode name from its dataset labels (stored as index or as name)."""
    if task.mode_key not in labels:
        raise KeyError(f"episode labels {labels} lack the hidden mode {task.mode_key!r}")
    v = labels[task.mode_key]
    return task.mode_names[int(v)] if isinstance(v, int | np.integer) else str(v)


def evaluate_controller(task_name: str, controller: Controller, params, *, episodes: int, seed: int,
                        variant: str, obs_keys=None, n_steps: int | None = None,
                        show_progress: bool = True, task=None, train_seed: int | None = None,
                        extra: dict | None = None) -> EvalResult:
    """Run `episodes` closed-loop episodes of `controller` on `task_name` as one jitted program."""
    from sim import tasks as sim_tasks

    task = task if task is not None else sim_tasks.make(task_name)
    n_steps = int(n_steps or task.episode_steps)
    want_fx = task_name == "foam_stop"
    fx_fn = None
    if want_fx:
        from sim.wrench import ee_force_x

        fx_fn = jax.vmap(lambda s: ee_force_x(task, s))
    bar = _Progress(n_steps, f"{task_name}: {episodes} episodes × {n_steps} steps") \
        if show_progress else None
    fn = build_rollout(task, controller, n_steps, obs_keys=obs_keys,
                       record=("force_x",) if want_fx else (), force_x_fn=fx_fn,
                       progress=bar.update if bar else None)
    keys = eval_keys(seed, episodes)
    t0 = time.perf_counter()
    compiled = fn.lower(params, keys).compile()
    t1 = time.perf_counter()
    if bar:
        bar.start()
    states, traces = jax.block_until_ready(compiled(params, keys))
    t2 = time.perf_counter()
    if bar:
        bar.stop()
    modes, success = outcomes(task, states)
    roll = Rollouts(task_name, variant, modes, success,
                    force_x=np.asarray(traces["force_x"]) if want_fx else None,
                    train_seed=train_seed, eval_seed=seed,
                    extra={"episode_steps": n_steps, **(extra or {})})
    return EvalResult(roll, t1 - t0, t2 - t1, episodes * n_steps)


def evaluate_checkpoint(run_dir: str | Path, *, task: str | None = None, episodes: int = 50,
                        seed: int = 0, show_progress: bool = True, step: int | None = None
                        ) -> EvalResult:
    from actjax.policy import Policy
    from sim import tasks as sim_tasks

    run_dir = resolve_run(run_dir)
    policy = Policy.load(run_dir) if step is None else Policy.load(run_dir, step=step)
    config = policy.config
    task_name = infer_task(config, task)
    task_obj = sim_tasks.make(task_name)
    check_compatible(config, task_name, task_obj)
    return evaluate_controller(task_name, policy.controller(), policy.params, episodes=episodes,
                               seed=seed, variant=config.variant.value,
                               obs_keys=obs_keys_for(config), task=task_obj,
                               show_progress=show_progress, train_seed=config.train.seed,
                               extra={"checkpoint": str(run_dir), "config": config.name})


class _Progress:
    """A rich progress bar fed from inside the scan via jax.debug.callback."""

    def __init__(self, total: int, label: str):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

        self._p = Progress("[bold]{task.description}", BarColumn(), MofNCompleteColumn(),
                           "control steps", TimeElapsedColumn(), transient=False)
        self._total, self._label, self._id = total, label, None

    def start(self):
        self._p.start()
        self._id = self._p.add_task(self._label, total=self._total)

    def update(self, t):
        if self._id is not None:
            self._p.update(self._id, completed=int(t))

    def stop(self):
        if self._id is not None:
            self._p.update(self._id, completed=self._total)
        self._p.stop()


@dataclasses.dataclass
class Args:
    """Evaluate a trained checkpoint on a simulated task; prints the success table."""

    checkpoint: str = "latest"
    """Run folder (runs/<config>-<timestamp>) or "latest" (newest under runs/)."""
    task: str | None = None
    """Task name; default: from the checkpoint's config name (e.g. foam_stop_act_o_tau)."""
    episodes: int = 50
    seed: int = 0
    """Evaluation seed; episode keys come from root seed 2**20 + seed (demos use < 2**20)."""
    out: str | None = None
    """Results folder; default: <run>/eval/<task>-seed<seed>."""
    step: int | None = None
    """Checkpoint step; default: best validation, else latest."""


def main(argv: Sequence[str] | None = None) -> EvalResult:
    import tyro
    from rich.console import Console

    args = tyro.cli(Args, args=argv)
    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    console = Console()
    try:
        res = evaluate_checkpoint(args.checkpoint, task=args.task, episodes=args.episodes,
                                  seed=args.seed, step=args.step)
    except EvalError as e:
        console.print(f"[red]error:[/red] {e}")
        raise SystemExit(2) from None
    roll = res.rollouts
    out = Path(args.out) if args.out else \
        Path(roll.extra["checkpoint"]) / "eval" / f"{roll.task}-seed{args.seed}"
    roll.save(out / f"rollouts-{roll.task}-{roll.variant}.npz")
    demo_fx = None
    if roll.task == "foam_stop":
        demo_fx = demo_force_x_for(roll.extra.get("config"))
    write_report([roll], out, demo_fx=demo_fx, print_tables=True,
                 checkpoint=roll.extra["checkpoint"], eval_seed=args.seed)
    console.print(f"{res.control_steps} control steps: compile {res.seconds_compile:.1f} s, run "
                  f"{res.seconds_run:.1f} s ({res.control_steps / res.seconds_run:.0f} steps/s). "
                  f"Results in {out}/")
    return res


def demo_force_x_for(config_name: str | None):
    """The demonstrations' Fₓ traces per height mode, from the dataset of the checkpoint's config."""
    if not config_name:
        return None
    from actjax.config import CONFIGS

    cfg = CONFIGS.get(config_name)
    if cfg is None or not cfg.data.path or not Path(cfg.data.path).exists():
        return None
    return demo_force_x(cfg.data.path)


def demo_force_x(dataset_path: str | Path) -> dict[str, list[np.ndarray]]:
    from actjax.dataset.store import EpisodeStore
    from sim.wrench import episode_force_x
    from sim import tasks as sim_tasks

    store = EpisodeStore.open(dataset_path)
    out: dict[str, list[np.ndarray]] = {}
    for i in range(len(store)):
        ep = store[i]
        mode = sim_tasks.mode_label("foam_stop", ep.labels)
        out.setdefault(mode, []).append(episode_force_x(ep))
    return out


if __name__ == "__main__":
    main()
