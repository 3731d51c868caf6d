import dataclasses
import math
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from actjax.config import Variant, aloha_solo, get_config
from actjax.model import (
    ACT,
    FrozenStat,
    abstract_model,
    act_loss,
    count_params,
    flash_attention,
    precision,
    resnet,
    transformer,
)
from actjax.model.posemb import sine_table_1d, sine_table_2d
from actjax.policy import Policy, select_obs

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


def _random_decoder(pre_norm, b, lq, lk, d, heads):
    """A 2-layer decoder with random parameters (biases and LayerNorm affines too, so no shortcut
    passes by a value being zero), a random memory and positions, and its output for the full
    (B, Lq, D) zero queries: (decoder, memory, memory_pos, query_pos, full)."""
    decoder = transformer.Decoder(2, d, 64, heads, 0.1, pre_norm, None, nnx.Rngs(0))
    graph, params = nnx.split(decoder)
    params = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.key(x.size), x.shape), params)
    decoder = nnx.merge(graph, params)
    ks = jax.random.split(KEY, 3)
    memory = jax.random.normal(ks[0], (b, lk, d))
    memory_pos = jax.random.normal(ks[1], (1, lk, d))
    query_pos = jax.random.normal(ks[2], (1, lq, d))
    full = decoder(jnp.zeros((b, lq, d)), memory, jnp.broadcast_to(query_pos, (b, lq, d)), memory_pos, 2)
    return decoder, memory, memory_pos, query_pos, full


@pytest.mark.parametrize("pre_norm", [False, True])
def test_decoder_computes_the_zero_queries_self_attention_once_at_inference(pre_norm):
    """At inference the decoder takes ACT's zero queries as one (1, 1, D) row: its first
    self-attention, over equal values, is then their projection (no attention weights). The
    chunk is the one the full (B, Lq, D) zero queries give, to rounding; random biases, so the
    shortcut cannot pass by every value being zero."""
    b, lq, lk, d = 3, 10, 5, 32  # 1 + 4 * 5 rows > 10 queries: no span shortcut
    decoder, memory, memory_pos, query_pos, full = _random_decoder(pre_norm, b, lq, lk, d, heads=4)
    with mock.patch.object(transformer.MultiHeadAttention, "of_uniform_values", autospec=True,
                           side_effect=transformer.MultiHeadAttention.of_uniform_values) as spy:
        folded = decoder(jnp.zeros((1, 1, d)), memory, query_pos, memory_pos, 2)
    assert spy.call_count == 1  # the first layer only: the second sees per-query inputs
    assert folded.shape == (b, lq, d)
    np.testing.assert_allclose(folded, full, atol=1e-5)


@pytest.mark.parametrize("pre_norm", [False, True])
def test_decoder_runs_a_short_memorys_cross_attention_and_ffn_in_their_span(pre_norm):
    """With a memory of Lk tokens, the first layer's cross-attention outputs over the shared
    zero-query input lie in the span of 1 + H·Lk rows, and so does linear1 of their LayerNorm up
    to one scale per query: with fewer rows than queries the layer computes there (a state-only
    chunk). Same chunk as the per-query path to rounding; random biases and LayerNorm affines."""
    b, lq, lk, d = 3, 20, 3, 32  # 1 + 4 * 3 = 13 rows < 20 queries
    decoder, memory, memory_pos, query_pos, full = _random_decoder(pre_norm, b, lq, lk, d, heads=4)
    with mock.patch.object(transformer.MultiHeadAttention, "span", autospec=True,
                           side_effect=transformer.MultiHeadAttention.span) as spy:
        spanned = decoder(jnp.zeros((1, 1, d)), memory, query_pos, memory_pos, 2)
        decoder(jnp.zeros((1, 1, d)), jnp.concatenate([memory] * 2, 1), query_pos, jnp.concatenate([memory_pos] * 2, 1), 2)
    assert spy.call_count == 1  # the first layer of the 3-token memory only: 1 + 4 * 6 rows > 20 queries
    assert spanned.shape == (b, lq, d)
    np.testing.assert_allclose(spanned, full, atol=1e-5)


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


# --- GPU train-step candidates (bench/train_variants.py) and CPU weight storage: each must give the
# default's numbers (issue 21). Tiny shapes; the speed is measured on the GPU, not here.


def _relu_with_ties(shape, seed=0):
    x = np.maximum(np.random.default_rng(seed).normal(size=shape), 0.0).astype(np.float32)
    x[0, 2:5, 2:5, 0] = 1.0  # a plateau of equal non-zero maxima; ReLU gives the zero ties
    return jnp.asarray(x)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("shape", [(2, 9, 12, 3), (1, 8, 7, 2)])
