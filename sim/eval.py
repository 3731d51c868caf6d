"""Batched closed-loop evaluation in MJX: `python -m sim.eval --checkpoint RUN`.

One jitted program runs a whole evaluation (sim.rollout): `lax.scan` over the control steps of a
batch of N environments (`vmap`ped `task.reset` / `task.step`), carrying the env states, the
policy controller's carry (temporal-ensembling buffer or the current chunk) and the traces it
records. The policy's compiled chunk inference runs inside the scan through `ctrl.step`, which is
batch-native, so the transformer sees all N observations as one batch instead of N vmapped
copies. Success metrics are read from the final states.

A policy with cameras runs on sim.rollout's host-stepped mode: each control tick is one jitted
step of the batch, with the frames of its cameras rendered on the host in between
(sim.render.HostRenderer; small N on a CPU). `--video N` writes MP4s of N rollouts per mode
(sim.video), rendered afterwards from the recorded world qpos.

`evaluate_runs(run_dirs, ...)` evaluates many state-only runs of one task in ONE program: runs
of equal model config stacked on a run axis and vmapped (sim.controllers.RunGroups), groups of
other parameter shapes (act / act_tau) on their own worlds in the same scan, so the MJX physics
compiles once for every run of a study task (sim.experiment uses it).

Seeds: evaluation episodes never reuse a recording's reset keys (sim.seeds): `--seed S` draws
them from the root seed 2**20 + S, recordings from roots below 2**20.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import tempfile
import time
from collections.abc import Callable, Hashable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
import tyro
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

import sim  # noqa: F401  (sets the MJX CPU XLA flag before jax initialises)
from actjax.checkpoint import latest_step, read_config
from actjax.cli import entry_point
from actjax.policy import Policy
from sim import tasks as sim_tasks
from sim.controllers import Controller, RunGroups, policy_controller
from sim.render import HostRenderer, parse_cameras, parse_image_size
from sim.report import EvalOutcomes, FailureCauses, write_report
from sim.rollout import Rollout, pick_traces
from sim.runs import EvalError, check_run, load_checked, load_policy
from sim.seeds import check_eval_seed, eval_keys
from sim.sweep import runtime_config
from sim.video import VIDEO_CAMERAS, VIDEO_SIZE, write_rollout_videos
from sim.wrench import demo_force_x, ee_force_x


@dataclasses.dataclass(frozen=True)
class EvalResult:
    outcomes: EvalOutcomes
    seconds_compile: float
    seconds_run: float
    control_steps: int  # N × T
    traces: dict[str, np.ndarray]  # what `record` asked for, (N, T, ...)
    # the episodes' per-world model fields (object placement, info["model_fields"]), (N, ...)
    model_fields: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def steps_per_second(self) -> float:
        return self.control_steps / self.seconds_run


def outcomes(task, states) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(hidden-mode name per episode, success metrics, final metrics) from the final batched
    states, each metric (N,).

    Every boolean metric whose name starts with "success" is a success metric (plug insertion
    adds its 1-attempt / <=2-attempt ones); an episode that went NaN fails them all (base task).
    Every other metric with one value per episode is a final metric (EvalOutcomes.final: Foam
    Stop's force, max_compression, tcp_speed, ..., and the base task's "nan")."""
    modes = np.asarray(task.mode_names)[np.asarray(task.mode_of(states.info))]
    metrics = {k: np.asarray(v) for k, v in states.metrics.items()}
    success = {k: v for k, v in metrics.items() if k.startswith("success") and v.dtype == bool}
    final = {k: v for k, v in metrics.items() if k not in success and v.shape == modes.shape}
    return modes, success, final


class _ProgressRelay:
    """The progress callback compiled into an evaluation program: it feeds the bar of whichever
    call is running the program (a cached program outlives the bar of the call that compiled it).
    `offset`: control steps already done by earlier calls of the same evaluation."""

    def __init__(self):
        self.bar: _Progress | None = None
        self.offset = 0

    def __call__(self, t):
        if self.bar is not None:
            self.bar.update(self.offset + t)


@dataclasses.dataclass(frozen=True)
class _Program:
    compiled: Any
    progress: _ProgressRelay


