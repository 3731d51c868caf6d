"""Frozen dataclass configs and the named registry of complete configs.

A `Config` is everything needed to build, train and run one policy. Configs are immutable; derive
new ones with `dataclasses.replace` (validation runs again) or through the tyro CLI:

    config = tyro.cli(Config, default=get_config("aloha_solo_act_o_tau"))

Registry entries are complete configs; add new ones with `register(...)`, usually built by the
helpers `aloha_solo(variant)` (the paper's real-robot setup) or `state_only(task, variant, ...)`
(camera-free simulated tasks).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import json
import types
import typing
from typing import Annotated, Any, Literal

import tyro

from actjax import configs_sim
from actjax.cli import UserError

# ----------------------------------------------------------------------------------------------
# Validation helpers


def _check_positive(obj, names: str):
    section = type(obj).__name__.replace("Config", "").lower()
    for name in names.split():
        v = getattr(obj, name)
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{section}.{name} must be an integer >= 1 (got {v!r})")


def _check_choice(obj, name: str, choices: tuple[str, ...]):
    v = getattr(obj, name)
    if v not in choices:
        section = type(obj).__name__.replace("Config", "").lower()
        raise ValueError(f"{section}.{name} must be one of {list(choices)} (got {v!r})")


def _suggest(name: str, options: list[str]) -> str:
    close = difflib.get_close_matches(name, options, n=3, cutoff=0.5)
    return f". Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""


# ----------------------------------------------------------------------------------------------
# Variant


class Variant(enum.Enum):
    """The four policy variants of the study: prediction target x input set."""

    ACT = "act"  # Base ACT: leader joints from follower qpos
    ACT_O = "act_o"  # observation-centric: future follower joints from follower qpos
    ACT_TAU = "act_tau"  # leader joints from qpos ⊕ effort
    ACT_O_TAU = "act_o_tau"  # future follower joints from qpos ⊕ effort

    @property
    def target(self) -> Literal["leader", "follower"]:
        """What the action chunk is: leader qpos t..t+k-1, or follower qpos t+1..t+k."""
        return "follower" if self in (Variant.ACT_O, Variant.ACT_O_TAU) else "leader"

    @property
    def uses_effort(self) -> bool:
        """Whether effort is concatenated to qpos before the shared joint-state projection."""
        return self in (Variant.ACT_TAU, Variant.ACT_O_TAU)

    @classmethod
    def parse(cls, value: str | Variant) -> Variant:
        if isinstance(value, Variant):
            return value
        try:
            return cls(value)
        except ValueError:
            names = [v.value for v in cls]
            raise ValueError(
                f"unknown variant {value!r}; choose one of {names}" + _suggest(str(value), names)
            ) from None


# ----------------------------------------------------------------------------------------------
# Sections


# The compute dtype a trained policy runs in (actjax.policy.Policy, hw.deploy, actjax.serve):
# "config" the checkpoint's, "auto" this host's faster one (actjax.model.precision.inference_dtype).
InferenceDtype = Literal["config", "auto", "float32", "bfloat16"]
AttentionKernel = Literal["xla", "flash", "cudnn"]  # ModelConfig.attention
DropoutMasks = Literal["threefry", "hash"]  # ModelConfig.dropout_masks


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """ACT architecture. Defaults are the paper's (hidden 512, ff 3200, chunk 100)."""

    hidden_dim: int = 512
    ff_dim: int = 3200
    n_heads: int = 8
    n_encoder_layers: int = 4
    n_decoder_layers: int = 7
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    # Number of future actions predicted per query.
    chunk: int = 100
    # Post-norm (False) is the original's default.
    pre_norm: bool = False
    # Cameras in the order their tokens are concatenated; () means a state-only policy.
    camera_names: tuple[str, ...] = ()
    # (height, width) of every camera image.
    image_size: tuple[int, int] = (480, 640)
    joint_dim: int = 7
    # Effort values per step, concatenated to qpos; 7 for the *_tau variants, else 0.
    effort_dim: int = 0
    # Extra environment-state token (object pose etc.); 0 means none.
    env_state_dim: int = 0
    action_dim: int = 7
    # True: one joint-state projection (qpos ⊕ effort -> hidden) shared by the CVAE encoder and
    # the transformer encoder, as the paper describes. False: two separate projections, as the
    # original ACT and LeRobot have (needed to load their checkpoints).
    shared_state_proj: bool = True
    # "last": all decoder layers feed the head. "first": the original ACT's behaviour, where only
    # the first layer's output (plus the final LayerNorm) reaches the head.
    decoder_output: Literal["last", "first"] = "last"
    # "frozen_bn": ImageNet-style frozen BatchNorm (for pretrained weights);
    # "group_norm": learnable GroupNorm, for training the backbone from scratch.
    backbone_norm: Literal["frozen_bn", "group_norm"] = "frozen_bn"
    # Local file with pretrained ResNet18 weights (converted by actjax.convert); None = random init.
    backbone_weights: str | None = None
    # Matmul/conv dtype; params stay float32 (unless train.bf16_params) and the loss is computed
    # in float32.
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    # How attention is computed (MultiHeadAttention). "xla": XLA's einsums and softmax, dropout
    # on the attention weights from jax.random (every run of the study). "flash": one fused pass
    # with the weight dropout kept (actjax.model.flash_attention: Pallas kernels on a GPU, the same
    # function in XLA ops elsewhere); its masks are a hash, not jax.random's draws, so a run is
    # the same model and dropout rate but not the "xla" run's numbers. "cudnn":
    # jax.nn.dot_product_attention, cuDNN's fused kernel on a GPU for unmasked bf16 attention,
    # with NO dropout on the attention weights (jax's fused call takes no key); residual and FFN
    # dropout are unchanged. Trained both ways (Soft Bottle act_tau, 3 seeds,
    # docs/results/fused-attention-2026-12-24/), "cudnn" cost no success. Inference (no dropout)
    # is the same up to rounding with each. Speeds: bench/RESULTS.md.
    attention: AttentionKernel = "xla"
    # Where dropout's keep masks come from (transformer.dropout). "threefry": jax.random.bernoulli's
    # masks bit for bit (actjax.model.dropout), hashed once and stored (every run of the study).
    # "hash": flash attention's 16-operation counter hash (flash_attention.hash_keep), which XLA
    # recomputes inside each fusion that reads a mask instead of storing it: the same keep
    # probability, other masks. On the 2-core CPU the small sim configs' train step costs about
    # what it does without dropout (bench/RESULTS.md); trained both ways (Soft Bottle act_tau, 3
    # seeds, docs/results/hash-masks-2026-12-24/), "hash" cost no success.
    dropout_masks: DropoutMasks = "threefry"

    @staticmethod
    def migrate_json(fields: dict) -> dict:
        """Configs saved before `attention` had `fused_attention: bool` ("cudnn" when true)."""
        if "fused_attention" in fields:
            fields = dict(fields)
            fields.setdefault("attention", "cudnn" if fields.pop("fused_attention") else "xla")
        return fields

    def __post_init__(self):
        _check_positive(
            self,
            "hidden_dim ff_dim n_heads n_encoder_layers n_decoder_layers n_vae_encoder_layers "
            "latent_dim joint_dim action_dim",
        )
        if self.chunk < 1:
            raise ValueError(f"model.chunk must be >= 1 (got {self.chunk}); ACT predicts k >= 1 actions")
        if self.hidden_dim % self.n_heads:
            raise ValueError(
                f"model.hidden_dim ({self.hidden_dim}) must be divisible by model.n_heads ({self.n_heads})"
            )
        if self.hidden_dim % 4:
            raise ValueError(
                f"model.hidden_dim ({self.hidden_dim}) must be a multiple of 4: the 2D sine position "
                "embedding uses hidden_dim/2 sin/cos pairs per image axis"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"model.dropout must be in [0, 1) (got {self.dropout})")
        for name in ("effort_dim", "env_state_dim"):
            if getattr(self, name) < 0:
                raise ValueError(f"model.{name} must be >= 0 (got {getattr(self, name)})")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"model.image_size must be (height, width) > 0 (got {self.image_size})")
        if len(set(self.camera_names)) != len(self.camera_names):
            raise ValueError(f"model.camera_names has duplicates: {self.camera_names}")
        if any(not isinstance(c, str) or not c for c in self.camera_names):
            raise ValueError(f"model.camera_names must be non-empty strings: {self.camera_names}")
        _check_choice(self, "decoder_output", ("last", "first"))
        _check_choice(self, "backbone_norm", ("frozen_bn", "group_norm"))
        _check_choice(self, "compute_dtype", ("float32", "bfloat16"))
        _check_choice(self, "attention", typing.get_args(AttentionKernel))
        _check_choice(self, "dropout_masks", typing.get_args(DropoutMasks))

    # Derived sizes -----------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        """Width of the joint-state vector fed to the shared projection (qpos ⊕ effort)."""
        return self.joint_dim + self.effort_dim

    @property
    def feature_map_size(self) -> tuple[int, int]:
        """Spatial size of the ResNet18 layer4 output (PyTorch padding: overall stride 32)."""
        h, w = self.image_size

        def down(n, k, s, p):
            return (n + 2 * p - k) // s + 1

        def trunk(n):
            n = down(n, 7, 2, 3)  # conv1
            n = down(n, 3, 2, 1)  # maxpool
            for _ in range(3):  # layer2..4 first conv, 3x3 stride 2 pad 1
                n = down(n, 3, 2, 1)
            return n

        return trunk(h), trunk(w)

    @property
    def n_image_tokens(self) -> int:
        fh, fw = self.feature_map_size
        return len(self.camera_names) * fh * fw

    @property
    def encoder_seq_len(self) -> int:
        """Transformer encoder tokens: latent, joint state, optional env state, image features."""
        return 2 + (1 if self.env_state_dim else 0) + self.n_image_tokens

    def camera_index(self, name: str) -> int:
        """Position of camera `name` in `camera_names`, with a clear error for unknown names."""
        if name not in self.camera_names:
            raise KeyError(
                f"unknown camera {name!r}; this config's cameras are {list(self.camera_names)}"
                + _suggest(name, list(self.camera_names))
            )
        return self.camera_names.index(name)

    # Input spec --------------------------------------------------------------------------------
    # The one place that says which observation keys the model reads: obs_spec, check_obs,
    # policy.select_obs / identity_stats, NormStats.check, the dataset stats and sim.eval follow it.
    def obs_dims(self) -> dict[str, int]:
        """Low-dimensional observation keys this model reads -> width (float32, real units)."""
        dims = {"qpos": self.joint_dim}
        if self.effort_dim:
            dims["effort"] = self.effort_dim
        if self.env_state_dim:
            dims["env_state"] = self.env_state_dim
        return dims

    def obs_keys(self) -> tuple[str, ...]:
        """Keys of the observation dict this model reads: `obs_dims`, then "images" with cameras."""
        return (*self.obs_dims(), *(("images",) if self.camera_names else ()))

    def obs_spec(self, batch_size: int = 1) -> dict[str, Any]:
        """`jax.ShapeDtypeStruct`s of the observation dict this model reads."""
        import jax
        import jax.numpy as jnp

        spec: dict[str, Any] = {
            k: jax.ShapeDtypeStruct((batch_size, d), jnp.float32) for k, d in self.obs_dims().items()
        }
        if self.camera_names:
            h, w = self.image_size
            spec["images"] = {
                c: jax.ShapeDtypeStruct((batch_size, h, w, 3), jnp.uint8) for c in self.camera_names
            }
        return spec

    def action_spec(self, batch_size: int = 1) -> tuple[Any, Any]:
        """(action, action_is_pad) specs of a training target chunk."""
        import jax
        import jax.numpy as jnp

        return (
            jax.ShapeDtypeStruct((batch_size, self.chunk, self.action_dim), jnp.float32),
            jax.ShapeDtypeStruct((batch_size, self.chunk), jnp.bool_),
        )

    def fake_obs(self, batch_size: int = 1, seed: int = 0) -> dict[str, Any]:
        """A random observation dict matching `obs_spec` (numpy arrays), for warm-up and tests."""
        import jax
        import numpy as np

        rng = np.random.default_rng(seed)

        def make(s):
            if s.dtype == np.uint8:
                return rng.integers(0, 256, s.shape, dtype=np.uint8)
            return rng.standard_normal(s.shape).astype(np.float32)

        return jax.tree.map(make, self.obs_spec(batch_size))

    def fake_action(self, batch_size: int = 1, seed: int = 0) -> tuple[Any, Any]:
        """A random (action, action_is_pad) pair; the last 10% of steps are padding."""
        import numpy as np

        rng = np.random.default_rng(seed)
        action = rng.standard_normal((batch_size, self.chunk, self.action_dim)).astype(np.float32)
        is_pad = np.zeros((batch_size, self.chunk), bool)
        is_pad[:, self.chunk - self.chunk // 10 :] = True
        return action, is_pad

    def check_obs(self, obs: dict[str, Any]) -> None:
        """Raise a clear error if `obs` (arrays or shape structs) doesn't fit this model."""
        if not isinstance(obs, dict):
            raise TypeError(f"observation must be a dict, got {type(obs).__name__}")
        for key, dim in self.obs_dims().items():
            if key not in obs:
                hint = " (the *_tau variants read follower effort)" if key == "effort" else ""
                raise KeyError(
                    f"observation lacks {key!r}{hint}; it has keys {sorted(obs)}"
                )
            shape = tuple(obs[key].shape)
            if not shape or shape[-1] != dim:
                raise ValueError(f"observation[{key!r}] must have shape (..., {dim}), got {shape}")
        if self.camera_names:
            images = obs.get("images")
            if not isinstance(images, dict):
                raise KeyError(
                    f"observation lacks 'images' (cameras {list(self.camera_names)} expected)"
                )
            for cam in self.camera_names:
                if cam not in images:
                    raise KeyError(
                        f"observation['images'] lacks camera {cam!r}; it has {sorted(images)}"
                        + _suggest(cam, sorted(images))
                    )
                shape = tuple(images[cam].shape)
                want = (*self.image_size, 3)
                if shape[-3:] != want:
                    raise ValueError(
                        f"image {cam!r} must have shape (..., {want[0]}, {want[1]}, 3) uint8, got {shape}"
                    )


@dataclasses.dataclass(frozen=True)
class DataConfig:
    # Dataset folder (an actjax.dataset EpisodeStore); None until a dataset is chosen.
    path: str | None = None
    # Fraction of episodes held out for validation loss / best-checkpoint selection.
    val_fraction: float = 0.2
    num_workers: int = 2
    prefetch: int = 2
    # Seed of the episode split and the sampler.
    seed: int = 0
    # Control rate the policy runs at; training refuses a dataset recorded at another rate
    # (a chunk of k steps would span a different time).
    fps: float = 50.0

    def __post_init__(self):
        if self.fps <= 0:
            raise ValueError(f"data.fps must be > 0 (got {self.fps})")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"data.val_fraction must be in [0, 1) (got {self.val_fraction})")
        if self.num_workers < 0 or self.prefetch < 0:
            raise ValueError("data.num_workers and data.prefetch must be >= 0")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 16
    steps: int = 100_000
    lr: float = 2e-5
    # Learning rate of parameters under the "backbone" path.
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    # Global-norm gradient clip; None disables (the original ACT does not clip, LeRobot uses 10).
    grad_clip: float | None = 10.0
    # β of the KL term.
    kl_weight: float = 10.0
    loss: Literal["l1", "l2"] = "l1"
    seed: int = 0
    log_every: int = 100
    val_every: int = 1000
    ckpt_every: int = 5000
    keep_checkpoints: int = 3
    # Steps whose checkpoints are saved and never pruned (besides the latest keep_checkpoints and
    # the best-validation one): the steps a study evaluates (sim.experiment --eval-steps).
    keep_steps: tuple[int, ...] = ()
    # Keep the matmul/conv kernels in bf16 in the train state, with float32 master weights in the
    # optimizer state (precision.bf16_kernels, precision.master_weights); needs model.compute_dtype
    # "bfloat16" (actjax.train_state.check_train_settings). The forward reads bf16 kernels instead
    # of casting the float32 ones in every step; the masters get the same float32 gradients and
    # updates as the default's params, so the losses are the default bf16 run's (bit for bit on
    # XLA:CPU, tests/actjax/test_train.py). What changes is the state (float32 masters beside bf16
    # kernels: 2 more bytes per kernel weight) and what checkpoints hold (the bf16-rounded
    # kernels, so a float32 inference of such a run uses the rounded kernels). Off by default:
    # timed on its own on an H200 (bench/RESULTS.md, 2026-12-24) it gains nothing (415.6 ->
    # 413.7 samples/s, paper config, batch 16); the H100's 370.5 -> 492.0 with
    # model.attention "cudnn" came from the fused attention.
    bf16_params: bool = False

    def __post_init__(self):
        _check_positive(self, "batch_size steps log_every val_every ckpt_every keep_checkpoints")
        if any(s < 1 for s in self.keep_steps):
            raise ValueError(f"train.keep_steps must be steps >= 1 (got {list(self.keep_steps)})")
        if self.lr <= 0 or self.lr_backbone < 0:
            raise ValueError(f"train.lr must be > 0 and train.lr_backbone >= 0 (got {self.lr}, {self.lr_backbone})")
        if self.weight_decay < 0 or self.kl_weight < 0:
            raise ValueError("train.weight_decay and train.kl_weight must be >= 0")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"train.grad_clip must be > 0 or None (got {self.grad_clip})")
        _check_choice(self, "loss", ("l1", "l2"))


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    # Query every step and average all overlapping chunk predictions (ACT's temporal ensembling).
    temporal_ensemble: bool = True
    # Ensembling weight exp(-k·i), i = 0 for the oldest prediction.
    ensemble_k: float = 0.01
    # Without ensembling: actions executed from each chunk before re-querying; None = whole chunk.
    n_action_steps: int | None = None

    def __post_init__(self):
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"runtime.n_action_steps must be >= 1 or None (got {self.n_action_steps})")

    def action_steps(self, chunk: int) -> int:
        """Actions executed per query in chunk execution."""
        return chunk if self.n_action_steps is None else self.n_action_steps