def test_max_pool_mask_gradient_is_select_and_scatter_bit_for_bit(shape, dtype):
    x = _relu_with_ties(shape).astype(dtype)
    g = jnp.asarray(np.random.default_rng(1).normal(size=(shape[0], (shape[1] - 1) // 2 + 1,
                                                            (shape[2] - 1) // 2 + 1, shape[3]))).astype(dtype)

    def reference(x):
        return nnx.max_pool(x, window_shape=(3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))

    want, want_vjp = jax.vjp(reference, x)
    got, got_vjp = jax.vjp(resnet.max_pool_3x3_s2_mask_grad, x)
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(want, np.float32))
    # each window's cotangent goes to its first maximum only, as select-and-scatter does
    np.testing.assert_array_equal(np.asarray(got_vjp(g)[0], np.float32), np.asarray(want_vjp(g)[0], np.float32))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("pool", [resnet.max_pool_3x3_s2, resnet.max_pool_3x3_s2_mask_grad])
def test_stem_norm_and_relu_after_the_pool_give_the_same_output_and_gradient(pool, dtype):
    """norm_relu_then_pool: channels of negative BN scale become a min-pool; zero scale too."""
    rng = np.random.default_rng(0)
    c = 6
    bn = resnet.FrozenBatchNorm(c)
    bn.weight[...] = jnp.asarray([1.3, -0.7, 0.0, 2.0, -1.1, 0.4], jnp.float32)
    bn.bias[...] = jnp.asarray(rng.normal(size=c), jnp.float32)
    bn.running_mean[...] = jnp.asarray(rng.normal(size=c), jnp.float32)
    bn.running_var[...] = jnp.asarray(rng.uniform(0.5, 2.0, size=c), jnp.float32)
    # odd height: a part window. In bf16 two inputs can round to one normalised value, and the
    # cotangent then goes to the larger input, not the first of the tie; inputs on a grid of 1/8
    # stay apart after the norm here (equal inputs tie the same way in both)
    x = rng.normal(size=(2, 11, 14, c)) if dtype == jnp.float32 else rng.integers(-24, 25, (2, 11, 14, c)) / 8
    x = jnp.asarray(x).astype(dtype)
    g = jnp.asarray(rng.normal(size=(2, 6, 7, c))).astype(dtype)

    want, want_vjp = jax.vjp(lambda x: pool(jax.nn.relu(bn(x))), x)
    got, got_vjp = jax.vjp(lambda x: resnet.norm_relu_then_pool(x, bn, pool), x)
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(want, np.float32))
    # the same cotangents to the same elements; scaled before the overlapping windows sum, not after
    tol = 1e-6 if dtype == jnp.float32 else 2e-2
    np.testing.assert_allclose(np.asarray(got_vjp(g)[0], np.float32), np.asarray(want_vjp(g)[0], np.float32),
                               rtol=tol, atol=tol)


@pytest.mark.parametrize("hw", [(32, 32), (33, 47)])
def test_space_to_depth_conv1_matches_the_7x7_stride_2_conv(hw):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, *hw, 3)).astype(np.float32))
    k = jnp.asarray(rng.normal(size=(7, 7, 3, 8)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=(2, (hw[0] - 1) // 2 + 1, (hw[1] - 1) // 2 + 1, 8)).astype(np.float32))

    def conv1(k):
        return jax.lax.conv_general_dilated(x, k, (2, 2), ((3, 3), (3, 3)), dimension_numbers=("NHWC", "HWIO", "NHWC"))

    want, want_vjp = jax.vjp(conv1, k)
    got, got_vjp = jax.vjp(lambda k: resnet.conv1_space_to_depth(x, k, jnp.float32), k)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(got_vjp(g)[0], want_vjp(g)[0], rtol=1e-5, atol=1e-3)  # the kernel's gradient


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("masked", [False, True])
def test_fused_attention_matches_attention_without_weight_dropout(dtype, masked):
    attn = transformer.MultiHeadAttention(16, 2, 0.1, dtype, nnx.Rngs(0))
    graphdef, params = nnx.split(attn)
    rng = np.random.default_rng(0)
    q, kv = (jnp.asarray(rng.normal(size=(2, n, 16)).astype(np.float32)) for n in (5, 7))
    mask = jnp.asarray(rng.random((2, 7)) > 0.3).at[:, 0].set(True) if masked else None

    def loss(params, q, kv, attend):
        module = nnx.merge(graphdef, params)
        with mock.patch.object(transformer.MultiHeadAttention, "attend", attend):
            out = module(q, kv, kv, mask)  # keys=None: the dropout-free case both paths share
        return jnp.sum(out.astype(jnp.float32) * jnp.arange(16.0)), out

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2), has_aux=True), static_argnums=3)
    (want_g, want), (got_g, got) = (grad(params, q, kv, a) for a in (transformer.MultiHeadAttention.attend,
                                                                      transformer.MultiHeadAttention.attend_fused))
    tol = 1e-5 if dtype == jnp.float32 else 2e-2
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32), rtol=tol, atol=tol)
    _assert_grads_close(got_g, want_g, 10 * tol)