class ProgramCache:
    """Compiled evaluation programs by signature (program key, task, N, traces, ...).

    The policy's params and norm stats are arguments of the program, so every checkpoint of one
    config (seeds, datasets) evaluates with one compile. Pass one cache to the evaluate_* calls
    that should share compiles (sim.experiment does for its whole run)."""

    def __init__(self):
        self._programs: dict[Hashable, _Program] = {}

    def get_or_build(self, key: Hashable, build: Callable[[], _Program]) -> _Program:
        if key not in self._programs:
            self._programs[key] = build()
        return self._programs[key]


def evaluate_controller(task, controller: Controller, params, *, episodes: int, seed: int,
                        variant: str, obs_keys=None, record: Sequence[str] = (),
                        n_steps: int | None = None, show_progress: bool = True,
                        train_seed: int | None = None, extra: dict | None = None,
                        programs: ProgramCache | None = None, program_key: Hashable = None,
                        force_x: bool | None = None, renderer=None) -> EvalResult:
    """Run `episodes` closed-loop episodes of `controller` on `task` as one jitted program.

    `task` is a sim task object or a registered name. `record` names traces (sim.rollout.TRACES).
    With `programs` and a `program_key` (hashable, naming the controller: equal keys must mean
    equivalent controllers), a later call with the same key and argument shapes reuses the
    compilation. `force_x`: record the end-effector Fₓ proxy trace (default: for the tasks that
    report the force equilibrium, Foam Stop). `renderer` (sim.render.HostRenderer): the controller
    sees its frames as obs["images"], stepped from the host (Rollout.host_program)."""
    task = sim_tasks.make(task) if isinstance(task, str) else task
    n_steps = int(n_steps or task.episode_steps)
    record = tuple(record)
    if force_x is None:
        force_x = task.reports_force_equilibrium
    if force_x:  # computed from the observed qpos/effort after the scan, like the demos'
        record += tuple(k for k in ("qpos", "effort") if k not in record)
    keys = eval_keys(seed, episodes)
    bar = _Progress(n_steps, f"{task.name}: {episodes} episodes") if show_progress else None

    def build() -> _Program:
        relay = _ProgressRelay()
        rollout = Rollout(task, controller, traces=pick_traces(record), obs_keys=obs_keys,
                          progress=relay, renderer=renderer)
        if renderer is not None:  # compiled on its first call (jit), stepped from the host
            return _Program(rollout.host_program(n_steps), relay)
        if bar:
            bar.status(f"compiling the evaluation program ({task.name}, N={episodes}; "
                       "takes a minute or more on a small CPU) ...")
        return _Program(rollout.program(n_steps).lower(params, keys).compile(), relay)

    t0 = time.perf_counter()
    if programs is not None and program_key is not None:
        cams = None if renderer is None else (renderer.cameras, renderer.image_size)
        program = programs.get_or_build((program_key, task.name, task.config, n_steps, record,
                                         tuple(obs_keys or ()), episodes, cams), build)
    else:
        program = build()
    t1 = time.perf_counter()
    program.progress.bar = bar
    try:
        if bar:
            bar.start()
        states, traces = jax.block_until_ready(program.compiled(params, keys))
    finally:
        if bar:
            bar.stop()
        program.progress.bar = None
    t2 = time.perf_counter()
    modes, success, final = outcomes(task, states)
    traces = {k: np.asarray(v) for k, v in traces.items()}
    if force_x:
        traces["force_x"] = ee_force_x(traces["qpos"], traces["effort"])
    result = EvalOutcomes(task.name, variant, modes, success, force_x=traces.get("force_x"),
                          train_seed=train_seed, eval_seed=seed,
                          extra={"episode_steps": n_steps, **(extra or {})}, final=final)
    fields = {k: np.asarray(v) for k, v in (states.info.get("model_fields") or {}).items()}
    return EvalResult(result, t1 - t0, t2 - t1, episodes * n_steps, traces, fields)


