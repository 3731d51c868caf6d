import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from actjax.cli import entry_point
from actjax.config import RuntimeConfig
from actjax.model import abstract_model, init_state
from actjax.normalize import NormStats
from actjax.policy import Controller, Policy, identity_stats


def _stats(model_config, seed=0):
    rng = np.random.default_rng(seed)
    dims = {"qpos": model_config.joint_dim, "effort": model_config.effort_dim,
            "env_state": model_config.env_state_dim, "action": model_config.action_dim}
    return NormStats({k: (rng.normal(size=d), rng.uniform(0.5, 2.0, d)) for k, d in dims.items() if d})


@pytest.fixture(scope="session")
def policy(tiny):
    """A tiny 1-camera +tau policy with env state and non-trivial NormStats (compiled once)."""
    config = tiny("act_o_tau", cameras=("top",), env_state_dim=2)
    _, state = init_state(config.model, seed=3)
    return Policy(config, nnx.to_pure_dict(state), _stats(config.model))


@pytest.fixture(scope="session")
def state_policy(tiny):
    """A tiny state-only +tau policy (cheap to compile: for controller tests)."""
    config = tiny("act_tau", env_state_dim=2)
    _, state = init_state(config.model, seed=4)
    return Policy(config, nnx.to_pure_dict(state), _stats(config.model, seed=1))


def _real_obs(model_config, batch, seed=0):
    obs = model_config.fake_obs(batch, seed)
    obs["qvel"] = np.zeros_like(obs["qpos"])  # extra keys (sim/hw obs) are ignored
    return obs


@pytest.mark.slow
def test_compiled_chunk_equals_unjitted_model(policy):
    cfg = policy.config.model
    obs = _real_obs(cfg, 2)
    chunk = policy.infer_chunk(obs)
    assert chunk.shape == (2, cfg.chunk, cfg.action_dim) and isinstance(chunk, np.ndarray)
    assert policy.compile_s is not None and policy.infer_ms > 0
    # By hand, eagerly: normalise, run the model with z = 0, unnormalise.
    ns = policy.norm_stats
    obs_norm = {k: ns.normalize(k, obs[k]) for k in ("qpos", "effort", "env_state")}
    obs_norm["images"] = obs["images"]
    model = nnx.merge(policy.graphdef, policy.params)
    pred, (mu, _) = model(obs_norm)
    assert mu is None
    want = np.asarray(pred) * ns["action"].std + ns["action"].mean
    np.testing.assert_allclose(chunk, want, rtol=2e-5, atol=2e-5)


def test_frozen_policy_gives_the_same_chunks(state_policy):
    """freeze compiles the weights into the program (hw.deploy's and actjax.serve's default):
    the same chunks to float rounding."""
    frozen = Policy(state_policy.config, state_policy.params, state_policy.norm_stats, freeze=True)
    assert frozen.frozen and not state_policy.frozen
    obs = _real_obs(state_policy.config.model, 3, seed=2)
    np.testing.assert_allclose(frozen.infer_chunk(obs), state_policy.infer_chunk(obs), rtol=1e-5, atol=1e-5)


def test_batches_are_independent(policy):
    cfg = policy.config.model
    obs = _real_obs(cfg, 2, seed=1)  # batch 2 and 1 are compiled already (fixture, test above)
    batched = policy.infer_chunk(obs)
    for i in range(2):
        one = policy.infer_chunk(jax.tree.map(lambda x, i=i: x[i : i + 1], obs))
        np.testing.assert_allclose(batched[i : i + 1], one, rtol=1e-5, atol=1e-5)
    assert not np.allclose(batched[0], batched[1])


def test_lerobot_style_float_frames_are_refused_with_the_conversion(policy):
    """Float [0, 1] frames (LeRobot's convention) used to pass the checks and be divided by 255
    again inside the model: wrong actions without a word. Now they are refused, channels-last or
    channels-first, by the policy and by the model itself, and the named conversion gives the
    uint8 frames' chunk back."""
    cfg = policy.config.model
    obs = _real_obs(cfg, 1, seed=2)
    want = policy.infer_chunk(obs)
    frames = obs["images"]["top"]
    lerobot_hwc = frames.astype(np.float32) / 255.0
    lerobot_chw = np.moveaxis(lerobot_hwc, -1, -3)  # (1, 3, 32, 32)
    with pytest.raises(ValueError, match=r"'top' is float32.*uint8 RGB 0\.\.255, channels last.*\* 255"):
        policy.infer_chunk({**obs, "images": {"top": lerobot_hwc}})
    with pytest.raises(ValueError, match=r"channels first.*np\.moveaxis\(x, -3, -1\)"):
        policy.infer_chunk({**obs, "images": {"top": lerobot_chw}})
    with pytest.raises(ValueError, match="uint8 RGB"):  # the model checks too (direct users, training)
        nnx.merge(policy.graphdef, policy.params)({**obs, "images": {"top": lerobot_hwc}})
    converted = np.clip(np.round(np.moveaxis(lerobot_chw, -3, -1) * 255), 0, 255).astype(np.uint8)
    np.testing.assert_allclose(policy.infer_chunk({**obs, "images": {"top": converted}}), want,
                               rtol=1e-5, atol=1e-5)