_EXACT_ATTEND = transformer.MultiHeadAttention.attend


def _attend_without_weight_dropout(self, q, k, v, mask, keys):
    """`attend` with no dropout on the attention weights but their key still drawn: what
    `attend_fused` computes, on the exact path."""
    if keys is not None and self.dropout_rate > 0.0:
        keys()
    return _EXACT_ATTEND(self, q, k, v, mask, None)


def test_fused_attention_option_drops_only_the_attention_weight_dropout(build, tiny):
    """model.attention "cudnn" reaches every attention layer (CVAE encoder masked, encoder and
    decoder unmasked). With dropout 0 the forward, training and inference, is the exact path's;
    with dropout it is the exact path without dropout on the attention weights, the residual and
    FFN masks unchanged. Tolerance 1e-5: float32 on both paths, summed in other orders (the
    differences measured here are <= 5e-7 on outputs of order 1)."""
    obs = tiny().model.fake_obs(2)
    action, is_pad = tiny().model.fake_action(2)
    key = jax.random.key(3)
    for rate in (0.0, 0.1):
        exact = build(tiny(dropout=rate).model)
        fused = build(tiny(dropout=rate, attention="cudnn").model)
        got_train = fused.forward(exact.state, obs, action, is_pad, key, True)
        with mock.patch.object(transformer.MultiHeadAttention, "attend", _attend_without_weight_dropout):
            want_train = jax.jit(lambda state, graphdef=exact.graphdef: nnx.merge(graphdef, state)(
                obs, action, is_pad, key=key, train=True))(exact.state)  # traced under the patch
        for got, want in zip(jax.tree.leaves(got_train), jax.tree.leaves(want_train), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
        exact_train = exact.forward(exact.state, obs, action, is_pad, key, True)
        # with dropout > 0 the exact path's attention-weight dropout changes the chunk
        assert np.allclose(got_train[0], exact_train[0], atol=1e-5) == (rate == 0.0)
        np.testing.assert_allclose(fused.forward(exact.state, obs)[0], exact.forward(exact.state, obs)[0],
                                   rtol=1e-5, atol=1e-5)


def test_flash_attention_option_keeps_the_weight_dropout_in_every_layer(build, tiny):
    """model.attention "flash" runs every attention layer (CVAE encoder masked, encoder, decoder
    self and cross) through flash_attention, with the weight dropout on in training only. Off
    the GPU that is flash_attention.reference, the kernels' function in XLA ops (the kernels
    themselves: tests/actjax/test_flash_attention.py). Without dropout, and in inference, it
    is the default path's attention to rounding (float32, sums in other orders)."""
    obs = tiny().model.fake_obs(2)
    action, is_pad = tiny().model.fake_action(2)
    key = jax.random.key(3)
    m = tiny().model
    n_layers = m.n_vae_encoder_layers + m.n_encoder_layers + 2 * m.n_decoder_layers
    for rate in (0.0, 0.1):
        exact = build(tiny(dropout=rate).model)
        flash = build(tiny(dropout=rate, attention="flash").model)
        with mock.patch.object(flash_attention, "reference", wraps=flash_attention.reference) as spy:
            got_train = jax.jit(lambda state, graphdef=flash.graphdef: nnx.merge(graphdef, state)(
                obs, action, is_pad, key=key, train=True))(exact.state)  # traced under the spy
        assert spy.call_count == n_layers
        assert all(c.kwargs["rate"] == rate for c in spy.call_args_list)
        exact_train = exact.forward(exact.state, obs, action, is_pad, key, True)
        # with dropout > 0 the hash masks differ from jax.random's, so the chunk does too
        assert np.allclose(got_train[0], exact_train[0], atol=1e-5) == (rate == 0.0)
        np.testing.assert_allclose(flash.forward(exact.state, obs)[0], exact.forward(exact.state, obs)[0],
                                   rtol=1e-5, atol=1e-5)


def test_hash_dropout_masks_change_training_only(build, tiny):
    """model.dropout_masks "hash" takes every mask from flash_attention.hash_keep: every dropout
    of the train forward (none in inference), a chunk that the key decides and that differs
    from threefry's masks, and the default's chunk without dropout."""
    obs = tiny().model.fake_obs(2)
    action, is_pad = tiny().model.fake_action(2)
    threefry = build(tiny(dropout=0.1).model)
    hashed = build(tiny(dropout=0.1, dropout_masks="hash").model)
    with mock.patch.object(flash_attention, "hash_keep", wraps=flash_attention.hash_keep) as spy:
        train = [jax.jit(lambda state, key, graphdef=hashed.graphdef: nnx.merge(graphdef, state)(
            obs, action, is_pad, key=key, train=True))(threefry.state, jax.random.key(k))[0] for k in (3, 3, 4)]
        n_masks = spy.call_count
    np.testing.assert_array_equal(train[0], train[1])
    assert not np.allclose(train[0], train[2], atol=1e-5)
    assert n_masks > 0 and all(c.args[1] == 0.1 for c in spy.call_args_list)
    assert not np.allclose(train[0], threefry.forward(threefry.state, obs, action, is_pad, jax.random.key(3), True)[0],
                           atol=1e-5)
    np.testing.assert_array_equal(hashed.forward(threefry.state, obs)[0], threefry.forward(threefry.state, obs)[0])


def _assert_grads_close(got, want, tol):
    """Every gradient leaf within `tol` x the largest gradient entry (a leaf whose exact gradient is
    zero, like the key projection's bias under softmax, holds only rounding noise)."""
    want = [np.asarray(x, np.float32) for x in jax.tree.leaves(want)]
    scale = max(float(np.abs(x).max()) for x in want)
    for a, b in zip(jax.tree.leaves(got), want, strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float32) / scale, b / scale, atol=tol)


