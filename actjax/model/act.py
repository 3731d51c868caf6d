"""ACT: a CVAE whose decoder is a DETR-style transformer over image, joint-state and latent tokens.

Token layout (LeRobot's, which equals the original up to token order):
- CVAE encoder: [CLS, joint state, action_1..k] with a fixed 1D sine table; CLS output -> (mu, logvar).
- transformer encoder: [latent, joint state, (env state), camera features...] with learned 1D
  positions for the first tokens and the same 2D sine table for every camera's feature map.
- decoder: k zero queries plus learned query positions, cross-attending to the encoder output.

The joint state is qpos, or qpos ⊕ effort for the +τ variants, projected by one Linear
(`robot_state_input_proj`, shared by both encoders unless `shared_state_proj=False`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from actjax.config import ModelConfig
from actjax.model import init
from actjax.model.posemb import sine_table_1d, sine_table_2d
from actjax.model.precision import backbone_dtype, backbone_matmul_dtype
from actjax.model.resnet import ResNet18
from actjax.model.transformer import Decoder, Encoder, Keys, linear

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
# Camera frames enter the model as uint8 RGB, channels last, 0..255 (datasets, sim and hw cameras
# all produce it; a quarter of float32's bytes to move); the model divides by 255 itself.
IMAGE_DTYPE = np.uint8

_EMBED_INIT = init.standard_normal()  # torch nn.Embedding default N(0, 1)


def check_image_convention(config: ModelConfig, obs: dict) -> None:
    """Refuse camera frames in any convention but uint8 RGB (..., H, W, 3), naming the fix.

    Float frames in [0, 1] (LeRobot's convention, once moved channels last) pass every shape
    check and would be divided by 255 again: wrong actions without a word. They are refused, not
    rescaled, because [0, 1] and [0, 255] floats cannot be told apart under jit.
    """
    images = obs.get("images") if isinstance(obs, dict) else None
    if not config.camera_names or not isinstance(images, dict):
        return  # check_obs names what is missing
    h, w = config.image_size
    for cam in config.camera_names:
        if cam not in images:
            continue
        dtype, shape = np.dtype(images[cam].dtype), tuple(images[cam].shape)
        channels_first = shape[-3:] == (3, h, w) and shape[-3:] != (h, w, 3)
        if dtype == IMAGE_DTYPE and not channels_first:
            continue
        fix = "x"
        if channels_first:
            fix = f"np.moveaxis({fix}, -3, -1)"
        if dtype != IMAGE_DTYPE:
            fix = (f"np.clip(np.round({fix} * 255), 0, 255).astype(np.uint8)"
                   if np.issubdtype(dtype, np.floating) else f"{fix}.astype(np.uint8)")
        raise ValueError(
            f"image {cam!r} is {dtype}{shape}{' (channels first)' if channels_first else ''}; actjax "
            f"takes camera frames as uint8 RGB 0..255, channels last (..., {h}, {w}, 3), and "
            f"normalises them inside the model. Convert LeRobot-style float [0, 1] channels-first "
            f"frames with {fix}"
        )


class ACT(nnx.Module):
    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        c = config
        self.config = c
        d = c.hidden_dim
        dtype = jnp.bfloat16 if c.compute_dtype == "bfloat16" else jnp.float32
        enc_args = (d, c.ff_dim, c.n_heads, c.dropout, c.pre_norm, dtype)
        enc_kwargs = dict(rngs=rngs, attention=c.attention)

        # Vision: one ResNet18 shared by all cameras, then a 1x1 projection to the hidden width.
        if c.camera_names:
            self.backbone = ResNet18(
                c.backbone_norm, backbone_dtype(dtype), rngs=rngs, matmul_dtype=backbone_matmul_dtype(dtype)
            )
            self.encoder_img_feat_input_proj = linear(ResNet18.out_channels, d, dtype, rngs)
        else:
            self.backbone = None
            self.encoder_img_feat_input_proj = None

        # Joint-state projection(s): (joint_dim + effort_dim) -> hidden.
        if c.shared_state_proj:
            self.robot_state_input_proj = linear(c.state_dim, d, dtype, rngs)
        else:
            self.vae_encoder_robot_state_input_proj = linear(c.state_dim, d, dtype, rngs)
            self.encoder_robot_state_input_proj = linear(c.state_dim, d, dtype, rngs)

        # CVAE encoder.
        self.vae_encoder = Encoder(c.n_vae_encoder_layers, *enc_args, **enc_kwargs)
        self.vae_encoder_cls_embed = nnx.Embed(1, d, embedding_init=_EMBED_INIT, rngs=rngs)
        self.vae_encoder_action_input_proj = linear(c.action_dim, d, dtype, rngs)
        self.vae_encoder_latent_output_proj = linear(d, 2 * c.latent_dim, dtype, rngs)

        # Transformer encoder.
        self.encoder_latent_input_proj = linear(c.latent_dim, d, dtype, rngs)
        if c.env_state_dim:
            self.encoder_env_state_input_proj = linear(c.env_state_dim, d, dtype, rngs)
        else:
            self.encoder_env_state_input_proj = None
        n_1d = 2 + (1 if c.env_state_dim else 0)
        self.encoder_1d_feature_pos_embed = nnx.Embed(n_1d, d, embedding_init=_EMBED_INIT, rngs=rngs)
        self.encoder = Encoder(c.n_encoder_layers, *enc_args, **enc_kwargs)

        # Decoder and head.
        self.decoder = Decoder(c.n_decoder_layers, *enc_args, **enc_kwargs)
        self.decoder_pos_embed = nnx.Embed(c.chunk, d, embedding_init=_EMBED_INIT, rngs=rngs)
        self.action_head = linear(d, c.action_dim, dtype, rngs)

    # ------------------------------------------------------------------------------------------
    def __call__(
        self,
        obs: dict,
        action: jax.Array | None = None,
        action_is_pad: jax.Array | None = None,
        *,
        key: jax.Array | None = None,
        train: bool = False,
    ):
        """Predict a normalised action chunk.

        obs: observation dict with qpos/effort/env_state already normalised, images uint8.
        action, action_is_pad: the target chunk (B, k, A) / (B, k); given, the CVAE encoder
            infers z's posterior; z is sampled when `key` is given, else z = mu. Without an
            action, z = 0 (inference).
        train: dropout on (needs `key`).
        Returns (pred (B, k, A) float32, (mu, logvar) or (None, None)). Any leading batch shape
        of the observation is kept.
        """
        c = self.config
        check_image_convention(c, obs)
        c.check_obs(obs)
        if train and key is None:
            raise ValueError("ACT(..., train=True) needs key= for dropout and latent sampling")
        batch_shape = tuple(obs["qpos"].shape[:-1])
        obs = jax.tree.map(lambda x: x.reshape(-1, *x.shape[len(batch_shape):]), obs)
        b = obs["qpos"].shape[0]
        dropout_keys = Keys(jax.random.fold_in(key, 1), c.dropout_masks) if train else None

        state = obs["qpos"].astype(jnp.float32)
        if c.effort_dim:
            state = jnp.concatenate([state, obs["effort"].astype(jnp.float32)], axis=-1)

        if action is not None:
            action = jnp.asarray(action, jnp.float32)
            if action.shape[-2:] != (c.chunk, c.action_dim):
                raise ValueError(
                    f"action must have shape (..., {c.chunk}, {c.action_dim}), got {action.shape}"
                )
            action = action.reshape(b, c.chunk, c.action_dim)
            if action_is_pad is None:
                action_is_pad = jnp.zeros((b, c.chunk), bool)
            action_is_pad = jnp.asarray(action_is_pad).reshape(b, c.chunk)
            mu, logvar = self._posterior(state, action, action_is_pad, dropout_keys)
            if key is not None:
                eps = jax.random.normal(jax.random.fold_in(key, 0), mu.shape, mu.dtype)
                z = mu + jnp.exp(0.5 * logvar) * eps
            else:
                z = mu
        else:
            mu = logvar = None
            z = jnp.zeros((b, c.latent_dim), jnp.float32)

        tokens, pos = self._encoder_inputs(obs, state, z)
        with jax.named_scope("encoder"):
            memory = self.encoder(tokens, pos, None, dropout_keys)

        with jax.named_scope("decoder"):
            query_pos = self.decoder_pos_embed.embedding[...][None]
            if dropout_keys is None:  # one zero query for all: DecoderLayer folds its self-attention
                queries = jnp.zeros((1, 1, c.hidden_dim), jnp.float32)
            else:
                query_pos = jnp.broadcast_to(query_pos, (b, c.chunk, c.hidden_dim))
                queries = jnp.zeros((b, c.chunk, c.hidden_dim), jnp.float32)
            n_effective = 1 if c.decoder_output == "first" else c.n_decoder_layers
            hidden = self.decoder(queries, memory, query_pos, pos, n_effective, dropout_keys)
            pred = self.action_head(hidden).astype(jnp.float32)

        pred = pred.reshape(*batch_shape, c.chunk, c.action_dim)
        if mu is not None:
            mu = mu.reshape(*batch_shape, c.latent_dim)
            logvar = logvar.reshape(*batch_shape, c.latent_dim)
        return pred, (mu, logvar)

    # ------------------------------------------------------------------------------------------
    def _state_proj(self, which: str):
        if self.config.shared_state_proj:
            return self.robot_state_input_proj
        return self.vae_encoder_robot_state_input_proj if which == "vae" else self.encoder_robot_state_input_proj

    @jax.named_scope("cvae_encoder")  # named scopes label the ops in profiles (bench/profile_train.py)
    def _posterior(self, state, action, action_is_pad, keys):
        c = self.config
        b = state.shape[0]
        cls = jnp.broadcast_to(self.vae_encoder_cls_embed.embedding[...][None], (b, 1, c.hidden_dim))
        state_tok = self._state_proj("vae")(state)[:, None].astype(jnp.float32)
        action_tok = self.vae_encoder_action_input_proj(action).astype(jnp.float32)
        tokens = jnp.concatenate([cls, state_tok, action_tok], axis=1)
        pos = jnp.asarray(sine_table_1d(2 + c.chunk, c.hidden_dim))[None]
        # CLS and joint state are never padding; padded actions are masked out as keys.
        mask = jnp.concatenate([jnp.ones((b, 2), bool), ~action_is_pad.astype(bool)], axis=1)
        out = self.vae_encoder(tokens, pos, mask, keys)[:, 0]
        stats = self.vae_encoder_latent_output_proj(out).astype(jnp.float32)
        return stats[:, : c.latent_dim], stats[:, c.latent_dim :]

    def _encoder_inputs(self, obs, state, z):
        c = self.config
        b = state.shape[0]
        tokens = [
            self.encoder_latent_input_proj(z)[:, None],
            self._state_proj("encoder")(state)[:, None],
        ]
        if c.env_state_dim:
            tokens.append(self.encoder_env_state_input_proj(obs["env_state"].astype(jnp.float32))[:, None])
        pos_1d = self.encoder_1d_feature_pos_embed.embedding[...]
        pos = [jnp.broadcast_to(pos_1d[None], (b, *pos_1d.shape))]
        if c.camera_names:
            feats = self._image_features(obs["images"])  # (B, cams * h * w, D)
            tokens.append(feats)
            fh, fw = c.feature_map_size
            cam_pos = np.tile(sine_table_2d(fh, fw, c.hidden_dim), (len(c.camera_names), 1))
            pos.append(jnp.broadcast_to(jnp.asarray(cam_pos)[None], (b, *cam_pos.shape)))
        tokens = jnp.concatenate([t.astype(jnp.float32) for t in tokens], axis=1)
        return tokens, jnp.concatenate(pos, axis=1)

    @jax.named_scope("backbone")
    def _image_features(self, images: dict):
        c = self.config
        # All cameras through the one backbone as a single batch.
        x = jnp.stack([images[name] for name in c.camera_names], axis=1)  # (B, N, H, W, 3)
        b, n = x.shape[:2]
        x = x.reshape(b * n, *x.shape[2:]).astype(jnp.float32) / 255.0
        x = (x - IMAGENET_MEAN) / IMAGENET_STD
        feats = self.encoder_img_feat_input_proj(self.backbone(x))  # (B*N, h, w, D)
        return feats.reshape(b, -1, c.hidden_dim)