@dataclasses.dataclass(frozen=True)
class Config:
    name: str
    # CLI: --variant act_o_tau (choices by value).
    variant: Annotated[Variant, tyro.conf.EnumChoicesFromValues]
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    train: TrainConfig = TrainConfig()
    runtime: RuntimeConfig = RuntimeConfig()

    def __post_init__(self):
        if isinstance(self.variant, str):  # tolerate Config(variant="act_o") from Python
            object.__setattr__(self, "variant", Variant.parse(self.variant))
        m = self.model
        if self.variant.uses_effort and m.effort_dim == 0:
            raise ValueError(
                f"config {self.name!r}: variant {self.variant.value!r} reads effort but "
                f"model.effort_dim == 0; set model.effort_dim={m.joint_dim} (one value per joint)"
            )
        if not self.variant.uses_effort and m.effort_dim > 0:
            raise ValueError(
                f"config {self.name!r}: variant {self.variant.value!r} does not read effort but "
                f"model.effort_dim == {m.effort_dim}; set model.effort_dim=0 or use the "
                f"{self.variant.value}_tau variant"
            )
        if self.variant.target == "follower" and m.action_dim != m.joint_dim:
            raise ValueError(
                f"config {self.name!r}: variant {self.variant.value!r} predicts future follower "
                f"joints, so model.action_dim ({m.action_dim}) must equal model.joint_dim ({m.joint_dim})"
            )
        steps = self.runtime.n_action_steps
        if steps is not None and steps > m.chunk:
            raise ValueError(
                f"config {self.name!r}: runtime.n_action_steps ({steps}) exceeds model.chunk "
                f"({m.chunk}); a chunk holds only {m.chunk} actions"
            )

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(_to_jsonable(self), indent=indent, sort_keys=False)

    @classmethod
    def from_json(cls, s: str | bytes) -> Config:
        data = json.loads(s)
        if not isinstance(data, dict):
            raise ValueError("config JSON must be an object")
        return _from_jsonable(cls, data, "config")

    def replace(self, **changes) -> Config:
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------------------------
# JSON (exact round trip: enums by value, tuples from lists, unknown fields rejected)


