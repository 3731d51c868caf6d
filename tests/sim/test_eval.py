"""sim.eval: the batched closed-loop evaluation program.

MJX compiles cost 15-40 s each here (more under load), so the scoring checks compile nothing of
their own: the session's compiled demo rollout of each task (conftest `demos`, sim.rollout's
Rollout as sim.eval steps it) scores the scripted teleoperator, the replay of its leader commands
and a constant-action (broken) policy in the same worlds. sim.eval itself compiles once here: a
tiny policy on foam_stop, whose in-scan temporal ensembling is checked against the runtime.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import BATCH

import sim  # noqa: F401  (XLA flag before jax initialises)
from actjax.checkpoint import read_config
from sim import eval as sim_eval
from sim.report import EvalOutcomes
from sim.rollout import pick_traces
from sim.runs import EvalError, check_compatible, infer_task, resolve_run
from sim.seeds import EVAL_SEED_OFFSET, RECORD_SEED_LIMIT, SeedError, eval_keys, record_keys
from sim.tasks import TASKS
from sim.wrench import ee_force_x

P = 3  # policy-in-the-loop episodes (foam_stop)
HOME = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.0], np.float32)  # arm folded up, clear of objects
TRACED = ("action", "qpos", "effort", "env_state")


@dataclasses.dataclass
class TaskRuns:
    teleop_success: np.ndarray  # (BATCH,): the session's scripted demos
    replay_success: np.ndarray  # (BATCH,)
    constant_success: np.ndarray  # (BATCH,)
    metric_names: list[str]
    constant_traj: dict  # (BATCH, T, ...)


def _tiny_config(cameras=()):
    from actjax.config import state_only

    cfg = state_only("foam_stop", "act_o_tau", env_state_dim=3,
                     model=dict(hidden_dim=32, ff_dim=64, n_heads=2, n_encoder_layers=1,
                                n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=8,
                                chunk=8, dropout=0.0, image_size=(64, 64)),
                     runtime=dict(temporal_ensemble=True, ensemble_k=0.01))
    if cameras:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, camera_names=cameras))
    return cfg


def _near_home_stats(cfg):
    """Stats that keep a random policy's actions within ~0.05 rad of the folded-up pose."""
    from actjax.normalize import NormStats

    z, o = np.zeros(7), np.ones(7)
    return NormStats({"qpos": (HOME, o), "effort": (z, o * 5), "env_state": (np.zeros(3), np.ones(3)),
                      "action": (HOME, o * 0.05)})


def _save_run(tmp_path, cfg, stats, name="run", random=True, steps=(1,), best=None):
    """A run folder with a checkpoint at each of `steps` (the same params), `best` the step its
    best.json names (None: none); random init, or zeros (cheap for big camera models)."""
    from flax import nnx

    from actjax import checkpoint
    from actjax.model import ACT, abstract_model

    run = tmp_path / name
    if random:
        params = nnx.to_pure_dict(nnx.state(ACT(cfg.model, rngs=nnx.Rngs(0))))
    else:
        params = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype),
                              nnx.to_pure_dict(abstract_model(cfg.model)[1]))
    mgr = checkpoint.make_manager(run)
    for step in steps:
        checkpoint.save(mgr, step, params=params, train_state={"step": np.int32(step)},
                        assets=checkpoint.make_assets(cfg, stats))
    mgr.close()
    if best is not None:
        checkpoint.write_best(run, best, 0.5)
    return run


def _success(metrics) -> dict[str, np.ndarray]:
    """The success metrics of final metrics, as sim.eval.outcomes picks them."""
    return {k: v for k, v in metrics.items() if k.startswith("success") and v.dtype == bool}


@pytest.fixture(scope="session")
def task_runs(demos):
    """name -> TaskRuns: the session's compiled demo rollout of the task (conftest `demos`) plays
    its scripted teleoperator, then in the same worlds (same reset keys and sensor noise) the
    replay of its leader commands and a constant action: no compile of its own."""
    cache: dict[str, TaskRuns] = {}

    def get(name: str) -> TaskRuns:
        if name not in cache:
            d = demos(name)
            ro, keys, leader = d["rollout"], d["keys"], d["traj"]["leader_qpos"]
            _, replayed, _ = ro.run(keys, leader=leader)
            constant_traj, constant, _ = ro.run(keys, leader=np.broadcast_to(HOME, leader.shape))
            cache[name] = TaskRuns(_success(d["metrics"])["success"], _success(replayed)["success"],
                                   _success(constant)["success"], sorted(_success(d["metrics"])),
                                   constant_traj)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def tiny_programs():
    """The compiled sim.eval programs of the tiny foam_stop policy: one compile for its tests."""
    return sim_eval.ProgramCache()


