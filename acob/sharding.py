"""Data-parallel learner steps over a device mesh (the pmap-style learner of the design card).

The learner state (expert, LoRA, critics, optimiser moments) is replicated;
every batch is split along its batch axis over the mesh's ``data`` axis. The
update functions are the same jitted functions as on one device: XLA's SPMD
partitioner turns the batch means in the losses into per-device partial sums
plus an all-reduce, so gradients are averaged over the global batch exactly as
on one device. ``jax.pmap`` is in maintenance in current JAX (it is built on
shard_map now), hence jit with ``NamedSharding``.

Multi-host: call ``jax.distributed.initialize(coordinator_address, num_processes,
process_id)`` in every learner process before building the mesh; ``jax.devices()``
then spans all hosts, and each host places its own slice of the global batch
(``jax.make_array_from_process_local_data``).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = ["make_mesh", "replicate", "batch_sharding", "shard_batch", "committed", "all_committed"]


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
    return jax.device_put(tree, NamedSharding(mesh, P()))


def batch_sharding(batch, mesh: Mesh):
    """Sharding tree for a learner batch: batch axis 0, except contexts' k/v (batch axis 1)."""
    n = mesh.devices.size

    def spec(path, x):
        if getattr(x, "ndim", 0) == 0:
            return NamedSharding(mesh, P())
        is_kv = any(getattr(k, "name", None) in ("k", "v") for k in path)
        axis = 1 if is_kv else 0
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