def _to_jsonable(x):
    if dataclasses.is_dataclass(x):
        return {f.name: _to_jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, enum.Enum):
        return x.value
    if isinstance(x, tuple | list):
        return [_to_jsonable(v) for v in x]
    return x


def _from_jsonable(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object, got {value!r}")
        if hasattr(tp, "migrate_json"):  # fields renamed since a config was saved
            value = tp.migrate_json(value)
        hints = typing.get_type_hints(tp)
        names = {f.name for f in dataclasses.fields(tp)}
        unknown = set(value) - names
        if unknown:
            raise ValueError(
                f"{where}: unknown field(s) {sorted(unknown)}; {tp.__name__} has {sorted(names)}"
            )
        kwargs = {k: _from_jsonable(hints[k], v, f"{where}.{k}") for k, v in value.items()}
        return tp(**kwargs)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return Variant.parse(value) if tp is Variant else tp(value)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _from_jsonable(inner, value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_jsonable(args[0], v, where) for v in value)
        return tuple(_from_jsonable(a, v, where) for a, v in zip(args, value, strict=True))
    if tp is float and isinstance(value, int):
        return float(value)
    return value


# ----------------------------------------------------------------------------------------------
# Registry

CONFIGS: dict[str, Config] = {}

ALOHA_SOLO_CAMERAS = ("cam_high", "cam_low", "cam_left_wrist")


def register(config: Config) -> Config:
    """Add a complete config to the registry (names are unique)."""
    if config.name in CONFIGS:
        raise ValueError(f"config {config.name!r} is already registered")
    CONFIGS[config.name] = config
    return config


class ConfigError(UserError, KeyError):
    """An unknown config name; the message suggests the registered names it was probably meant as."""

    def __str__(self) -> str:  # KeyError's str() would quote the message
        return str(self.args[0])


def get_config(name: str) -> Config:
    """The registered config `name`; suggests close matches on a typo."""
    try:
        return CONFIGS[name]
    except KeyError:
        raise ConfigError(
            f"unknown config {name!r}" + (_suggest(name, list(CONFIGS)) or f"; known configs: {sorted(CONFIGS)}")
        ) from None


def aloha_solo(variant: str | Variant, **model_overrides) -> Config:
    """The paper's real-robot setup: ALOHA Solo, 3 cameras at 480x640, 7 joints."""
    variant = Variant.parse(variant)
    model = ModelConfig(
        camera_names=ALOHA_SOLO_CAMERAS,
        image_size=(480, 640),
        joint_dim=7,
        action_dim=7,
        effort_dim=7 if variant.uses_effort else 0,
        **model_overrides,
    )
    return Config(
        name=f"aloha_solo_{variant.value}",
        variant=variant,
        model=model,
        data=DataConfig(path=f"data/aloha_solo_{variant.value}"),
        train=TrainConfig(batch_size=16, lr=2e-5, kl_weight=10.0),
        runtime=RuntimeConfig(temporal_ensemble=True, ensemble_k=0.01),
    )


def state_only(
    task: str,
    variant: str | Variant,
    *,
    env_state_dim: int = 0,
    joint_dim: int = 7,
    data_path: str | None = None,
    model: dict[str, Any] | None = None,
    train: dict[str, Any] | None = None,
    runtime: dict[str, Any] | None = None,
) -> Config:
    """A camera-free config for a simulated task, named `<task>_<variant>`.

    `model`/`train`/`runtime` hold field overrides for those sections.
    """
    variant = Variant.parse(variant)
    model_cfg = ModelConfig(
        camera_names=(),
        joint_dim=joint_dim,
        action_dim=joint_dim,
        effort_dim=joint_dim if variant.uses_effort else 0,
        env_state_dim=env_state_dim,
        **(model or {}),
    )
    return Config(
        name=f"{task}_{variant.value}",
        variant=variant,
        model=model_cfg,
        data=DataConfig(path=data_path or f"data/{task}"),
        train=TrainConfig(**(train or {})),
        runtime=RuntimeConfig(**(runtime or {})),
    )


for _v in Variant:
    register(aloha_solo(_v))

register(
    Config(
        name="debug",
        variant=Variant.ACT_O_TAU,
        model=ModelConfig(
            hidden_dim=32,
            ff_dim=64,
            n_heads=2,
            n_encoder_layers=1,
            n_decoder_layers=1,
            n_vae_encoder_layers=1,
            latent_dim=8,
            chunk=10,
            camera_names=(),
            effort_dim=7,
        ),
        data=DataConfig(path="data/examples/debug", val_fraction=0.2, num_workers=0, prefetch=2),
        train=TrainConfig(
            batch_size=8, steps=200, lr=1e-3, lr_backbone=1e-3, log_every=20, val_every=100,
            ckpt_every=100, keep_checkpoints=2,
        ),
        runtime=RuntimeConfig(temporal_ensemble=True, ensemble_k=0.01),
    )
)

# State-only configs of the simulated tasks (foam_stop_act_o_tau, ...) and their one-camera
# twins (foam_stop_act_o_tau_cam, ...), from the settings in actjax/configs_sim.py.
for _task, _env_state_dim in configs_sim.SIM_TASK_ENV_STATE_DIM.items():
    for _v in Variant:
        register(state_only(_task, _v, env_state_dim=_env_state_dim,
                            data_path=configs_sim.data_path(_task), model=dict(configs_sim.SIM_MODEL),
                            train=dict(configs_sim.SIM_TRAIN), runtime=dict(configs_sim.SIM_RUNTIME)))
        _state = CONFIGS[f"{_task}_{_v.value}"]
        register(dataclasses.replace(
            _state, name=f"{_state.name}_cam",
            model=dataclasses.replace(_state.model, **configs_sim.SIM_CAM),
            data=dataclasses.replace(_state.data, path=configs_sim.cam_data_path(_task))))