def test_bf16_kernels_give_the_default_bf16_forward(build, tiny):
    """Stored bf16 kernels are what a bf16-computing layer casts its float32 kernel to anyway, so
    the forward (and hence the gradient, the cast's transpose) is the default's."""
    cfg = dataclasses.replace(tiny(cameras=("top",)).model, compute_dtype="bfloat16")
    built = build(cfg)
    stored = precision.bf16_kernels(built.state)
    pure = nnx.to_pure_dict(stored)
    assert pure["encoder"]["layers"][0]["linear1"]["kernel"].dtype == jnp.bfloat16
    assert pure["encoder"]["layers"][0]["norm1"]["scale"].dtype == jnp.float32
    obs = cfg.fake_obs(2)
    np.testing.assert_array_equal(built.forward(stored, obs)[0], built.forward(built.state, obs)[0])


def test_master_weights_follow_the_float32_optimizer_and_store_its_rounding():
    rng = np.random.default_rng(0)
    params = {"kernel": jnp.asarray(rng.normal(size=(8, 4)).astype(np.float32)),
              "bias": jnp.asarray(rng.normal(size=(4,)).astype(np.float32))}
    tx = optax.adamw(1e-2, weight_decay=1e-4)
    mw = precision.master_weights(tx)
    want, want_state = params, tx.init(params)
    stored = {**params, "kernel": params["kernel"].astype(jnp.bfloat16)}
    state = mw.init(params)
    for _ in range(3):
        grads = {"kernel": jnp.asarray(rng.normal(size=(8, 4))).astype(jnp.bfloat16),  # what a bf16 kernel gets
                 "bias": jnp.asarray(rng.normal(size=(4,)).astype(np.float32))}
        updates, want_state = tx.update(jax.tree.map(lambda g: g.astype(jnp.float32), grads), want_state, want)
        want = optax.apply_updates(want, updates)
        updates, state = mw.update(grads, state, stored)
        stored = optax.apply_updates(stored, updates)
        for name in params:
            np.testing.assert_array_equal(state.master[name], want[name])  # the float32 run, bit for bit
            assert stored[name].dtype == (jnp.bfloat16 if name == "kernel" else jnp.float32)
            eps = float(jnp.finfo(stored[name].dtype).eps)  # stored: the master, rounded
            np.testing.assert_allclose(np.asarray(stored[name], np.float32), want[name], rtol=eps, atol=1e-12)
    with pytest.raises(ValueError, match="stored params"):
        mw.update(grads, state)


