"""Data parallelism on JAX's own engine: one `data` mesh axis over every device.

Parameters and optimiser state are replicated; each batch is split along its first axis. XLA
inserts the gradient all-reduce itself, so the train steps are the single-device functions,
unchanged. Multi-host: `initialize(distributed=True)` calls `jax.distributed.initialize()`,
and each process contributes its slice of the global batch.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, NamedSharding, PartitionSpec as P

PyTree = Any


def initialize(distributed: bool = False) -> None:
    """Joins a multi-host run (coordinator address etc. come from the environment, as
    `jax.distributed.initialize` documents: SLURM, Open MPI, or JAX_COORDINATOR_ADDRESS...)."""
    if distributed:
        jax.distributed.initialize()


def data_mesh(devices: list | None = None) -> jax.sharding.Mesh:
    """A 1-D mesh named `data` over `devices` (default: every device of every process)."""
    devices = list(devices) if devices is not None else jax.devices()
    # Auto axes: code under vmap / lax.map / while_loop must see sharded inputs (STYLE.md).
    return jax.sharding.Mesh(np.asarray(devices), ("data",), axis_types=(AxisType.Auto,))


def replicate(tree: PyTree, mesh: jax.sharding.Mesh) -> PyTree:
    return jax.device_put(tree, NamedSharding(mesh, P()))


def check_batch_size(batch_size: int, mesh: jax.sharding.Mesh) -> None:
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(f"batch size {batch_size} is not divisible by the {n} devices of the data mesh")


def shard_batch(batch: dict, mesh: jax.sharding.Mesh, axis: int = 0) -> dict:
    """Places a global batch (numpy, identical on every process) split along `axis`.

    With several processes each one keeps only its own rows
    (`make_array_from_process_local_data`), so no host holds another's slice on device.
    """
    sharding = NamedSharding(mesh, P(*([None] * axis), "data"))
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    pc, pi = jax.process_count(), jax.process_index()

    def local(x):
        rows = x.shape[axis] // pc
        mine = np.take(x, np.arange(pi * rows, (pi + 1) * rows), axis=axis)
        return jax.make_array_from_process_local_data(sharding, mine, x.shape)

    return jax.tree.map(local, batch)