@pytest.fixture(scope="session")
def policy_eval(tmp_path_factory, tiny_programs):
    """A random tiny act_o_tau policy evaluated on foam_stop by sim.eval (P episodes, traced)."""
    cfg = _tiny_config()
    run = _save_run(tmp_path_factory.mktemp("policy"), cfg, _near_home_stats(cfg))
    result = sim_eval.evaluate_checkpoint(run, task="foam_stop", episodes=P, record=TRACED,
                                          show_progress=False, programs=tiny_programs)
    return run, {k: np.asarray(v) for k, v in result.traces.items()}, result.outcomes


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TASKS))
def test_constant_action_scores_zero(task_runs, name):
    runs = task_runs(name)
    assert runs.constant_success.sum() == 0, f"{name}: a constant action succeeded"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TASKS))
def test_teleop_replay_scores_like_teleop(task_runs, name):
    runs = task_runs(name)
    k_tel, k_rep, n = int(runs.teleop_success.sum()), int(runs.replay_success.sum()), BATCH
    # the scripted teleoperator succeeds >= 95 % (issue 4); with n episodes allow one failure
    assert k_tel >= n - 1, f"{name}: teleop succeeded in only {k_tel}/{n} episodes"
    # same reset keys + deterministic physics: replaying its commands reproduces its episodes
    assert abs(k_rep - k_tel) <= 1, f"{name}: replay {k_rep}/{n} vs teleop {k_tel}/{n}"
    if name == "plug_insert":
        assert {"success_1attempt", "success_2attempt"} <= set(runs.metric_names)


