"""Data-parallel learner steps over a device mesh (the pmap-style learner of the design card).

The learner state (expert, LoRA, critics, optimiser moments) is replicated;
every batch is split along its batch axis over the mesh's ``data`` axis. The
update functions are the same jitted functions as on one device: XLA's SPMD
partitioner turns the batch means in the losses into per-device partial sums
plus an all-reduce, so gradients are averaged over the global batch exactly as
on one device. ``jax.pmap`` is in maintenance in current JAX (it is built on
shard_map now), hence jit with ``NamedSharding``.

Multi-host: call ``jax.distributed.initialize(coordinator_address, num_processes,
process_id)`` in every learner process before building the mesh (on CPU, with
``jax_cpu_collectives_implementation`` set to "gloo"); ``jax.devices()`` then spans all
processes. ``replicate`` places the same host state on every device, each process its own
copies, and ``shard_local_batch`` turns each process's slice of the global batch into global
arrays (``jax.make_array_from_process_local_data``); the jitted learner steps are unchanged.
tests/scripts/multihost_cta.py runs two such processes on loopback.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = [
    "make_mesh",
    "replicate",
    "batch_axis",
    "batch_sharding",
    "shard_batch",
    "shard_local_batch",
    "committed",
    "all_committed",
]


def make_mesh(num_devices: int | None = None) -> Mesh:
    devices = jax.devices()
    n = len(devices) if num_devices is None else num_devices
    if not 0 < n <= len(devices):
        raise ValueError(f"asked for {n} devices, {len(devices)} are visible")
    return Mesh(np.asarray(devices[:n]), ("data",))


def committed(tree):
    """``tree`` with every array not yet committed to a device put on the default device.

    XLA compiles a jitted function once per argument placement: a state fresh from numpy or an
    initialiser (uncommitted) and the same state returned by a jitted step (committed) each
    compile the whole program. Committing before the first call makes it one compile. A tree
    already committed is returned as it is (the fast path of every call after the first)."""
    if all_committed(tree):
        return tree
    dev = jax.config.jax_default_device or jax.devices()[0]  # a jax.default_device(...) context wins
    if isinstance(dev, str):
        dev = jax.devices(dev)[0]
    return jax.tree.map(lambda x: x if getattr(x, "committed", False) else jax.device_put(x, dev), tree)


def all_committed(tree) -> bool:
    return all(getattr(x, "committed", False) for x in jax.tree.leaves(tree))


def replicate(tree, mesh: Mesh):
    """``tree`` replicated on every device of ``mesh``. With several processes each must pass the
    same values: each places the copies of its own devices."""
    sharding = NamedSharding(mesh, P())
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree.map(one, jax.device_get(tree))


def batch_axis(path) -> int:
    """The batch axis of a learner batch's leaf at ``path``: 1 for contexts' k/v (layers, batch,
    ...), 0 for everything else."""
    return 1 if any(getattr(k, "name", None) in ("k", "v") for k in path) else 0


def batch_sharding(batch, mesh: Mesh):
    """Sharding tree for a learner batch: batch axis 0, except contexts' k/v (batch axis 1)."""
    n = mesh.devices.size

    def spec(path, x):
        if getattr(x, "ndim", 0) == 0:
            return NamedSharding(mesh, P())
        axis = batch_axis(path)
        if x.shape[axis] % n:
            raise ValueError(
                f"batch dim {x.shape[axis]} of {jax.tree_util.keystr(path)} is not divisible by {n} devices"
            )
        parts = [None] * x.ndim
        parts[axis] = "data"
        return NamedSharding(mesh, P(*parts))

    return jax.tree_util.tree_map_with_path(spec, batch)


def shard_batch(batch, mesh: Mesh):
    return jax.device_put(batch, batch_sharding(batch, mesh))


def shard_local_batch(local_batch, mesh: Mesh):
    """Multi-host: this process's slice of the global batch (its rows along each leaf's batch axis,
    process ``jax.process_index()`` of ``jax.process_count()`` in device order) as global arrays
    sharded as ``batch_sharding`` shards a whole batch; scalars must be equal on every process."""
    nproc = jax.process_count()

    def one(path, x):
        x = np.asarray(x)
        if x.ndim == 0:
            return jax.make_array_from_process_local_data(NamedSharding(mesh, P()), x, x.shape)
        axis = batch_axis(path)
        shape = list(x.shape)
        shape[axis] *= nproc
        if shape[axis] % mesh.devices.size:
            raise ValueError(
                f"global batch dim {shape[axis]} of {jax.tree_util.keystr(path)} is not divisible by "
                f"{mesh.devices.size} devices"
            )
        parts = [None] * x.ndim
        parts[axis] = "data"
        return jax.make_array_from_process_local_data(NamedSharding(mesh, P(*parts)), x, tuple(shape))

    return jax.tree_util.tree_map_with_path(one, jax.device_get(local_batch))
