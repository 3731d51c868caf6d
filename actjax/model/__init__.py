"""The ACT model (Flax NNX), its loss, and helpers to build or describe its state functionally."""

from __future__ import annotations

import jax
from flax import nnx

from actjax.config import ModelConfig
from actjax.model.act import ACT
from actjax.model.loss import act_loss, kl_divergence
from actjax.model.resnet import FrozenStat

__all__ = [
    "ACT",
    "FrozenStat",
    "abstract_model",
    "act_loss",
    "count_params",
    "init_model",
    "init_state",
    "kl_divergence",
    "merge_params",
]


def abstract_model(config: ModelConfig) -> tuple[nnx.GraphDef, nnx.State]:
    """(graphdef, state of ShapeDtypeStructs) without allocating anything."""
    model = nnx.eval_shape(lambda: ACT(config, rngs=nnx.Rngs(0)))
    return nnx.split(model)


def init_state(config: ModelConfig, seed: int = 0) -> tuple[nnx.GraphDef, nnx.State]:
    """(graphdef, freshly initialised state). Eager: the initialisers draw on the host (fast)."""
    return nnx.split(ACT(config, rngs=nnx.Rngs(params=seed)))


def init_model(config: ModelConfig, seed: int = 0) -> ACT:
    """A freshly initialised ACT (see `init_state`)."""
    return nnx.merge(*init_state(config, seed))


def count_params(config: ModelConfig, trainable_only: bool = True) -> int:
    """Number of scalars in nnx.Param leaves (or in the whole state), computed abstractly."""
    model = nnx.eval_shape(lambda: ACT(config, rngs=nnx.Rngs(0)))
    state = nnx.state(model, nnx.Param) if trainable_only else nnx.state(model)
    return sum(int(x.size) for x in jax.tree.leaves(state))


def merge_params(graphdef: nnx.GraphDef, abstract_state: nnx.State, params: dict) -> ACT:
    """Rebuild a model from a pure dict of its full state (Params and frozen BN statistics).

    Raises a clear error when the dict's tree differs from the model's (another variant's or
    another config's checkpoint).
    """
    want = nnx.to_pure_dict(abstract_state)
    want_paths = {jax.tree_util.keystr(p): x.shape for p, x in jax.tree_util.tree_leaves_with_path(want)}
    got_paths = {
        jax.tree_util.keystr(p): getattr(x, "shape", None) for p, x in jax.tree_util.tree_leaves_with_path(params)
    }
    missing = sorted(set(want_paths) - set(got_paths))
    extra = sorted(set(got_paths) - set(want_paths))
    wrong = sorted(k for k in set(want_paths) & set(got_paths) if tuple(want_paths[k]) != tuple(got_paths[k]))
    if missing or extra or wrong:
        lines = []
        if missing:
            lines.append(f"missing {len(missing)} entries, e.g. {missing[:3]}")
        if extra:
            lines.append(f"unexpected {len(extra)} entries, e.g. {extra[:3]}")
        if wrong:
            k = wrong[0]
            lines.append(f"{len(wrong)} shape mismatches, e.g. {k}: model {want_paths[k]} vs params {got_paths[k]}")
        raise ValueError(
            "params do not fit this model config (" + "; ".join(lines) + "). Was the checkpoint "
            "trained with another variant, camera set or size? Load it with its own config."
        )
    state = jax.tree.map(lambda x: x, abstract_state)
    nnx.replace_by_pure_dict(state, params)
    return nnx.merge(graphdef, state)