def test_eval_seeds_are_disjoint_from_recording(tmp_path):
    from sim.record import main as record_main

    assert EVAL_SEED_OFFSET >= RECORD_SEED_LIMIT
    ev = np.asarray(eval_keys(0, 64))
    np.testing.assert_array_equal(np.asarray(eval_keys(0, 64)), ev)  # reproducible
    assert not np.array_equal(np.asarray(eval_keys(1, 64)), ev)
    rec = np.concatenate([np.asarray(jax.random.key_data(record_keys(s, 64))) for s in (0, 1, 2)])
    assert not {tuple(k) for k in rec} & {tuple(k) for k in ev}
    with pytest.raises(SeedError, match="seed"):
        eval_keys(-1, 4)
    with pytest.raises(SeedError, match=r"2\*\*20"):  # sim.record refuses evaluation's root seeds
        record_main(["--task", "foam_stop", "--seed", str(2**20), "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------------ policy in the loop
def _reference_ensemble(chunks: np.ndarray, k: float) -> np.ndarray:
    """ACT's temporal ensembling as in the original implementation (all_time_actions buffer).

    chunks: (T, B, chunk, A) predictions made at each step. Weight exp(-k*i), i = 0 oldest."""
    T, B, K, A = chunks.shape
    buf = np.zeros((T, T + K, B, A))
    have = np.zeros((T, T + K), bool)
    out = np.zeros((T, B, A))
    for t in range(T):
        buf[t, t:t + K] = np.moveaxis(chunks[t], 1, 0)
        have[t, t:t + K] = True
        cand = buf[have[:, t], t]  # oldest first
        w = np.exp(-k * np.arange(len(cand)))
        w /= w.sum()
        out[t] = (w[:, None, None] * cand).sum(0)
    return out


@pytest.mark.slow
def test_in_scan_temporal_ensembling_equals_runtime(policy_eval):
    """The policy's actions inside the evaluation scan equal ACT's temporal ensembling computed
    by the runtime (Policy.load + infer_chunk, outside any scan) on the same observations."""
    from actjax.policy import Policy

    run, tr, _ = policy_eval
    T = tr["action"].shape[1]
    runtime = Policy.load(run)
    chunks = np.stack([runtime.infer_chunk({k: tr[k][:, t] for k in runtime.config.model.obs_keys()})
                       for t in range(T)])
    want = np.moveaxis(_reference_ensemble(chunks, runtime.config.runtime.ensemble_k), 0, 1)
    np.testing.assert_allclose(tr["action"], want, atol=2e-5, rtol=1e-5)
    # ensembling really averages: later actions differ from the newest chunk's first entry
    assert np.abs(tr["action"][:, 5] - chunks[5][:, 0]).max() > 1e-6


@pytest.mark.slow
def test_runtime_set_plays_the_chunks_open_loop(policy_eval, tiny_programs):
    """--runtime-set temporal_ensemble=false n_action_steps=3: the policy is queried at steps
    0, 3, 6, ... and plays each chunk's first three actions open loop, whatever the checkpoint's
    runtime (temporal ensembling) says; the rollouts say how they were played."""
    from actjax.policy import Policy

    run, *_ = policy_eval
    result = sim_eval.evaluate_checkpoint(run, task="foam_stop", episodes=P, record=TRACED,
                                          show_progress=False, programs=tiny_programs,
                                          runtime_set=("temporal_ensemble=false", "n_action_steps=3"))
    tr = {k: np.asarray(v) for k, v in result.traces.items()}
    runtime = Policy.load(run)
    T, steps = tr["action"].shape[1], 3
    for query in range(0, T, steps):
        chunk = runtime.infer_chunk({k: tr[k][:, query] for k in runtime.config.model.obs_keys()})
        played = tr["action"][:, query:query + steps]
        np.testing.assert_allclose(played, chunk[:, :played.shape[1]], atol=2e-5, rtol=1e-5)
    assert result.outcomes.extra["runtime"] == "temporal_ensemble=false n_action_steps=3"


@pytest.mark.slow
def test_the_rollouts_name_the_step_loaded_past_a_damaged_best(tmp_path, tiny_programs):
    """best.json names step 2, whose folder is there but whose params are gone: the evaluation
    warns, runs step 1, and its rollouts say step 1 (they said 2: sim.runs re-derived the step
    from best.json and the folders present)."""
    cfg = _tiny_config()
    run = _save_run(tmp_path, cfg, _near_home_stats(cfg), steps=(1, 2), best=2)
    shutil.rmtree(run / "checkpoints" / "2" / "params")
    with pytest.warns(UserWarning, match=r"step 2.*fell back to step 1"):
        result = sim_eval.evaluate_checkpoint(run, task="foam_stop", episodes=P, record=TRACED,
                                              show_progress=False, programs=tiny_programs)
    assert (result.outcomes.extra["step"], result.outcomes.extra["trained_steps"]) == (1, 2)


# Foam Stop's metrics besides "success" (FoamStop.task_metrics) and the base task's "nan"
FOAM_FINAL = ["compression", "force", "in_contact", "max_compression", "nan", "pushed_through",
              "tcp_speed"]


@pytest.mark.slow
def test_evaluation_keeps_the_final_task_metrics(policy_eval):
    """Every other scalar metric at the episode's end, one value per episode, and from them the
    task's failure causes: each failed episode under exactly one."""
    *_, roll = policy_eval
    assert sorted(roll.final) == FOAM_FINAL
    assert all(v.shape == (P,) for v in roll.final.values())
    assert roll.final["in_contact"].dtype == bool and roll.final["force"].dtype == np.float32
    causes = TASKS["foam_stop"]().failure_causes(roll.final, roll.success["success"])
    np.testing.assert_array_equal(sum(v.astype(int) for v in causes.values()),
                                  ~roll.success["success"])


@pytest.mark.slow
def test_foam_force_proxy_sees_the_contact(demos, task_runs):
    """Fₓ in the TCP frame (tool axis) is positive when pressing the foam, in every episode, and
    well above the same arm held still in free space. (Not ~0 there: the motor model's joint
    friction holds part of the weight, so a still arm reads the friction band; after rising to
    HOME it reads -11.5 N in every episode. sim.eval compares like with like: policy and demo Fₓ
    both at rest on the foam after a descent.)"""
    tel, const = demos("foam_stop")["traj"], task_runs("foam_stop").constant_traj
    fx_tel = ee_force_x(tel["follower_qpos"], tel["follower_effort"])[:, -50:].mean(1)
    fx_const = ee_force_x(const["follower_qpos"], const["follower_effort"])[:, -50:].mean(1)
    # measured on the 12 demos: pressing +4.1 ... +10.2 N, held at HOME -11.4 ... -11.6 N
    assert fx_tel.min() > 0.3 and fx_tel.min() > fx_const.max() + 3.0, (fx_tel, fx_const)


def test_checkpoint_of_a_camera_the_scene_lacks_is_refused(tmp_path):
    cfg = dataclasses.replace(_tiny_config(cameras=("cam_wrist",)), name="foam_stop_act_o_tau_cam")
    run = _save_run(tmp_path, cfg, _near_home_stats(cfg), name="cam", random=False)
    with pytest.raises(EvalError, match=r"reads cameras \['cam_wrist'\].*cam_left_wrist"):
        sim_eval.evaluate_checkpoint(run, task="foam_stop", episodes=2, show_progress=False)


def test_other_task_env_state_is_refused():
    cfg = dataclasses.replace(_tiny_config(), model=dataclasses.replace(_tiny_config().model,
                                                                        env_state_dim=5))
    with pytest.raises(EvalError, match="env_state of 5 values"):
        check_compatible(cfg, TASKS["foam_stop"])


def test_resolve_run_latest_and_missing(tmp_path):
    with pytest.raises(EvalError, match="no run folders"):
        resolve_run("latest", runs_root=tmp_path)
    for i, name in enumerate(["a-1", "b-2"]):
        (tmp_path / name / "checkpoints").mkdir(parents=True)
        import os
        os.utime(tmp_path / name / "checkpoints", (1000 + i, 1000 + i))
    assert resolve_run("latest", runs_root=tmp_path).name == "b-2"
    with pytest.raises(EvalError, match="does not exist"):
        resolve_run(tmp_path / "nope")


# ------------------------------------------------------------- python -m sim.eval: bad input


@pytest.fixture
def fake_eval(monkeypatch):
    """sim.eval.main with the MJX rollout replaced by N successes; returns the episodes of every
    evaluation that ran (so a test sees whether a refusal came before running)."""
    ran: list[int] = []

    def evaluate(run_dir, *, task, episodes, seed, step=None, **_):
        ran.append(episodes)
        task = infer_task(read_config(Path(run_dir), step), task)
        roll = EvalOutcomes(task, "act_o_tau", np.array(["4cm"] * episodes),
                            {"success": np.ones(episodes, bool)}, eval_seed=seed,
                            extra={"checkpoint": str(run_dir), "config": "foam_stop_act_o_tau",
                                   "dataset": "", "step": 1, "trained_steps": 1})
        return sim_eval.EvalResult(roll, 0.0, 1.0, episodes * 10, {})

    monkeypatch.setattr(sim_eval, "evaluate_checkpoint", evaluate)
    return ran


@pytest.fixture
def foam_run(tmp_path):
    cfg = _tiny_config()
    return _save_run(tmp_path, cfg, _near_home_stats(cfg))


def _held(folder: Path) -> int:
    """Episodes of the evaluation saved in `folder`."""
    return EvalOutcomes.load(next(folder.glob("rollouts-*.npz"))).n


def test_each_evaluation_gets_a_new_folder(foam_run, fake_eval):
    sim_eval.main(["--checkpoint", str(foam_run), "--episodes", "50"])
    sim_eval.main(["--checkpoint", str(foam_run), "--episodes", "2"])  # a smoke test after it
    folders = sorted((foam_run / "eval").iterdir())
    assert len(folders) == 2 and sorted(_held(f) for f in folders) == [2, 50]


def test_out_holding_results_is_refused_without_overwrite(foam_run, fake_eval, tmp_path):
    out = tmp_path / "results"
    sim_eval.main(["--checkpoint", str(foam_run), "--episodes", "50", "--out", str(out)])
    with pytest.raises(EvalError, match="already holds an evaluation.*--overwrite"):
        sim_eval.main(["--checkpoint", str(foam_run), "--episodes", "2", "--out", str(out)])
    assert fake_eval == [50] and _held(out) == 50  # refused before running; nothing replaced
    sim_eval.main(["--checkpoint", str(foam_run), "--episodes", "2", "--out", str(out), "--overwrite"])
    assert _held(out) == 2


def test_read_only_run_keeps_its_evaluation(foam_run, fake_eval, tmp_path, monkeypatch, read_only):
    read_only(foam_run)
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    sim_eval.main(["--checkpoint", str(foam_run), "--episodes", "3"])
    saved = list((tmp_path / "cwd" / "eval" / foam_run.name).iterdir())
    assert len(saved) == 1 and _held(saved[0]) == 3
    with pytest.raises(EvalError, match="--out .* is not writable"):
        sim_eval.main(["--checkpoint", str(foam_run), "--out", str(foam_run / "eval")])
    assert fake_eval == [3]  # refused before running


@pytest.mark.parametrize("args, match", [
    (["--task", "board_wipe"], r"--task board_wipe: the checkpoint was trained for task 'foam_stop'"),
    (["--seed", "-1"], r"--seed must be >= 0 \(got -1\)"),
    (["--episodes", "0"], r"--episodes must be >= 1"),
    (["--runtime-set", "chunk_steps=4"], r"--runtime-set chunk_steps: RuntimeConfig has no field "
     r"'chunk_steps'; its fields: temporal_ensemble, ensemble_k, n_action_steps"),
    (["--runtime-set", "temporal_ensemble=false", "n_action_steps=9"],
     r"runtime.n_action_steps \(9\) exceeds model.chunk \(8\)"),
])
def test_mismatches_are_one_line_before_running(foam_run, fake_eval, capsys, args, match):
    from actjax.cli import entry_point

    with pytest.raises(SystemExit) as exit_:
        entry_point(sim_eval.main, ["--checkpoint", str(foam_run), *args], compile_cache=False)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert re.search(match, err), err
    assert fake_eval == [] and not (foam_run / "eval").exists()


class _Toy:
    """A controller whose action depends on its params, its carry and the observation."""

    def init(self, batch_size):
        return {"t": jnp.zeros((batch_size,), jnp.float32)}

    def step(self, params, carry, obs):
        action = obs["qpos"] * params["gain"] + params["bias"] + carry["t"][:, None]
        return {"t": carry["t"] + 1}, action


def test_run_groups_give_every_run_its_own_worlds_and_params():
    from sim.controllers import RunGroups

    n, steps = 3, 2
    runs = [{"gain": jnp.float32(g), "bias": jnp.full((7,), b, jnp.float32)}
            for g, b in [(1.0, 0.0), (2.0, 0.5), (-1.0, 3.0)]]
    # group 0 holds runs 0 and 1 (stacked), group 1 run 2
    groups = RunGroups([_Toy(), _Toy()], [2, 1], n)
    params = [jax.tree.map(lambda *x: jnp.stack(x), runs[0], runs[1]),
              jax.tree.map(lambda x: x[None], runs[2])]
    qpos = jnp.arange(3 * n * 7, dtype=jnp.float32).reshape(3 * n, 7)
    carry = groups.init(groups.batch_size)
    with pytest.raises(ValueError, match="9 worlds"):
        groups.init(4)
    for _ in range(steps):
        carry, action = jax.jit(groups.step)(params, carry, {"qpos": qpos, "qvel": qpos})
    for r, p in enumerate(runs):  # run r alone on its block of worlds
        toy, c = _Toy(), _Toy().init(n)
        for _ in range(steps):
            c, alone = toy.step(p, c, {"qpos": qpos[r * n:(r + 1) * n]})
        np.testing.assert_array_equal(action[r * n:(r + 1) * n], alone)


def test_info_traces_read_the_task_info():
    """`info:KEY[.ATTR]` traces (sim.trace records board_wipe's wiping progress with them) read
    the pre-step state's info; an unknown plain name is refused."""
    states = types.SimpleNamespace(info={"ink_work": np.arange(3.0),
                                         "servo": types.SimpleNamespace(torque=np.ones(7))})
    traces = pick_traces(["info:ink_work", "info:servo.torque"])
    np.testing.assert_array_equal(traces["info:ink_work"](None, states, None, None), np.arange(3.0))
    np.testing.assert_array_equal(traces["info:servo.torque"](None, states, None, None), np.ones(7))
    with pytest.raises(ValueError, match="info:KEY"):
        pick_traces(["ink_work"])