def evaluate_checkpoint(run_dir: str | Path, *, task: str | None = None, episodes: int = 50,
                        seed: int = 0, show_progress: bool = True, step: int | None = None,
                        record: Sequence[str] = (), programs: ProgramCache | None = None,
                        runtime_set: Sequence[str] = ()) -> EvalResult:
    """Evaluate a training run's checkpoint (normalisation from the checkpoint) on its sim task;
    with `programs`, checkpoints of the same config share one compiled program. `runtime_set`:
    FIELD=VALUE settings of the policy runtime (--runtime-set, sim.sweep.runtime_config), e.g.
    temporal_ensemble=false n_action_steps=10, in place of the checkpoint's own."""
    policy, task_obj, run_dir = load_checked(run_dir, task, step)
    config = runtime_config(policy.config, runtime_set)
    ctrl, params = policy_controller(policy, config.runtime)
    renderer = None
    if config.model.camera_names:
        renderer = HostRenderer(task_obj, config.model.camera_names, config.model.image_size)
    return evaluate_controller(task_obj, ctrl, params, episodes=episodes, seed=seed,
                               variant=config.variant.value, obs_keys=config.model.obs_keys(),
                               record=record, show_progress=show_progress,
                               train_seed=config.train.seed, programs=programs,
                               renderer=renderer,
                               program_key=("policy", config.model, config.variant, ctrl.chunk,
                                            ctrl.temporal_ensemble, ctrl.ensemble_k,
                                            ctrl.n_action_steps),
                               extra=run_provenance(run_dir, policy, ctrl))


def run_provenance(run_dir: Path, policy: Policy, ctrl) -> dict:
    """What a rollout file says of the run it evaluated: the folder, config, dataset, the
    checkpoint step the policy was loaded from (its `.step`: the step restore() read, which may
    be an older one than best.json names where that one is damaged), the run's newest step and
    how controller `ctrl` played the chunks (a --runtime-set may have changed it)."""
    config = policy.config
    return {"checkpoint": str(run_dir), "config": config.name, "dataset": config.data.path or "",
            "step": policy.step, "trained_steps": latest_step(run_dir),
            "runtime": runtime_label(ctrl)}


def runtime_label(ctrl) -> str:
    """How a policy controller turns chunks into actions, in --runtime-set's words."""
    if ctrl.temporal_ensemble:
        return f"temporal_ensemble=true ensemble_k={ctrl.ensemble_k:g}"
    return f"temporal_ensemble=false n_action_steps={ctrl.n_action_steps}"


# The most worlds one call of an evaluation program steps: on the CPU, XLA:CPU hangs in MJX at
# batch >= 1024 and batch <= 64 never did (bench/RESULTS.md); on an H100 4096 Foam Stop worlds ran
# in 4 s. More episodes run as several calls of the same compiled program.
MAX_WORLDS = {"cpu": 64}
MAX_WORLDS_ACCELERATOR = 4096


def default_max_worlds() -> int:
    return MAX_WORLDS.get(jax.default_backend(), MAX_WORLDS_ACCELERATOR)


def _policy_group_key(config, ctrl) -> Hashable:
    """Runs with equal keys share one vmapped controller: same model (so parameter shapes) and
    controller settings. The variant is not in it: the target (leader or follower) only changed
    the training data, so act and act_o (act_tau and act_o_tau) act through the same code."""
    return (config.model, ctrl.chunk, ctrl.temporal_ensemble, ctrl.ensemble_k, ctrl.n_action_steps)


