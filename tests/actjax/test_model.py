import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from actjax.config import Variant, aloha_solo, get_config
from actjax.model import ACT, FrozenStat, abstract_model, act_loss, count_params
from actjax.model.posemb import sine_table_1d, sine_table_2d

KEY = jax.random.key(0)


def _paths(state):
    leaves = jax.tree_util.tree_leaves_with_path(nnx.to_pure_dict(state))
    return {"/".join(str(getattr(k, "key", k)) for k in p) for p, _ in leaves}


@pytest.mark.parametrize("variant", [v.value for v in Variant])
def test_every_variant_builds(variant, tiny):
    for cfg in (tiny(variant), tiny(variant, cameras=("top",), env_state_dim=3)):
        graphdef, state = abstract_model(cfg.model)
        paths = _paths(state)
        assert any(p.startswith("backbone/") for p in paths) == bool(cfg.model.camera_names)
        width = state["robot_state_input_proj"]["kernel"].shape[0]
        assert width == (14 if Variant(variant).uses_effort else 7)  # qpos (+ effort) -> hidden


@pytest.mark.slow
def test_parameter_count_matches_lerobot():
    """LeRobot's ACT (1 decoder layer, separate state projections, frozen BN): 51,613,582 params
    for 14-dim state/action; the count doesn't depend on the number of cameras (shared backbone)."""
    base = aloha_solo("act").model
    lerobot = dataclasses.replace(base, decoder_output="first", n_decoder_layers=1, shared_state_proj=False)
    assert count_params(dataclasses.replace(lerobot, joint_dim=14, action_dim=14)) == 51_613_582
    # 7 joints: each of the 3 input projections loses 7x512 weights, the head 7x512 + 7.
    assert count_params(lerobot) == 51_613_582 - 3 * 7 * 512 - (7 * 512 + 7) == 51_599_239
    # The paper's single shared joint-state projection drops one 7->512 Linear.
    shared = dataclasses.replace(lerobot, shared_state_proj=True)
    assert count_params(shared) == 51_599_239 - (7 * 512 + 512)


def test_frozen_batchnorm_is_not_trainable_but_group_norm_is(tiny):
    cfg = tiny(cameras=("top",)).model
    _, state = abstract_model(cfg)
    frozen = nnx.state(nnx.merge(*abstract_model(cfg)), FrozenStat)
    assert len(jax.tree.leaves(frozen)) == 20 * 4  # 20 BatchNorms x (weight, bias, mean, var)
    params = _paths(nnx.state(nnx.merge(*abstract_model(cfg)), nnx.Param))
    assert not any("bn" in p or "downsample/1" in p for p in params)
    gn = dataclasses.replace(cfg, backbone_norm="group_norm")
    assert not jax.tree.leaves(nnx.state(nnx.merge(*abstract_model(gn)), FrozenStat))
    assert count_params(gn) == count_params(cfg) + 9600  # 2 x channels per norm, as BN affine


@pytest.mark.parametrize("n_cameras", [0, 1, 3])
def test_forward_shapes(n_cameras, tiny):
    cfg = tiny(cameras=tuple(f"cam{i}" for i in range(n_cameras)), env_state_dim=2).model
    graphdef, state = abstract_model(cfg)

    def run(state, obs, action, is_pad):
        model = nnx.merge(graphdef, state)
        return model(obs, action, is_pad, key=KEY, train=True), model(obs)

    obs = cfg.fake_obs(3)
    action, is_pad = cfg.fake_action(3)
    (pred, (mu, logvar)), (infer, (none_mu, _)) = jax.eval_shape(run, state, obs, action, is_pad)
    assert pred.shape == infer.shape == (3, cfg.chunk, 7) and pred.dtype == jnp.float32
    assert mu.shape == logvar.shape == (3, cfg.latent_dim) and none_mu is None
    assert cfg.encoder_seq_len == 3 + n_cameras * 1  # 32x32 image -> 1x1 feature map
    # Leading batch dims are kept.
    obs2 = jax.tree.map(lambda x: np.broadcast_to(x[:1], (2, 4, *x.shape[1:])), obs)
    out, _ = jax.eval_shape(lambda s, o: nnx.merge(graphdef, s)(o), state, obs2)
    assert out.shape == (2, 4, cfg.chunk, 7)