def test_bf16_stored_weights_keep_the_chunk_within_a_percent_of_float32(tiny):
    policy = Policy.random_init(tiny(hidden_dim=64, ff_dim=128, env_state_dim=3), warmup_batch=None)
    obs = policy.config.model.fake_obs(2, seed=3)
    want = policy.infer_chunk(obs)
    stored = precision.store_weights(policy.params, "bfloat16")
    assert stored["encoder"]["layers"][0]["linear1"]["kernel"].dtype == jnp.bfloat16
    assert stored["decoder_pos_embed"]["embedding"].dtype == jnp.float32  # only kernels are stored narrower
    got = jax.jit(lambda s, o: policy.chunk_fn(precision.load_weights(s), o))(stored, select_obs(policy.config.model, obs))
    err = float(np.abs(np.asarray(got) - want).max())
    assert 0 < err <= 1e-2 * max(1.0, float(np.abs(want).max())), err  # 0.5 % here


def test_int8_stored_weights_are_within_half_a_step_per_output_channel():
    """Symmetric per-output-channel int8: each weight within scale / 2 of its float32 value, the
    channel's largest |weight| exact. (The chunk itself moves ≈ 1.5 % on random weights, over the
    1 % that issue 21 allows: bench/cpu_floor.py prints it for the paper config.)"""
    rng = np.random.default_rng(0)
    params = {"layer": {"kernel": jnp.asarray(rng.normal(size=(3, 3, 8, 5)).astype(np.float32)),
                        "bias": jnp.asarray(rng.normal(size=(5,)).astype(np.float32))},
              "zero": {"kernel": jnp.zeros((4, 2), jnp.float32)}}
    stored = precision.store_weights(params, "int8")
    q = stored["layer"]["kernel"]
    assert q.values.dtype == jnp.int8 and q.scale.shape == (5,) and stored["layer"]["bias"] is params["layer"]["bias"]
    back = precision.load_weights(stored)
    w = np.asarray(params["layer"]["kernel"])
    err = np.abs(np.asarray(back["layer"]["kernel"]) - w)
    assert (err <= np.asarray(q.scale) / 2 + 1e-7).all()
    amax = np.abs(w).reshape(-1, 5).max(0)
    np.testing.assert_allclose(np.abs(np.asarray(back["layer"]["kernel"])).reshape(-1, 5).max(0), amax, rtol=1e-6)
    np.testing.assert_array_equal(back["zero"]["kernel"], 0.0)  # an all-zero channel stays zero, no 0/0
    with pytest.raises(ValueError, match="int8"):
        precision.store_weights(params, "int4")


def test_auto_inference_dtype_is_bf16_only_where_the_cpu_multiplies_bf16(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512_bf16\n")
    assert precision.cpu_flags(str(cpuinfo)) >= {"avx2", "avx512_bf16"}
    assert precision.cpu_flags(str(tmp_path / "missing")) == frozenset()  # not Linux: no flags
    zen5, xeon_avx512 = frozenset({"avx512f", "avx512_bf16"}), frozenset({"avx2", "avx512f"})
    assert precision.inference_dtype("auto", "float32", zen5) == "bfloat16"  # tests run on the CPU
    assert precision.inference_dtype("auto", "bfloat16", xeon_avx512) == "float32"
    assert precision.inference_dtype("auto", "float32", frozenset({"amx_bf16"})) == "bfloat16"
    assert precision.inference_dtype("config", "bfloat16", xeon_avx512) == "bfloat16"
    assert precision.inference_dtype("float32", "bfloat16") == "float32"
    with pytest.raises(ValueError, match="'auto'"):
        precision.inference_dtype("fp16", "float32")


def test_policy_runs_a_float32_checkpoint_in_bf16_within_a_percent(tiny):
    config = tiny(hidden_dim=64, ff_dim=128, env_state_dim=3)
    f32 = Policy.random_init(config, warmup_batch=None)
    bf16 = Policy(config, f32.params, f32.norm_stats, warmup_batch=None, compute_dtype="bfloat16")
    assert bf16.config.model.compute_dtype == "bfloat16" and f32.config.model.compute_dtype == "float32"
    assert bf16.params["encoder"]["layers"][0]["linear1"]["kernel"].dtype == jnp.bfloat16  # cast once
    obs = config.model.fake_obs(2, seed=3)
    want, got = f32.infer_chunk(obs), bf16.infer_chunk(obs)
    err = float(np.abs(got - want).max())
    assert 0 < err <= 1e-2 * max(1.0, float(np.abs(want).max())), err
