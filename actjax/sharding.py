"""Data parallelism: a 1-D "data" mesh over all visible devices, batch split, state replicated."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"


def make_mesh(devices=None) -> jax.sharding.Mesh:
    devices = list(jax.devices() if devices is None else devices)
    # Auto axes: XLA propagates the batch sharding through the model (jax >= 0.7 defaults
    # make_mesh to Explicit axes, which would require sharding annotations inside the model).
    return jax.make_mesh((len(devices),), (DATA_AXIS,), devices=devices,
                         axis_types=(jax.sharding.AxisType.Auto,))


def replicated(mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharding(mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))


def check_batch_size(global_batch: int, mesh) -> None:
    n = mesh.devices.size
    if global_batch % n:
        raise ValueError(
            f"train.batch_size {global_batch} is not divisible by the {n} devices of the data-parallel "
            f"mesh; set --train.batch-size to a multiple of {n}"
        )


def process_slice(global_batch: int) -> slice:
    """This process's rows of a global batch (all rows on a single host)."""
    n, i = jax.process_count(), jax.process_index()
    per = global_batch // n
    return slice(i * per, (i + 1) * per)


def to_global(batch, mesh, global_batch: int):
    """Numpy batch (the full global batch, identical on every process) -> sharded jax arrays."""
    sharding = batch_sharding(mesh)
    rows = process_slice(global_batch)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(
        sharding, np.ascontiguousarray(x[rows]), (global_batch, *x.shape[1:])), batch)