def test_unbatched_and_multi_dim_batches(state_policy):
    cfg = state_policy.config.model
    obs = _real_obs(cfg, 6, seed=1)
    flat = state_policy.infer_chunk(obs)
    single = state_policy.infer_chunk(jax.tree.map(lambda x: x[1], obs))
    assert single.shape == (cfg.chunk, cfg.action_dim)
    np.testing.assert_allclose(single, flat[1], rtol=1e-5, atol=1e-5)
    grid = state_policy.infer_chunk(jax.tree.map(lambda x: x.reshape(2, 3, *x.shape[1:]), obs))
    np.testing.assert_allclose(grid.reshape(flat.shape), flat, rtol=1e-5, atol=1e-5)


def test_policy_rejects_params_of_another_config(policy, tiny):
    plain = tiny("act_o", cameras=("top",), env_state_dim=2)
    _, abstract = abstract_model(plain.model)
    with pytest.raises(ValueError, match="another variant"):
        Policy(policy.config, nnx.to_pure_dict(abstract), policy.norm_stats)
    with pytest.raises(KeyError, match="effort"):
        Policy(policy.config, {}, identity_stats(plain.model))
    obs = _real_obs(policy.config.model, 1)
    with pytest.raises(KeyError, match="effort"):
        policy.infer_chunk({k: v for k, v in obs.items() if k != "effort"})
    obs["effort"][0, 3] = np.nan
    with pytest.raises(ValueError, match="effort.*NaN"):
        policy.infer_chunk(obs)


def _table_controller(chunks, **kwargs):
    """A Controller whose 'model' replays chunks[t] (B, k, A) at step t = obs['t']."""
    k, a = chunks.shape[-2:]
    return Controller(chunk_fn=lambda params, obs: params[obs["t"]], chunk=k, action_dim=a, **kwargs)


def _run(ctrl, chunks, steps, batch):
    table = jnp.asarray(chunks)

    def body(carry, t):
        carry, action = ctrl.step(table, carry, {"t": t})
        return carry, action

    return np.asarray(jax.jit(lambda c: jax.lax.scan(body, c, jnp.arange(steps))[1])(ctrl.init(batch)))