def test_feature_map_size_follows_pytorch_padding(tiny):
    for hw in [(480, 640), (33, 47), (64, 96)]:
        cfg = dataclasses.replace(tiny(cameras=("top",)).model, image_size=hw)
        graphdef, state = abstract_model(cfg)
        x = jax.ShapeDtypeStruct((1, *hw, 3), jnp.float32)
        out = jax.eval_shape(lambda s, x, g=graphdef: nnx.merge(g, s).backbone(x), state, x)
        assert out.shape[1:3] == cfg.feature_map_size
    assert dataclasses.replace(cfg, image_size=(480, 640)).feature_map_size == (15, 20)


def test_conv1_pads_symmetrically_like_pytorch(build, tiny):
    """torch conv1 (7x7, stride 2, pad 3): output (0, 0) sees input rows/cols 0..3 with kernel
    taps 3..6 (Flax "SAME" would pad 2 before and 3 after instead)."""
    built = build(tiny(cameras=("top",)).model)
    conv = built.model().backbone.conv1
    x = np.random.default_rng(0).normal(size=(1, 32, 32, 3)).astype(np.float32)
    out = np.asarray(jax.jit(lambda x: conv(x))(x))
    k = np.asarray(conv.kernel[...])  # HWIO
    want00 = np.einsum("hwi,hwio->o", x[0, :4, :4], k[3:, 3:])
    want11 = np.einsum("hwi,hwio->o", x[0, 0:6, 0:6], k[1:, 1:])  # rows -1..5 -> kernel 1..6
    np.testing.assert_allclose(out[0, 0, 0], want00, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out[0, 1, 1], want11, rtol=1e-4, atol=1e-4)
    assert out.shape[1:3] == (16, 16)