def _pieces(episodes: int, n_runs: int, max_worlds: int) -> tuple[int, int]:
    """(calls, episodes per run per call): as few calls as `max_worlds` allows, padded evenly."""
    per_call = max(1, min(episodes, max_worlds // n_runs))
    calls = -(-episodes // per_call)
    return calls, -(-episodes // calls)


def evaluate_runs(run_dirs: Sequence[str | Path], *, task=None, episodes: int = 50, seed: int = 0,
                  record: Sequence[str] = (), show_progress: bool = True, step: int | None = None,
                  programs: ProgramCache | None = None, max_worlds: int | None = None,
                  force_x: bool | None = None, runtime_set: Sequence[str] = ()
                  ) -> list[EvalResult]:
    """Evaluate the checkpoints of several training runs of one task in ONE compiled program.

    Every run plays the same `episodes` worlds (reset keys from `seed`, as `evaluate_checkpoint`
    gives one run alone). Runs of the same model config (seeds; act with act_o, act_tau with
    act_o_tau) are stacked on a run axis and step vmapped (sim.controllers.RunGroups); groups of
    other parameter shapes ride in the same program on their own worlds, so the MJX physics
    compiles once for all of them. The params are arguments: with `programs`, runs of the same
    configs (other seeds, a later chunk's runs) reuse the compile. `task`: a registered name, a
    task object (e.g. with swept physics) or None (the runs' own). More worlds than `max_worlds`
    (default: `default_max_worlds()`) run as several calls of the program. `runtime_set`:
    FIELD=VALUE settings of the policy runtime applied to every run's own (evaluate_checkpoint).
    Returns one EvalResult per run, in order; the compile and run seconds are the whole
    program's."""
    run_dirs = list(run_dirs)
    if not run_dirs:
        raise EvalError("evaluate_runs needs at least one run folder")
    if episodes < 1:
        raise EvalError(f"episodes must be >= 1 (got {episodes})")
    given = task if isinstance(task, str) or task is None else task.name
    checked = [check_run(r, given, step) for r in run_dirs]
    names = sorted({name for _, name in checked})
    if len(names) > 1:
        raise EvalError(f"the runs belong to several tasks ({', '.join(names)}); evaluate each "
                        "task's runs on their own")
    task = sim_tasks.make(names[0]) if isinstance(task, str) or task is None else task
    policies = [load_policy(d, step) for d, _ in checked]
    runtimes = [runtime_config(p.config, runtime_set).runtime for p in policies]
    with_cameras = [str(d) for (d, _), p in zip(checked, policies, strict=True)
                    if p.config.model.camera_names]
    if with_cameras:
        raise EvalError(f"runs {with_cameras} read cameras, whose frames render on the host one "
                        "run at a time; evaluate them with evaluate_checkpoint (python -m sim.eval)")
    n_steps = int(task.episode_steps)
    record = tuple(record)
    if force_x is None:
        force_x = task.reports_force_equilibrium
    if force_x:  # computed from the observed qpos/effort after the scan, like the demos'
        record += tuple(k for k in ("qpos", "effort") if k not in record)

    groups: dict[Hashable, list[int]] = {}
    group_of: dict[int, Hashable] = {}
    ctrls, params = {}, {}
    for i, policy in enumerate(policies):
        ctrl, p = policy_controller(policy, runtimes[i])
        key = _policy_group_key(policy.config, ctrl)
        groups.setdefault(key, []).append(i)
        group_of[i] = key
        ctrls.setdefault(key, ctrl)
        params[i] = p
    # groups in a fixed order (not the runs'): the same runs in any order reuse one program
    groups = dict(sorted(groups.items(), key=lambda kv: repr(kv[0])))
    layout = [i for members in groups.values() for i in members]  # world block b is run layout[b]
    stacked = [jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                            *[params[i] for i in members]) for members in groups.values()]
    n_runs = len(layout)
    calls, per_call = _pieces(episodes, n_runs, max_worlds or default_max_worlds())
    keys = np.asarray(eval_keys(seed, episodes))
    keys = np.concatenate([keys, np.repeat(keys[-1:], calls * per_call - episodes, 0)])
    obs_keys = tuple(dict.fromkeys(k for p in policies for k in p.config.model.obs_keys()))
    controller = RunGroups([ctrls[k] for k in groups], [len(m) for m in groups.values()], per_call)

    def call_keys(c: int):
        return np.tile(keys[c * per_call:(c + 1) * per_call], (n_runs, 1))

    def build() -> _Program:
        relay = _ProgressRelay()
        rollout = Rollout(task, controller, traces=pick_traces(record), obs_keys=obs_keys,
                          progress=relay)

        def evaluation_program(params, keys):  # named: compile logs and counts find it by name
            return rollout.episode(params, keys, n_steps)

        if show_progress:
            Console(stderr=True).print(
                f"compiling the evaluation program ({task.name}: {n_runs} runs in {len(groups)} "
                f"group(s), {controller.batch_size} worlds a call) ...")
        return _Program(jax.jit(evaluation_program).lower(stacked, call_keys(0)).compile(), relay)

    t0 = time.perf_counter()
    key = ("runs", tuple((k, len(m)) for k, m in groups.items()), task.name, task.config, n_steps,
           record, per_call, obs_keys)
    program = programs.get_or_build(key, build) if programs is not None else build()
    t1 = time.perf_counter()
    bar = (_Progress(n_steps * calls, f"{task.name}: {n_runs} runs x {episodes} episodes")
           if show_progress else None)
    got = []
    program.progress.bar = bar
    try:
        if bar:
            bar.start()
        for c in range(calls):
            program.progress.offset = c * n_steps
            states, traces = jax.block_until_ready(program.compiled(stacked, call_keys(c)))
            modes, success, final = outcomes(task, states)
            fields = {k: np.asarray(v) for k, v in (states.info.get("model_fields") or {}).items()}
            got.append((modes, success, {k: np.asarray(v) for k, v in traces.items()}, fields,
                        final))
    finally:
        if bar:
            bar.stop()
        program.progress.bar, program.progress.offset = None, 0
    t2 = time.perf_counter()

    def per_run(arrays):
        """(calls of (n_runs * per_call, ...)) -> (n_runs, episodes, ...) in layout order."""
        runs = np.concatenate([a.reshape((n_runs, per_call, *a.shape[1:])) for a in arrays], axis=1)
        return runs[:, :episodes]

    modes = per_run([g[0] for g in got])
    success = {k: per_run([g[1][k] for g in got]) for k in got[0][1]}
    traces = {k: per_run([g[2][k] for g in got]) for k in got[0][2]}
    fields = {k: per_run([g[3][k] for g in got]) for k in got[0][3]}
    final = {k: per_run([g[4][k] for g in got]) for k in got[0][4]}
    results: list[EvalResult | None] = [None] * n_runs
    for b, i in enumerate(layout):
        policy, (run_dir, _) = policies[i], checked[i]
        run_traces = {k: v[b] for k, v in traces.items()}
        if force_x:
            run_traces["force_x"] = ee_force_x(run_traces["qpos"], run_traces["effort"])
        config = policy.config
        roll = EvalOutcomes(task.name, config.variant.value, modes[b],
                            {k: v[b] for k, v in success.items()},
                            force_x=run_traces.get("force_x"), train_seed=config.train.seed,
                            eval_seed=seed,
                            extra={"episode_steps": n_steps,
                                   **run_provenance(run_dir, policy, ctrls[group_of[i]])},
                            final={k: v[b] for k, v in final.items()})
        results[i] = EvalResult(roll, t1 - t0, t2 - t1, episodes * n_steps, run_traces,
                                {k: v[b] for k, v in fields.items()})
    return results


class _Progress:
    """A rich progress bar fed from inside the scan via jax.debug.callback."""

    def __init__(self, total: int, label: str):
        self._console = Console(stderr=True)
        self._p = Progress("[bold]{task.description}", BarColumn(), MofNCompleteColumn(),
                           "control steps", TimeElapsedColumn(), console=self._console)
        self._total, self._label, self._id = total, label, None

    def status(self, text: str):
        self._console.print(text)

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
    """Results folder; default: a new <run>/eval/<task>-seed<seed>-<N>ep-<time> per evaluation."""
    overwrite: bool = False
    """Replace the results already in --out."""
    step: int | None = None
    """Checkpoint step; default: best validation, else latest."""
    video: int = 0
    """Write <out>/video-*.mp4: this many rollouts per hidden mode (cameras side by side, the
    contact force under them; rendered on the host, about 0.1-0.2 s per frame on a CPU)."""
    video_cameras: str = ",".join(VIDEO_CAMERAS)
    video_size: str = "x".join(map(str, VIDEO_SIZE))
    runtime_set: tuple[str, ...] = ()
    """FIELD=VALUE settings of the policy runtime (actjax.config.RuntimeConfig) in place of the
    checkpoint's, e.g. temporal_ensemble=false n_action_steps=10 (chunk execution, re-query every
    10 steps) or ensemble_k=0.1."""


RESULT_FILES = ("success.json", "results.md")  # write_report's: a folder holding them has results


def _writable(folder: Path) -> bool:
    """Create `folder` and prove a file can be written in it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{time.time_ns()}"
        probe.write_bytes(b"")
        probe.unlink()
        return True
    except OSError:
        return False


def output_dir(args: Args, run_dir: Path, task: str) -> Path:
    """Where this evaluation's results go, checked before anything runs.

    Default: a new folder per evaluation under the run (so a smoke test never replaces an earlier
    evaluation), or under ./eval/<run>/ when the run folder is read-only. `--out` holding earlier
    results is refused without `--overwrite`."""
    if args.out is not None:
        out = Path(args.out)
        held = [f for f in RESULT_FILES if (out / f).exists()]
        if held and not args.overwrite:
            raise EvalError(f"--out {out} already holds an evaluation ({', '.join(held)}); pass "
                            "--overwrite to replace it, or another --out")
        if not _writable(out):
            raise EvalError(f"--out {out} is not writable; pass --out a writable folder")
        return out
    stamp = time.strftime("%Y%m%d-%H%M%S")
    leaf = f"{task}-seed{args.seed}-{args.episodes}ep-{stamp}"
    for root in (run_dir / "eval", Path("eval") / run_dir.name):
        out = root / leaf
        n = 1
        while out.exists():  # two evaluations in one second
            n += 1
            out = root / f"{leaf}-{n}"
        if _writable(out):
            if root != run_dir / "eval":
                print(f"note: {run_dir} is read-only; results go to {out}/", file=sys.stderr)
            return out
    raise EvalError(f"neither {run_dir}/eval nor ./eval is writable; pass --out a writable folder")


def main(argv: Sequence[str] | None = None) -> EvalResult:
    args = tyro.cli(Args, args=argv)
    if args.episodes < 1:
        raise EvalError(f"--episodes must be >= 1 (got {args.episodes})")
    check_eval_seed(args.seed)
    video_settings = (parse_cameras(args.video_cameras), parse_image_size(args.video_size))
    console = Console()
    # Everything that can refuse this evaluation does so before it runs.
    run_dir, task = check_run(args.checkpoint, args.task, args.step)
    runtime_config(read_config(run_dir, args.step), args.runtime_set)
    out = output_dir(args, run_dir, task)
    try:
        res = evaluate_checkpoint(run_dir, task=task, episodes=args.episodes, seed=args.seed,
                                  step=args.step, runtime_set=args.runtime_set,
                                  record=("sim_qpos", "force") if args.video else ())
    except BaseException:
        with contextlib.suppress(OSError):
            out.rmdir()  # only if still empty: nothing ran to fill it
        raise
    roll = res.outcomes
    demo_fx = None
    dataset = roll.extra.get("dataset")
    if sim_tasks.TASKS[roll.task].reports_force_equilibrium and dataset and Path(dataset).exists():
        demo_fx = demo_force_x(dataset)  # the checkpoint's own training demonstrations
    task_obj = sim_tasks.make(roll.task)  # the config the checkpoint was evaluated with
    out = _save_results(roll, out, demo_fx, args.seed, task_obj.failure_causes)
    if args.video:
        for path in write_rollout_videos(task_obj, res, out, args.video, *video_settings):
            console.print(f"video: {path}")
    console.print(f"{res.control_steps} control steps: compile {res.seconds_compile:.1f} s, run "
                  f"{res.seconds_run:.1f} s ({res.control_steps / res.seconds_run:.0f} steps/s). "
                  f"Checkpoint step {roll.extra['step']}; results in {out}/")
    return res


def _save_results(roll: EvalOutcomes, out: Path, demo_fx, eval_seed: int,
                  failure_causes: FailureCauses) -> Path:
    """Outcomes and report into `out`; if that fails after all, into a temporary folder."""
    def write(folder: Path) -> None:
        roll.save(folder / f"rollouts-{roll.task}-{roll.variant}.npz")
        write_report([roll], folder, demo_fx=demo_fx, print_tables=True,
                     failure_causes={roll.task: failure_causes},
                     checkpoint=roll.extra["checkpoint"], eval_seed=eval_seed)

    try:
        write(out)
        return out
    except OSError as e:  # the evaluation has run: keep it whatever happened to `out`
        rescue = Path(tempfile.mkdtemp(prefix=f"sim-eval-{roll.task}-"))
        write(rescue)
        raise EvalError(f"could not write the results to {out} ({e}); they are saved in {rescue}/ "
                        "instead: move them where you want them") from None


if __name__ == "__main__":
    entry_point(main)
