"""One of two learner processes on loopback (2 CPU devices each): the sharded cta_cycle over the
4 devices of both, each process feeding its own half of the global batch, against the
single-device cta_cycle on the whole batch.

    python tests/scripts/multihost_cta.py PORT PROCESS_ID
"""

import os
import sys

os.environ["JAX_NUM_CPU_DEVICES"] = "2"
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from acob.config import ACoBConfig, get_preset  # noqa: E402
from acob.learner import make_learner  # noqa: E402
from acob.sharding import batch_axis, make_mesh, replicate, shard_local_batch  # noqa: E402
from acob.state import init_acob, init_il, merge_vla  # noqa: E402
from tests.conftest import make_batch  # noqa: E402


def local_rows(batch, index: int, count: int):
    """Process ``index``'s rows of the global batch along each leaf's batch axis (1 for k/v)."""

    def one(path, x):
        x = np.asarray(x)
        if x.ndim == 0:
            return x
        axis = batch_axis(path)
        b = x.shape[axis] // count
        return np.take(x, np.arange(index * b, (index + 1) * b), axis=axis)

    return jax.tree_util.tree_map_with_path(one, jax.device_get(batch))


def main(port: int, pid: int):
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2, process_id=pid)
    assert jax.device_count() == 4 and jax.local_device_count() == 2, jax.devices()
    cfg = get_preset("tiny")
    acob = ACoBConfig()
    with jax.default_device(jax.local_devices()[0]):  # the single-device reference, on this process alone
        graphs, il = init_il(cfg, acob, jax.random.key(0))
        learner = make_learner(graphs, acob, donate=False)
        vla = merge_vla(graphs, il.params, il.lora)
        batch = make_batch(cfg, vla, batch=8, seed=3)
        start = init_acob(graphs, il, acob, jax.random.key(1))
        # One cycle in, off the tie at initialisation (tests/scripts/sharded_cta.py says why).
        start, _ = learner.cta_cycle(start, batch, jax.random.key(9))
        single = start
        for i in range(3):
            single, m1 = learner.cta_cycle(single, batch, jax.random.key(10 + i))
        single = jax.device_get(single)
        start = jax.device_get(start)
    mesh = make_mesh()
    sharded = replicate(start, mesh)
    sbatch = shard_local_batch(local_rows(batch, pid, 2), mesh)
    assert sbatch.a_exec.shape[0] == 8 and len(sbatch.a_exec.addressable_shards) == 2
    for i in range(3):
        sharded, m4 = learner.cta_cycle(sharded, sbatch, jax.random.key(10 + i))
    here = [np.asarray(x.addressable_shards[0].data) for x in jax.tree.leaves(sharded)]
    gap = max(float(np.max(np.abs(a - np.asarray(b)))) for a, b in zip(here, jax.tree.leaves(single)))
    moved = max(
        float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
        for a, b in zip(jax.tree.leaves(single.lora), jax.tree.leaves(start.lora))
    )
    print("process", pid, "max_param_diff", gap, "lora_moved", moved, flush=True)
    assert moved > 1e-4 and gap < 1e-4, (gap, moved)
    assert all(x.sharding.is_fully_replicated for x in jax.tree.leaves(sharded.lora))
    jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
    print("OK")
