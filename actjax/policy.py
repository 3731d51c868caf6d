"""Policy runtime: one compiled chunk function, temporal ensembling and chunk execution.

    policy = Policy.load(run_dir)                 # or Policy(config, params, norm_stats)
    policy.step                                   # the checkpoint step it loaded
    chunk = policy.infer_chunk(obs)               # numpy (B, k, A), real units, z = 0
    ctrl = policy.controller()                    # per config.runtime
    carry = ctrl.init(batch_size)
    carry, action = ctrl.step(policy.params, carry, obs)   # pure; jit / vmap / lax.scan it

`chunk_fn(params, obs)` is a pure function (NNX merged inside plain `jax.jit`); observations and
actions are in real units and normalisation happens inside it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from actjax.checkpoint import load_for_inference
from actjax.config import Config, InferenceDtype, ModelConfig
from actjax.model import ACT, abstract_model, merge_params
from actjax.model.act import check_image_convention
from actjax.model.precision import cast_for_inference, inference_dtype
from actjax.normalize import NormStats


def select_obs(model_config: ModelConfig, obs: dict) -> dict:
    """The part of an observation dict the model reads (drops qvel, extra cameras, ...)."""
    check_image_convention(model_config, obs)
    model_config.check_obs(obs)
    out = {k: obs[k] for k in model_config.obs_dims()}
    if model_config.camera_names:
        out["images"] = {c: obs["images"][c] for c in model_config.camera_names}
    return out


def make_chunk_fn(
    config: Config, graphdef: nnx.GraphDef, norm_stats: NormStats
) -> Callable[[dict, dict], jax.Array]:
    """Pure `(params, obs) -> chunk` in real units with z = 0 (not jitted)."""
    model_config = config.model

    def chunk_fn(params: dict, obs: dict) -> jax.Array:
        obs = select_obs(model_config, obs)
        obs = jax.tree.map(jnp.asarray, obs)
        low_dim = {k: v.astype(jnp.float32) for k, v in obs.items() if k != "images"}
        obs_norm = {**norm_stats.normalize_obs(low_dim), **({"images": obs["images"]} if "images" in obs else {})}
        model = nnx.merge(graphdef, params)
        pred, _ = model(obs_norm)
        return norm_stats.unnormalize_action(pred)

    return chunk_fn


# ----------------------------------------------------------------------------------------------
# Controllers


@dataclasses.dataclass(frozen=True)
class Controller:
    """Turns chunk predictions into one action per control step, as a pure step function.

    Temporal ensembling: query every step; the action for step t is the weighted average of all
    chunk entries predicted for t, weight exp(-k·i) with i = 0 for the oldest prediction. Kept as
    a fixed-shape online accumulator: weighted sums and weight totals for the next k steps.
    Chunk execution: query every `n_action_steps` steps (`lax.cond`) and play the chunk.

    `step` works on any leading batch shape of `obs` (including none, under `vmap`), as long as
    the carry came from `init` with the same batch size.
    """

    chunk_fn: Callable[[Any, dict], jax.Array]
    chunk: int
    action_dim: int
    temporal_ensemble: bool
    ensemble_k: float = 0.01
    n_action_steps: int = 1

    def __post_init__(self):
        if not 1 <= self.n_action_steps <= self.chunk:
            raise ValueError(f"n_action_steps must be in [1, chunk={self.chunk}], got {self.n_action_steps}")

    def init(self, batch_size: int | None = 1) -> dict[str, jax.Array]:
        """A fresh carry (episode start). `batch_size=None` gives an unbatched carry."""
        lead = () if batch_size is None else (batch_size,)
        k, a = self.chunk, self.action_dim
        if self.temporal_ensemble:
            return {
                "sum": jnp.zeros((*lead, k, a), jnp.float32),  # Σ w·prediction for steps t..t+k-1
                "weight": jnp.zeros((*lead, k), jnp.float32),  # Σ w
                "count": jnp.zeros((*lead, k), jnp.int32),  # predictions so far per future step
            }
        return {"chunk": jnp.zeros((*lead, k, a), jnp.float32), "t": jnp.zeros(lead, jnp.int32)}

    def step(self, params, carry: dict, obs: dict) -> tuple[dict, jax.Array]:
        if self.temporal_ensemble:
            return self._ensemble_step(params, carry, obs)
        return self._chunk_step(params, carry, obs)

    def jitted(self, frozen_params=None) -> Callable:
        """`jax.jit(step)` with the carry donated, for a control thread. Given `frozen_params`,
        they are compiled in as constants (Policy's freeze) and the function takes (carry, obs)."""
        if frozen_params is None:
            return jax.jit(self.step, donate_argnums=(1,))
        return jax.jit(lambda carry, obs: self.step(frozen_params, carry, obs), donate_argnums=(0,))

    def _ensemble_step(self, params, carry, obs):
        chunk = self.chunk_fn(params, obs).astype(jnp.float32)  # (..., k, A)
        weights = jnp.exp(-self.ensemble_k * jnp.arange(self.chunk, dtype=jnp.float32))
        w = weights[carry["count"]]  # this prediction's age rank at each future step
        total = carry["sum"] + w[..., None] * chunk
        weight = carry["weight"] + w
        action = total[..., 0, :] / weight[..., 0, None]

        def shift(x):  # drop step t, open an empty slot for step t+k
            return jnp.concatenate([x[..., 1:], jnp.zeros_like(x[..., :1])], axis=-1)

        new = {
            "sum": jnp.concatenate([total[..., 1:, :], jnp.zeros_like(total[..., :1, :])], axis=-2),
            "weight": shift(weight),
            "count": shift(carry["count"] + 1),
        }
        return new, action

    def _chunk_step(self, params, carry, obs):
        t = carry["t"]
        due = t % self.n_action_steps == 0
        chunk = jax.lax.cond(
            jnp.any(due),
            lambda: jnp.where(due[..., None, None], self.chunk_fn(params, obs).astype(jnp.float32), carry["chunk"]),
            lambda: carry["chunk"],
        )
        index = (t % self.n_action_steps)[..., None, None]
        action = jnp.take_along_axis(chunk, jnp.broadcast_to(index, (*chunk.shape[:-2], 1, 1)), axis=-2)[..., 0, :]
        return {"chunk": chunk, "t": t + 1}, action


# ----------------------------------------------------------------------------------------------
# Policy


class Policy:
    """Params + config + NormStats, with a compiled chunk function warmed up at construction."""

    def __init__(
        self,
        config: Config,
        params: dict | nnx.State,
        norm_stats: NormStats,
        *,
        warmup_batch: int | None = 1,
        compute_dtype: InferenceDtype = "config",
        step: int | None = None,
        freeze: bool = False,
    ):
        """`compute_dtype`: "config" runs in the checkpoint's dtype; "auto" in this CPU's faster one
        (actjax.model.precision.inference_dtype); "float32" / "bfloat16" as named. `step`: the
        checkpoint step the params were read from (Policy.load sets it), None for params from
        elsewhere. `freeze`: `infer_chunk` runs a program with the weights compiled in as
        constants (torch's "freezing"), so XLA evaluates what depends on the weights alone (the
        decoder's first layer up to its cross-attention queries) once at compile time and may lay
        the weights out for its kernels: ≈ 10 % off the CPU chunk (bench/RESULTS.md), for a second
        copy of the weights inside the program, a longer first compile (8.3 against 2.7 s for a
        1-camera paper config on 2 cores) and, under the persistent compilation cache, an entry
        the size of the weights per checkpoint. `params` and `controller()` are unchanged; a
        later change to `params` does not reach a frozen `infer_chunk`."""
        dtype = inference_dtype(compute_dtype, config.model.compute_dtype)
        if dtype != config.model.compute_dtype:
            config = dataclasses.replace(config, model=dataclasses.replace(config.model, compute_dtype=dtype))
        norm_stats.check(config.model)
        self.config = config
        self.norm_stats = norm_stats
        self.step = step
        graphdef, abstract = abstract_model(config.model)
        if isinstance(params, nnx.State):
            params = nnx.to_pure_dict(params)
        model = merge_params(graphdef, abstract, params)
        self.graphdef, state = nnx.split(model)
        # bf16 configs: matmul kernels cast once here, not inside every call (actjax.model.precision)
        # A pure dict, not nnx.State: it flattens in C++ at every call (actjax.train_state).
        self.params: dict = jax.device_put(nnx.to_pure_dict(cast_for_inference(state, config.model)))
        self.chunk_fn = make_chunk_fn(config, self.graphdef, norm_stats)
        self.frozen = freeze
        if freeze:
            weights = self.params
            self._infer = jax.jit(lambda obs: self.chunk_fn(weights, obs))
        else:
            chunk = jax.jit(self.chunk_fn)
            self._infer = lambda obs: chunk(self.params, obs)
        self.compile_s: float | None = None
        self.infer_ms: float | None = None
        if warmup_batch:
            start = time.perf_counter()
            self.infer_chunk(config.model.fake_obs(warmup_batch))
            self.compile_s = time.perf_counter() - start

    @classmethod
    def load(cls, run_dir, step: int | None = None, **kwargs) -> Policy:
        """A policy from a training run folder (best-validation step unless `step` is given);
        `.step` says which step it loaded (another one than asked for "best" where that one was
        damaged: restore() warns and falls back)."""
        ckpt = load_for_inference(run_dir, step)
        return cls(ckpt.config, ckpt.params, ckpt.norm_stats, step=ckpt.step, **kwargs)

    @classmethod
    def random_init(cls, config: Config, norm_stats: NormStats | None = None, seed: int = 0, **kwargs) -> Policy:
        """An untrained policy (benchmarks, tests); identity NormStats unless given."""
        model = ACT(config.model, rngs=nnx.Rngs(seed))
        return cls(config, nnx.to_pure_dict(nnx.state(model)), norm_stats or identity_stats(config.model), **kwargs)

    def infer_chunk(self, obs: dict) -> np.ndarray:
        """Action chunk(s) (..., k, A) in real units for observation(s) with any leading batch shape."""
        check_image_convention(self.config.model, obs)
        self.config.model.check_obs(obs)
        for key in self.config.model.obs_dims():
            if not np.isfinite(np.asarray(obs[key])).all():
                raise ValueError(
                    f"observation[{key!r}] contains NaN/inf ({np.asarray(obs[key]).tolist()}); a sensor "
                    "read failed: re-read it or hold the last good value before querying the policy"
                )
        start = time.perf_counter()
        chunk = np.asarray(self._infer(select_obs(self.config.model, obs)))
        self.infer_ms = (time.perf_counter() - start) * 1e3
        return chunk

    def controller(
        self,
        temporal_ensemble: bool | None = None,
        n_action_steps: int | None = None,
        ensemble_k: float | None = None,
    ) -> Controller:
        """A controller per `config.runtime`, with optional overrides."""
        rt = self.config.runtime
        chunk = self.config.model.chunk
        return Controller(
            chunk_fn=self.chunk_fn,
            chunk=chunk,
            action_dim=self.config.model.action_dim,
            temporal_ensemble=rt.temporal_ensemble if temporal_ensemble is None else temporal_ensemble,
            ensemble_k=rt.ensemble_k if ensemble_k is None else ensemble_k,
            n_action_steps=n_action_steps or rt.action_steps(chunk),
        )


def identity_stats(model_config: ModelConfig) -> NormStats:
    """Mean 0 / std 1 stats of the right widths (untrained policies, benchmarks)."""
    dims = {**model_config.obs_dims(), "action": model_config.action_dim}
    return NormStats({k: (np.zeros(d), np.ones(d)) for k, d in dims.items()})
