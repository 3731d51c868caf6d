"""ACT's training objective: masked reconstruction + β·KL(q(z | s, a) || N(0, I))."""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp


def kl_divergence(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL to the unit Gaussian, summed over latent dims, averaged over the batch."""
    mu = mu.astype(jnp.float32).reshape(-1, mu.shape[-1])
    logvar = logvar.astype(jnp.float32).reshape(-1, logvar.shape[-1])
    kl = -0.5 * (1.0 + logvar - mu**2 - jnp.exp(logvar))
    return kl.sum(-1).mean()


def act_loss(
    pred: jax.Array,
    action: jax.Array,
    action_is_pad: jax.Array,
    mu: jax.Array | None,
    logvar: jax.Array | None,
    *,
    kl_weight: float,
    kind: Literal["l1", "l2"] = "l1",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Reconstruction error over valid (non-padded) elements divided by their count, + β·KL.

    The denominator counts valid elements only (LeRobot after PR #3442): the original ACT's mean
    over all elements dilutes the loss of episodes' last chunks, which are mostly padding.
    """
    if kind not in ("l1", "l2"):
        raise ValueError(f"loss kind must be 'l1' or 'l2', got {kind!r}")
    if pred.shape != action.shape or action.shape[:-1] != action_is_pad.shape:
        raise ValueError(
            f"act_loss: pred {pred.shape}, action {action.shape} and action_is_pad "
            f"{action_is_pad.shape} must be (..., k, A), (..., k, A), (..., k)"
        )
    err = pred.astype(jnp.float32) - action.astype(jnp.float32)
    err = jnp.abs(err) if kind == "l1" else jnp.square(err)
    valid = jnp.broadcast_to(~action_is_pad.astype(bool)[..., None], err.shape)
    count = jnp.maximum(valid.sum(), 1)
    recon = jnp.where(valid, err, 0.0).sum() / count
    metrics = {kind: recon}
    loss = recon
    if mu is not None:
        kl = kl_divergence(mu, logvar)
        loss = loss + kl_weight * kl
        metrics["kl"] = kl
    metrics["loss"] = loss
    return loss, metrics