@pytest.mark.parametrize("k_coef", [0.01, 0.5, -0.2])
def test_temporal_ensembling_equals_weighted_average_over_a_buffer(k_coef):
    steps, batch, k, a = 23, 2, 6, 3
    chunks = np.random.default_rng(0).normal(size=(steps, batch, k, a)).astype(np.float32)
    ctrl = _table_controller(chunks, temporal_ensemble=True, ensemble_k=k_coef)
    actions = _run(ctrl, chunks, steps, batch)
    for t in range(steps):
        # All predictions for step t, oldest first (query step s predicted t at index t - s).
        sources = list(range(max(0, t - k + 1), t + 1))
        preds = np.stack([chunks[s, :, t - s] for s in sources])  # (n, B, A)
        w = np.exp(-k_coef * np.arange(len(sources)))
        want = (w[:, None, None] * preds).sum(0) / w.sum()
        np.testing.assert_allclose(actions[t], want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("n_action_steps", [1, 4, 6])
def test_chunk_execution_replays_each_chunk_for_n_steps(n_action_steps):
    steps, batch, k, a = 14, 2, 6, 3
    chunks = np.random.default_rng(1).normal(size=(steps, batch, k, a)).astype(np.float32)
    ctrl = _table_controller(chunks, temporal_ensemble=False, n_action_steps=n_action_steps)
    actions = _run(ctrl, chunks, steps, batch)
    for t in range(steps):
        query = (t // n_action_steps) * n_action_steps
        np.testing.assert_array_equal(actions[t], chunks[query, :, t - query])
    with pytest.raises(ValueError, match="n_action_steps"):
        _table_controller(chunks, temporal_ensemble=False, n_action_steps=7)


def test_controllers_run_the_real_policy_in_scan_and_vmap(state_policy):
    policy = state_policy
    cfg = policy.config.model
    obs = _real_obs(cfg, 2, seed=2)
    chunk = policy.infer_chunk(obs)
    assert not np.allclose(chunk[:, 0], chunk[:, 1])  # so the checks below can tell steps apart
    steps = 3
    for te in (True, False):
        ctrl = policy.controller(temporal_ensemble=te, n_action_steps=2)

        def body(carry, _, ctrl=ctrl):
            return ctrl.step(policy.params, carry, obs)

        @jax.jit
        def rollout(carry):
            return jax.lax.scan(body, carry, None, length=steps)[1]

        actions = np.asarray(rollout(ctrl.init(2)))  # (steps, B, A)
        if te:  # constant obs: step t averages chunk[t - s] over s = 0..t with exp weights
            for t in range(steps):
                w = np.exp(-0.01 * np.arange(t + 1))
                want = (w[:, None, None] * np.stack([chunk[:, t - s] for s in range(t + 1)])).sum(0) / w.sum()
                np.testing.assert_allclose(actions[t], want, rtol=1e-4, atol=1e-5)
        else:
            np.testing.assert_allclose(actions, chunk[:, [0, 1, 0]].transpose(1, 0, 2), rtol=1e-4, atol=1e-5)
    # vmap over per-env carries gives the batched result (the first step of the last rollout).
    _, mapped = jax.jit(jax.vmap(ctrl.step, in_axes=(None, 0, 0)))(policy.params, ctrl.init(2), obs)
    np.testing.assert_allclose(mapped, actions[0], rtol=1e-5, atol=1e-6)


def test_controller_follows_runtime_config(policy):
    rt_cfg = dataclasses.replace(policy.config, runtime=RuntimeConfig(temporal_ensemble=False, n_action_steps=3))
    p = Policy.__new__(Policy)
    p.__dict__.update(policy.__dict__, config=rt_cfg)
    ctrl = p.controller()
    assert (ctrl.temporal_ensemble, ctrl.n_action_steps, ctrl.chunk) == (False, 3, rt_cfg.model.chunk)
    assert set(ctrl.init(4)) == {"chunk", "t"} and ctrl.init(4)["chunk"].shape == (4, rt_cfg.model.chunk, 7)
    assert policy.controller().temporal_ensemble and policy.controller().ensemble_k == 0.01


def _chunk_latency_script():
    path = Path(__file__).resolve().parents[2] / "bench" / "chunk_latency.py"
    spec = importlib.util.spec_from_file_location("chunk_latency", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclass looks the module up while the script loads
    spec.loader.exec_module(mod)
    return mod


def test_chunk_latency_bench_prints_latency_table(capsys, tmp_path):
    main = _chunk_latency_script().main
    main(["--config", "debug", "--cameras", "0", "--runs", "3", "--out", str(tmp_path / "b.json")])
    out = capsys.readouterr().out
    assert "median (ms)" in out and "p90 (ms)" in out and "debug" in out
    (row,) = json.loads((tmp_path / "b.json").read_text())["rows"]
    assert row["cameras"] == 0 and 0 < row["min_ms"] <= row["median_ms"] <= row["p90_ms"]
    with pytest.raises(SystemExit) as exit_info:
        entry_point(main, ["--config", "debug", "--runs", "0"], compile_cache=False)
    assert exit_info.value.code == 2 and "error: --runs 0" in capsys.readouterr().err


def test_load_from_a_run_folder_gives_the_same_chunks(state_policy, tmp_path):
    from actjax import checkpoint

    manager = checkpoint.make_manager(tmp_path)
    pure = jax.tree.map(np.asarray, state_policy.params)
    checkpoint.save(
        manager, 7, params=pure, train_state={"step": np.int32(7)},
        assets=checkpoint.make_assets(state_policy.config, state_policy.norm_stats),
    )
    manager.close()
    loaded = Policy.load(tmp_path)
    assert loaded.config == state_policy.config and loaded.norm_stats == state_policy.norm_stats
    assert loaded.step == 7 and state_policy.step is None  # the step read; none: not from a run
    obs = _real_obs(state_policy.config.model, 1, seed=5)
    np.testing.assert_allclose(loaded.infer_chunk(obs), state_policy.infer_chunk(obs), rtol=1e-6, atol=1e-6)
