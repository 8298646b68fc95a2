"""Data parallelism on JAX's own engine: one `data` mesh axis over every device.

Parameters and optimiser state are replicated; each batch is split along its first axis. XLA
inserts the gradient all-reduce itself, so the train steps are the single-device functions,
unchanged. Multi-host: `initialize(distributed=True)` calls `jax.distributed.initialize()`;
every process builds the same global batch (a pure function of seed and step) and puts only
its own rows on its devices (`local_rows`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

PyTree = Any


def initialize(
    distributed: bool = False,
    *,
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    timeout_s: int = 300,
) -> None:
    """Joins a multi-host run; with `distributed=False`, does nothing.

    Unset arguments come from `JAX_COORDINATOR_ADDRESS` ("host:port" of process 0),
    `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID`, else from jax's cluster detection (SLURM,
    Open MPI, ...). `timeout_s` bounds the wait for the peers at start-up and the heartbeat
    and shutdown waits, so a dead peer ends the run instead of hanging it.
    """
    if not distributed:
        return
    jax.distributed.initialize(
        coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS"),
        num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES"),
        process_id if process_id is not None else _env_int("JAX_PROCESS_ID"),
        initialization_timeout=timeout_s,
        heartbeat_timeout_seconds=timeout_s,
        shutdown_timeout_seconds=timeout_s,
    )


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None:
        return None
    if not value.strip().isdigit():
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def data_mesh(devices: list | None = None) -> jax.sharding.Mesh:
    """A 1-D mesh named `data` over `devices` (default: every device of every process)."""
    devices = list(devices) if devices is not None else jax.devices()
    # Auto axes: code under vmap / lax.map / while_loop must see sharded inputs.
    return jax.sharding.Mesh(np.asarray(devices), ("data",), axis_types=(AxisType.Auto,))


def replicate(tree: PyTree, mesh: jax.sharding.Mesh) -> PyTree:
    return jax.device_put(tree, NamedSharding(mesh, P()))


def check_batch_size(batch_size: int, mesh: jax.sharding.Mesh) -> None:
    n = mesh.devices.size
    if batch_size % n:
        raise ValueError(
            f"batch size {batch_size} is not divisible by the {n} devices of the data mesh"
        )


def split_rows(n: int, owners: Sequence[int]) -> dict[int, np.ndarray]:
    """How the `data` axis splits n rows among processes.

    Position k of the D-device mesh holds rows [k n / D, (k + 1) n / D), and a process
    holds the rows of its positions, ascending (the order `make_array_from_process_local_data`
    reads them in).

    Args:
      n: rows of the global batch axis, divisible by D.
      owners: [D] the process index of each mesh position.

    Returns:
      {process index: its rows [n * (its positions) / D] int64}; together they are
      0..n-1, each once.
    """
    d = len(owners)
    if n % d:
        raise ValueError(f"batch size {n} is not divisible by the {d} devices of the data mesh")
    per = n // d
    rows: dict[int, list[np.ndarray]] = {}
    for k, p in enumerate(owners):
        rows.setdefault(int(p), []).append(np.arange(k * per, (k + 1) * per))
    return {p: np.concatenate(r) for p, r in rows.items()}


def local_rows(n: int, mesh: jax.sharding.Mesh) -> np.ndarray:
    """The rows of a global batch axis of length n that this process's devices hold."""
    owners = [d.process_index for d in mesh.devices.flat]
    return split_rows(n, owners)[jax.process_index()]


def shard_batch(batch: dict, mesh: jax.sharding.Mesh, axis: int = 0) -> dict:
    """Places a global batch (numpy, identical on every process) split along `axis`.

    With several processes each one keeps only its own rows (`local_rows`) and hands them to
    `make_array_from_process_local_data`, so no host puts another's slice on a device.
    """
    sharding = NamedSharding(mesh, P(*([None] * axis), "data"))
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)

    def local(x):
        mine = np.take(x, local_rows(x.shape[axis], mesh), axis=axis)
        return jax.make_array_from_process_local_data(sharding, mine, x.shape)

    return jax.tree.map(local, batch)
