"""Shared fixtures for actjax tests: tiny configs and a session cache of built, compiled models.

Building and compiling even a tiny ACT costs seconds on 2 loaded cores, so every distinct
ModelConfig is initialised once per session and its jitted forward reused.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path

import jax
import pytest
from flax import nnx

from actjax.config import Config, DataConfig, ModelConfig, RuntimeConfig, TrainConfig, Variant
from actjax.dataset.synthetic import write_synthetic_dataset
from actjax.model import init_state

TINY_MODEL = dict(
    hidden_dim=16,
    ff_dim=32,
    n_heads=2,
    n_encoder_layers=1,
    n_decoder_layers=2,
    n_vae_encoder_layers=1,
    latent_dim=4,
    chunk=6,
    dropout=0.1,
)
TINY_IMAGE = (32, 32)


def tiny_config(
    variant: str | Variant = "act_o_tau",
    cameras: tuple[str, ...] = (),
    name: str = "tiny",
    runtime: RuntimeConfig | None = None,
    **model_overrides,
) -> Config:
    """A complete, very small config (state-only unless `cameras` are given)."""
    variant = Variant.parse(variant)
    fields = {**TINY_MODEL, "camera_names": tuple(cameras), "image_size": TINY_IMAGE}
    fields["effort_dim"] = 7 if variant.uses_effort else 0
    fields.update(model_overrides)
    return Config(
        name=name,
        variant=variant,
        model=ModelConfig(**fields),
        data=DataConfig(),
        train=TrainConfig(batch_size=2, steps=10),
        runtime=runtime or RuntimeConfig(),
    )


@dataclasses.dataclass
class Built:
    """A model initialised once: graphdef, state and a jitted forward over (state, obs, ...)."""

    config: ModelConfig
    graphdef: nnx.GraphDef
    state: nnx.State

    def model(self, state=None):
        return nnx.merge(self.graphdef, self.state if state is None else state)

    @functools.cached_property
    def forward(self):
        """jit(state, obs, action, is_pad, key, train) -> (pred, (mu, logvar))."""
        graphdef = self.graphdef

        def fwd(state, obs, action=None, is_pad=None, key=None, train=False):
            return nnx.merge(graphdef, state)(obs, action, is_pad, key=key, train=train)

        return jax.jit(fwd, static_argnames=("train",))


@pytest.fixture(scope="session")
def build():
    """build(model_config) -> Built, cached per ModelConfig for the whole session."""
    cache: dict[tuple[ModelConfig, int], Built] = {}  # frozen dataclasses hash by value

    def get(model_config: ModelConfig, seed: int = 0) -> Built:
        if (model_config, seed) not in cache:
            graphdef, state = init_state(model_config, seed)
            cache[(model_config, seed)] = Built(model_config, graphdef, state)
        return cache[(model_config, seed)]

    return get


@pytest.fixture(scope="session")
def tiny():
    """The `tiny_config(variant, cameras, ...)` factory."""
    return tiny_config


EXAMPLE_DATASET = Path(__file__).resolve().parents[2] / "data" / "examples" / "foam_stop"


@pytest.fixture
def foam_copy(tmp_path):
    """foam_copy(episodes=3) -> a tiny copy of the shipped foam_stop dataset (meta, stats and its
    first episodes) in tmp_path/foam, to damage freely."""
    def make(episodes: int = 3) -> Path:
        dst = tmp_path / "foam"
        (dst / "episodes").mkdir(parents=True)
        for name in ("meta.json", "norm_stats.json"):
            shutil.copy(EXAMPLE_DATASET / name, dst / name)
        for i in range(episodes):
            shutil.copytree(EXAMPLE_DATASET / "episodes" / f"{i:06d}", dst / "episodes" / f"{i:06d}")
        return dst

    return make


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """A small synthetic dataset (3 episodes of 30-50 steps) for the training tests."""
    path = tmp_path_factory.mktemp("data") / "syn"
    write_synthetic_dataset(path, 3, lengths=(30, 50), seed=0)
    return path

