"""Training: overfitting, exact resume after SIGKILL, 2-device data parallelism, bad input (issue 3),
bf16 parameters with float32 masters (issue 21).

Compiles are shared: in-process runs of the same step config reuse one compiled program
(`actjax.train.compiled_steps`), and subprocesses share a persistent compilation cache.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from actjax import checkpoint
from actjax.cli import entry_point
from actjax.config import get_config
from actjax.dataset import DatasetError, DatasetMeta, EpisodeStore
from actjax.dataset.synthetic import write_synthetic_dataset
from actjax.model.precision import MasterWeightsState
from actjax.policy import Policy, identity_stats
from actjax.train import DEFAULT_CONFIG, RunError, RunOptions, main, parse_args, train
from actjax.train_state import (
    TrainSettingsError,
    build_model,
    init_train_state,
    make_optimizer,
    split_model,
    train_step,
)

REPO = Path(__file__).resolve().parents[2]
# The training settings every test here uses, so they share one compiled train step.
BATCH = 8


def _config(dataset: Path, **train):
    base = get_config("debug")
    return dataclasses.replace(
        base,
        data=dataclasses.replace(base.data, path=str(dataset), val_fraction=0.0),
        train=dataclasses.replace(base.train, batch_size=BATCH, **train),
    )


def _train_losses(run_dir: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if r["split"] == "train"}


def _env(jax_cache: Path, **extra) -> dict:
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=str(jax_cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", JAX_PLATFORMS="cpu", **extra)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.slow
def test_debug_config_overfits_small_dataset(dataset, tmp_path):
    cfg = _config(dataset, steps=300, log_every=20, val_every=150, ckpt_every=300)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, val_fraction=0.34))
    run = train(cfg, RunOptions(run_dir=tmp_path / "run", progress=False))
    losses = _train_losses(run)
    first, last = losses[20], losses[300]
    assert last * 10 <= first, (first, last)
    assert (run / "loss.png").stat().st_size > 1000
    best = json.loads((run / "best.json").read_text())
    assert best["step"] in (150, 300)
    # The best checkpoint loads for inference with the dataset's stats for this variant.
    cfg2, params, stats, _ = checkpoint.load_for_inference(run)
    assert cfg2.variant == cfg.variant and "action" in stats and "effort" in stats
    assert any("backbone" not in k for k in params)


@pytest.mark.slow
def test_sigkill_then_resume_gives_identical_losses(dataset, tmp_path, jax_cache):
    # Killed after its second checkpoint, 40 steps before the end: the newest checkpoint is
    # damaged, so the resume falls back to the first one and redoes 40-50 steps.
    steps, every = 60, 10
    args = ["--config", "debug", "--data.path", str(dataset), "--data.val-fraction", "0",
            "--train.batch-size", str(BATCH), "--train.steps", str(steps), "--train.log-every", "1",
            "--train.ckpt-every", str(every), "--no-progress"]
    run = tmp_path / "killed"
    cmd = [sys.executable, "-m", "actjax.train", "--run-dir", str(run), *args]
    child = subprocess.Popen(cmd, env=_env(jax_cache), cwd=tmp_path, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT)
    deadline = time.time() + 1200  # generous: CI machines can be heavily loaded
    while not (run / "checkpoints" / str(2 * every)).exists():
        assert child.poll() is None, child.stdout.read().decode()[-3000:]
        assert time.time() < deadline, "no checkpoint within 1200 s"
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    killed_at = max(_train_losses(run))
    assert killed_at < steps, "the run finished before it could be killed"
    # Also damage the newest checkpoint: the resume must fall back to the previous one.
    latest = max(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    damaged = [p for p in (run / "checkpoints" / str(latest) / "params").rglob("*")
               if p.is_file() and "/d/" in str(p) and p.stat().st_size > 64]
    assert damaged
    for p in damaged:
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 3])
    resumed = subprocess.run(cmd + ["--resume"], env=_env(jax_cache), cwd=tmp_path,
                             capture_output=True, text=True, timeout=1200)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert f"step {latest}" in resumed.stderr and "fell back to step" in resumed.stderr
    assert "resuming" in resumed.stderr
    # Reference: the same run uninterrupted, in this process.
    ref = train(_config(dataset, steps=steps, log_every=1, ckpt_every=every),
                RunOptions(run_dir=tmp_path / "ref", progress=False))
    got, want = _train_losses(run), _train_losses(ref)
    assert sorted(got) == list(range(1, steps + 1))
    np.testing.assert_array_equal([got[s] for s in range(1, steps + 1)],
                                  [want[s] for s in range(1, steps + 1)])


def three_steps(dataset: str, devices) -> dict:
    """Losses, grad norms and params after 3 debug train steps on a data-parallel mesh of `devices`."""
    import jax

    from actjax import sharding
    from actjax.dataset import Sampler, dataset_stats, stats_for_config
    from actjax.train import build_model, compiled_steps, step_config
    from actjax.train_state import init_train_state

    cfg = _config(Path(dataset))
    store = EpisodeStore.open(dataset)
    sampler = Sampler(store, cfg)
    mesh = sharding.make_mesh(devices)
    rep = sharding.replicated(mesh)
    state = init_train_state(cfg, build_model(cfg), stats_for_config(dataset_stats(store), cfg))
    state = jax.device_put(state, rep)
    step_fn, _ = compiled_steps(step_config(cfg), mesh)
    key = jax.random.PRNGKey(0)
    losses, norms = [], []
    for s in range(3):
        batch = sharding.to_global(sampler.batch(s, BATCH), mesh, BATCH)
        assert len(batch["action"].sharding.device_set) == len(devices)
        state, m = step_fn(key, state, batch)
        losses.append(float(m["loss"]))
        norms.append(float(m["grad_norm"]))
    params = np.concatenate([np.asarray(x).ravel() for x in jax.tree.leaves(state.params)])
    return {"losses": np.array(losses), "grad_norms": np.array(norms), "params": params}


TWO_DEVICE_SCRIPT = """
import importlib, sys, jax, numpy as np
sys.path.insert(0, sys.argv[1])
steps = getattr(importlib.import_module(sys.argv[2]), sys.argv[3])
assert jax.device_count() == 2, jax.devices()
np.savez(sys.argv[5], **steps(sys.argv[4], jax.devices()))
"""


def on_two_cpu_devices(steps, dataset: Path, tmp_path: Path, jax_cache: Path) -> dict:
    """`steps(dataset, devices)` (a function of a test module here) in a process with 2 CPU devices."""
    script = tmp_path / "two_devices.py"
    script.write_text(TWO_DEVICE_SCRIPT)
    env = _env(jax_cache, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    res = subprocess.run([sys.executable, str(script), str(Path(__file__).parent), steps.__module__,
                          steps.__name__, str(dataset), str(tmp_path / "two.npz")], env=env,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    return dict(np.load(tmp_path / "two.npz"))


@pytest.mark.slow
def test_two_cpu_devices_match_one(dataset, tmp_path, jax_cache):
    import jax

    two = on_two_cpu_devices(three_steps, dataset, tmp_path, jax_cache)
    one = three_steps(str(dataset), jax.devices()[:1])
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=2e-5)
    np.testing.assert_allclose(two["grad_norms"], one["grad_norms"], rtol=1e-4)
    assert one["losses"][2] < one["losses"][0]  # it trained
    # Params agree to float32 reduction-order noise; Adam turns the sign of a near-zero gradient
    # into a full lr-sized step, so a few elements may differ by up to 2·lr per step.
    diff = np.abs(two["params"] - one["params"])
    assert np.mean(diff > 1e-5) < 0.01, np.mean(diff > 1e-5)
    assert diff.max() <= 2 * 3 * get_config("debug").train.lr + 1e-6


# ---------------------------------------------------------------------------------- bad input


def test_existing_run_dir_is_not_overwritten(dataset, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text("precious\n")
    with pytest.raises(RunError, match="--resume.*--overwrite"):
        train(_config(dataset), RunOptions(run_dir=run))
    assert (run / "metrics.jsonl").read_text() == "precious\n"
    with pytest.raises(RunError, match="does not exist"):
        train(_config(dataset), RunOptions(run_dir=tmp_path / "nope", resume=True))


def test_dataset_that_does_not_fit_is_refused(tmp_path):
    six = write_synthetic_dataset(tmp_path / "six", 2, lengths=(5, 6), joint_dim=6)
    with pytest.raises(DatasetError, match="6 joints"):
        train(_config(six.path), RunOptions(run_dir=tmp_path / "r1"))
    assert not (tmp_path / "r1").exists()  # refused before any run folder is made
    EpisodeStore.create(tmp_path / "empty", DatasetMeta())
    with pytest.raises(DatasetError, match="empty"):
        train(_config(tmp_path / "empty"), RunOptions(run_dir=tmp_path / "r2"))
    with pytest.raises(DatasetError, match="does not exist; pass --data.path"):
        train(_config(tmp_path / "missing"), RunOptions(run_dir=tmp_path / "r3"))


def _fake_run(run: Path, config, step: int = 10) -> Path:
    """A run folder as training leaves it: config.json and one checkpoint at `step` (no training)."""
    from flax import nnx

    from actjax.model import ACT
    from actjax.normalize import NormStats

    pure = nnx.to_pure_dict(nnx.state(ACT(config.model, rngs=nnx.Rngs(0))))
    stats = NormStats({k: (np.zeros(7), np.ones(7)) for k in ("qpos", "effort", "action")})
    manager = checkpoint.make_manager(run)
    checkpoint.save(manager, step, params=pure, assets=checkpoint.make_assets(config, stats),
                    train_state={"step": np.asarray(step), "rng": np.zeros(2, np.uint32), "opt_state": {}})
    manager.close()
    (run / "config.json").write_text(config.to_json())
    return run


def test_resume_with_another_variant_is_refused(dataset, tmp_path, capsys):
    """A run of the debug config (act_o_tau) given to --resume with an act config."""
    run = _fake_run(tmp_path / "run", get_config("debug"))
    cfg = _config(dataset)
    other = dataclasses.replace(cfg, variant="act", model=dataclasses.replace(cfg.model, effort_dim=0))
    with pytest.raises(checkpoint.CheckpointError, match=r"variant: checkpoint 'act_o_tau' vs config 'act'"):
        train(other, RunOptions(run_dir=run, resume=True))
    # The command line: one line and the usage exit code.
    with pytest.raises(SystemExit) as exit_:
        entry_point(main, ["--resume", "--run-dir", str(run), "--config", "debug", "--variant", "act",
                           "--model.effort-dim", "0", "--data.path", str(dataset)], compile_cache=False)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and "variant: checkpoint 'act_o_tau' vs config 'act'" in err


def test_resume_never_rewrites_config_and_says_when_nothing_is_left(dataset, tmp_path, capsys):
    cfg = _config(dataset, steps=10)
    run = _fake_run(tmp_path / "run", cfg, step=10)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    with pytest.raises(RunError, match=r"at step 10, past --train.steps 5; nothing was changed"):
        train(_config(dataset, steps=5), RunOptions(run_dir=run, resume=True))
    assert train(cfg, RunOptions(run_dir=run, resume=True)) == run
    assert "nothing to train" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    # Resumed without --config, a run continues with its newest checkpoint's config.
    extended = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=20))
    _fake_run(tmp_path / "extended", extended, step=20)
    (tmp_path / "extended" / "config.json").write_text(cfg.to_json())  # as the run began
    resumed, _ = parse_args(["--resume", "--run-dir", str(tmp_path / "extended")])
    assert resumed.train.steps == 20


def test_run_dir_that_is_a_file_or_read_only_is_refused(dataset, tmp_path, read_only):
    (tmp_path / "file").write_text("")
    with pytest.raises(RunError, match="is a file; pass --run-dir a folder"):
        train(_config(dataset), RunOptions(run_dir=tmp_path / "file"))
    run = _fake_run(tmp_path / "ro" / "run", _config(dataset, steps=20), step=10)
    read_only(tmp_path / "ro")
    with pytest.raises(RunError, match=r"is not writable .*copy the run somewhere writable"):
        train(_config(dataset, steps=20), RunOptions(run_dir=run, resume=True))
    with pytest.raises(RunError, match=r"is not writable .*pass --run-dir a writable folder"):
        train(_config(dataset), RunOptions(run_dir=tmp_path / "ro" / "new"))


def test_batch_larger_than_the_dataset_is_refused(dataset, tmp_path):
    cfg = _config(dataset, steps=1)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=10_000))
    with pytest.raises(DatasetError, match=r"--train.batch-size 10000 is larger than the \d+ training samples"):
        train(cfg, RunOptions(run_dir=tmp_path / "run"))
    assert not (tmp_path / "run").exists()


def test_dataset_of_another_task_is_refused(foam_copy, tmp_path):
    cfg = get_config("board_wipe_act_o_tau")  # the same env-state width as foam_stop
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, path=str(foam_copy(2))),
                              train=dataclasses.replace(cfg.train, steps=1, batch_size=BATCH))
    with pytest.raises(DatasetError, match=r"recorded for task 'foam_stop' but the config is for task "
                                           r"'board_wipe'.*--config foam_stop_act_o_tau"):
        train(cfg, RunOptions(run_dir=tmp_path / "run"))


def test_cli_parses_config_and_overrides(tmp_path):
    cfg, opts = parse_args(["--config", "aloha_solo_act", "--train.steps", "7", "--model.compute-dtype",
                            "bfloat16", "--run-dir", str(tmp_path), "--overwrite"])
    assert cfg.name == "aloha_solo_act" and cfg.train.steps == 7
    assert cfg.model.compute_dtype == "bfloat16" and opts.overwrite and opts.run_dir == tmp_path
    cfg, _ = parse_args([])
    assert cfg.name == DEFAULT_CONFIG
    with pytest.raises(KeyError, match="Did you mean"):
        parse_args(["--config", "aloha_solo_act_o_ta"])


# ---------------------------------------------------------------------------------- bf16 params


def _with_bf16_params(config, bf16_params: bool = True, **train):
    """`config` computing in bf16, with bf16 kernels and float32 masters (train.bf16_params)."""
    return dataclasses.replace(
        config, model=dataclasses.replace(config.model, compute_dtype="bfloat16"),
        train=dataclasses.replace(config.train, bf16_params=bf16_params, **train))


def _leaves(tree) -> dict:
    """{dotted path: leaf}; dotted, because orbax gives list indices back as string keys."""
    return {jax.tree_util.keystr(p, simple=True, separator="."): x
            for p, x in jax.tree_util.tree_leaves_with_path(tree)}


# Steps on one fixed batch, at the debug config's lr 1e-3: both runs took the loss from 12.9 to
# 7.0 (0.54 of the first) on the tiny config; 0.7 leaves room for another XLA's rounding.
FIXED_BATCH_STEPS, LOSS_DROP = 8, 0.7


@pytest.mark.slow
def test_bf16_params_train_like_the_default_with_bf16_kernels_and_float32_masters(tiny):
    """The forward casts float32 kernels to bf16 anyway and the masters get the same float32
    gradients, so the losses and the masters are the default bf16 run's (bit for bit on XLA:CPU
    here; rtol 1e-6 leaves room for another summation order only)."""
    cfg = tiny()
    action, is_pad = cfg.model.fake_action(2)
    batch = {"obs": cfg.model.fake_obs(2), "action": action, "action_is_pad": is_pad}
    losses, states = {}, {}
    for on in (False, True):
        run = _with_bf16_params(cfg, on, lr=1e-3, lr_backbone=1e-3)
        state = init_train_state(run, build_model(run), identity_stats(run.model))
        step = jax.jit(lambda key, state, batch, run=run: train_step(run, key, state, batch))
        losses[on] = []
        for _ in range(FIXED_BATCH_STEPS):
            state, metrics = step(jax.random.PRNGKey(0), state, batch)  # as the trainer passes it
            losses[on].append(float(metrics["loss"]))
        states[on] = state
    params, opt_state = _leaves(states[True].params), states[True].opt_state
    assert isinstance(opt_state, MasterWeightsState)
    kernels = {p for p in params if "kernel" in p}
    assert kernels and all(params[p].dtype == jnp.bfloat16 for p in kernels)
    assert all(x.dtype == jnp.float32 for p, x in params.items() if p not in kernels)
    masters = _leaves(opt_state.master)
    assert masters.keys() == params.keys() and all(m.dtype == jnp.float32 for m in masters.values())
    for p in kernels:  # the stored kernel is its master, rounded
        np.testing.assert_array_equal(params[p], masters[p].astype(jnp.bfloat16))
    assert all(np.isfinite(losses[True]))
    for on in (False, True):
        assert losses[on][-1] < LOSS_DROP * losses[on][0], (on, losses[on])
    np.testing.assert_allclose(losses[True], losses[False], rtol=1e-6)
    default = _leaves(states[False].params)
    for p, m in masters.items():
        np.testing.assert_allclose(m, default[p], rtol=1e-6, atol=1e-9)


def test_bf16_params_without_bf16_compute_are_refused(dataset, tmp_path, capsys):
    cfg = _config(dataset)  # the debug config computes in float32
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, bf16_params=True))
    with pytest.raises(TrainSettingsError, match=r"model.compute_dtype is 'float32'; pass "
                                                 r"--model.compute-dtype bfloat16, or drop --train.bf16-params"):
        train(cfg, RunOptions(run_dir=tmp_path / "run"))
    assert not (tmp_path / "run").exists()
    with pytest.raises(SystemExit) as exit_:
        entry_point(main, ["--config", "debug", "--train.bf16-params", "--data.path", str(dataset),
                           "--run-dir", str(tmp_path / "cli")], compile_cache=False)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and "--model.compute-dtype bfloat16" in err
    cfg, _ = parse_args(["--config", "debug", "--train.bf16-params", "--model.compute-dtype", "bfloat16",
                         "--model.attention", "cudnn"])
    assert cfg.train.bf16_params and cfg.model.attention == "cudnn"
    assert not get_config("debug").train.bf16_params and get_config("debug").model.attention == "xla"


@pytest.mark.slow
def test_bf16_params_run_resumes_exactly_and_loads_as_a_policy(dataset, tmp_path):
    cfg = _with_bf16_params(_config(dataset, steps=6, log_every=1, ckpt_every=3))
    full = train(cfg, RunOptions(run_dir=tmp_path / "full", progress=False))
    part = tmp_path / "part"
    train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=3)),
          RunOptions(run_dir=part, progress=False))
    train(cfg, RunOptions(run_dir=part, resume=True, progress=False))
    # the masters and the moments came back: the resumed steps are the uninterrupted run's
    assert _train_losses(part) == _train_losses(full)

    # What a checkpoint holds: bf16 kernels in params, their float32 masters in the optimizer state.
    _, saved, _, items = checkpoint.restore(part, lambda _: (None, None), prefer_best=False)
    assert saved == cfg
    stored = _leaves(items["params"])
    fresh = make_optimizer(cfg.train).init(split_model(build_model(cfg))[1])
    opt_state = checkpoint.unflatten_opt_state(fresh, items["train_state"]["opt_state"])
    masters = _leaves(opt_state.master)
    assert all(m.dtype == jnp.float32 for m in masters.values())
    kernels = {p for p in masters if "kernel" in p}
    assert kernels and all(stored[p].dtype == jnp.bfloat16 for p in kernels)
    for p in kernels:
        np.testing.assert_array_equal(stored[p], masters[p].astype(jnp.bfloat16))

    # For inference every array comes back float32, the kernels exactly; a bf16 Policy casts
    # them back to the stored bf16 values, a float32 one runs them as they are.
    loaded = checkpoint.load_for_inference(part).params
    loaded = _leaves(loaded)
    assert loaded.keys() == stored.keys() and all(x.dtype == np.float32 for x in loaded.values())
    for p in kernels:
        np.testing.assert_array_equal(loaded[p], np.asarray(stored[p], np.float32))
    for dtype, kernel_dtype in (("config", jnp.bfloat16), ("float32", jnp.float32)):
        policy = Policy.load(part, compute_dtype=dtype)
        params = _leaves(policy.params)
        for p in kernels:
            assert params[p].dtype == kernel_dtype
            np.testing.assert_array_equal(np.asarray(params[p], np.float32), loaded[p])
        assert np.isfinite(policy.infer_chunk(cfg.model.fake_obs(1))).all()

    # A resume keeps the run's setting: its optimizer state has the masters.
    other = _with_bf16_params(_config(dataset, steps=9), bf16_params=False)
    with pytest.raises(RunError, match=r"trained with train.bf16_params=True; resume it with --train.bf16-params"):
        train(other, RunOptions(run_dir=part, resume=True))


@pytest.mark.slow
def test_a_job_of_bf16_params_runs_trains_each_like_the_run_alone(dataset, tmp_path):
    """The vmapped path (actjax.job): stacked bf16 kernels and float32 masters, one run folder each.
    rtol 1e-4 as tests/actjax/test_train_job.py: the vmapped matmuls sum in another order."""
    cfg = _with_bf16_params(_config(dataset, steps=3, log_every=1, ckpt_every=3))
    folder = train(cfg, RunOptions(run_dir=tmp_path / "job", seeds=(0, 1), progress=False))
    alone = train(cfg, RunOptions(run_dir=tmp_path / "alone", progress=False))
    runs = sorted(p for p in folder.iterdir() if p.is_dir())
    assert len(runs) == 2
    losses = [_train_losses(r) for r in runs]
    np.testing.assert_allclose(list(losses[0].values()), list(_train_losses(alone).values()), rtol=1e-4)
    assert losses[0][1] != losses[1][1]  # the seeds differ
    for run in runs:
        _, _, _, items = checkpoint.restore(run, lambda _: (None, None), prefer_best=False)
        kernels = [x for p, x in _leaves(items["params"]).items() if "kernel" in p]
        assert kernels and all(x.dtype == jnp.bfloat16 for x in kernels)