def test_sine_tables_match_detr_formula():
    d, h, w = 8, 3, 4
    table = sine_table_2d(h, w, d).reshape(h, w, d)
    feats = d // 2
    for y in range(h):
        for x in range(w):
            for i in range(feats):
                freq = 10000 ** (2 * (i // 2) / feats)
                ay = (y + 1) / (h + 1e-6) * 2 * math.pi / freq
                ax = (x + 1) / (w + 1e-6) * 2 * math.pi / freq
                f = math.sin if i % 2 == 0 else math.cos
                assert table[y, x, i] == pytest.approx(f(ay), abs=1e-5)
                assert table[y, x, feats + i] == pytest.approx(f(ax), abs=1e-5)
    t1 = sine_table_1d(5, 6)
    assert t1[3, 2] == pytest.approx(math.sin(3 / 10000 ** (2 / 6)), abs=1e-6)
    assert t1[3, 3] == pytest.approx(math.cos(3 / 10000 ** (2 / 6)), abs=1e-6)


def _effort_pair(cfg):
    obs = cfg.fake_obs(2)
    other = dict(obs, effort=obs.get("effort", np.zeros((2, 7), np.float32)) + 3.0)
    return obs, other


@pytest.mark.parametrize("variant", [v.value for v in Variant])
def test_effort_changes_the_chunk_only_for_tau_variants(build, variant, tiny):
    cfg = tiny(variant).model
    built = build(cfg)
    obs, other = _effort_pair(cfg)
    if "effort" not in obs:
        obs = dict(obs, effort=np.zeros((2, 7), np.float32))  # present but unused
    a, _ = built.forward(built.state, obs)
    b, _ = built.forward(built.state, other)
    changed = not np.allclose(a, b, atol=1e-6)
    assert changed == Variant(variant).uses_effort
    # The posterior also reads effort (through the same projection) in the +tau variants.
    action, is_pad = cfg.fake_action(2)  # same key: same dropout masks and latent noise
    _, (mu_a, _) = built.forward(built.state, obs, action, is_pad, KEY, True)
    _, (mu_b, _) = built.forward(built.state, other, action, is_pad, KEY, True)
    assert (not np.allclose(mu_a, mu_b, atol=1e-6)) == Variant(variant).uses_effort


def test_padded_steps_do_not_change_the_loss(build, tiny):
    cfg = tiny("act_o_tau").model
    built = build(cfg)
    obs = cfg.fake_obs(2)
    action, is_pad = cfg.fake_action(2)
    is_pad[1, 2:] = True  # second sample: only 2 valid steps
    garbage = np.where(is_pad[..., None], 1e3, action).astype(np.float32)

    def loss(action, pred_noise=0.0):  # training forward; one key, so the same dropout masks
        pred, (mu, logvar) = built.forward(built.state, obs, action, is_pad, KEY, True)
        pred = pred + pred_noise * is_pad[..., None]
        return act_loss(pred, action, is_pad, mu, logvar, kl_weight=10.0)[0]

    base = loss(action)
    # Padded targets don't reach the posterior (masked keys) nor the reconstruction term.
    np.testing.assert_allclose(loss(garbage), base, rtol=1e-5)
    np.testing.assert_allclose(loss(action, pred_noise=50.0), base, rtol=1e-5)


def test_loss_denominator_counts_valid_elements_only():
    rng = np.random.default_rng(0)
    pred, action = rng.normal(size=(2, 2, 5, 3)).astype(np.float32)
    is_pad = np.array([[False] * 5, [False, False, True, True, True]])
    valid = ~is_pad[..., None].repeat(3, -1)
    l1, m = act_loss(pred, action, is_pad, None, None, kl_weight=10.0, kind="l1")
    assert float(l1) == pytest.approx(np.abs(pred - action)[valid].mean(), rel=1e-6)
    l2, _ = act_loss(pred, action, is_pad, None, None, kl_weight=10.0, kind="l2")
    assert float(l2) == pytest.approx(((pred - action) ** 2)[valid].mean(), rel=1e-6)
    mu, logvar = rng.normal(size=(2, 2, 4)).astype(np.float32)
    total, m = act_loss(pred, action, is_pad, mu, logvar, kl_weight=10.0)
    kl = (-0.5 * (1 + logvar - mu**2 - np.exp(logvar))).sum(-1).mean()
    assert float(m["kl"]) == pytest.approx(kl, rel=1e-5)
    assert float(total) == pytest.approx(float(l1) + 10.0 * kl, rel=1e-5)
    with pytest.raises(ValueError, match="kind"):
        act_loss(pred, action, is_pad, None, None, kl_weight=1.0, kind="huber")


def test_decoder_output_first_ignores_later_layers(build, tiny):
    obs = tiny().model.fake_obs(2)
    for mode, affected in (("first", False), ("last", True)):
        built = build(tiny(decoder_output=mode).model)
        a, _ = built.forward(built.state, obs)
        pure = nnx.to_pure_dict(built.state)
        layer2 = pure["decoder"]["layers"][1]["linear2"]
        layer2["kernel"] = layer2["kernel"] * 3.0  # (a constant bias shift would vanish in LayerNorm)
        state = jax.tree.map(lambda x: x, built.state)
        nnx.replace_by_pure_dict(state, pure)
        b, _ = built.forward(state, obs)
        assert (not np.allclose(a, b, atol=1e-6)) == affected, mode


def test_dropout_and_latent_sampling_follow_the_key(build, tiny):
    cfg = tiny().model
    built = build(cfg)
    obs = cfg.fake_obs(2)
    action, is_pad = cfg.fake_action(2)
    k1, k2 = jax.random.key(1), jax.random.key(2)
    a1, _ = built.forward(built.state, obs, action, is_pad, k1, True)
    a1b, _ = built.forward(built.state, obs, action, is_pad, k1, True)
    a2, _ = built.forward(built.state, obs, action, is_pad, k2, True)
    np.testing.assert_array_equal(a1, a1b)
    assert not np.allclose(a1, a2)
    with pytest.raises(ValueError, match="key"):
        built.model()(obs, action, is_pad, train=True)


def test_bfloat16_compute_keeps_float32_params_and_output(build, tiny):
    cfg = tiny(cameras=("top",)).model
    bf = build(dataclasses.replace(cfg, compute_dtype="bfloat16"))
    fp = build(cfg)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(bf.state))
    obs = cfg.fake_obs(2)
    # Same initial params (same seed and init), so the outputs agree to bf16 precision.
    out_bf, _ = bf.forward(bf.state, obs)
    out_fp, _ = fp.forward(bf.state, obs)
    assert out_bf.dtype == jnp.float32
    assert np.abs(np.asarray(out_bf) - np.asarray(out_fp)).max() < 0.1 * np.abs(np.asarray(out_fp)).max() + 0.05
    assert not np.array_equal(out_bf, out_fp)


def test_model_rejects_wrong_observations():
    cfg = get_config("debug").model
    model = nnx.eval_shape(lambda: ACT(cfg, rngs=nnx.Rngs(0)))
    obs = cfg.fake_obs(1)
    with pytest.raises(KeyError, match="effort"):
        model({"qpos": obs["qpos"]})
    with pytest.raises(ValueError, match="action must have shape"):
        model(obs, np.zeros((1, 3, 7), np.float32))
