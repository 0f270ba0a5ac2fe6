"""Runs in a fresh process with 4 CPU devices: sharded vs single-device cta_cycle on one global batch."""

import os

os.environ["JAX_NUM_CPU_DEVICES"] = "4"
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from acob.config import ACoBConfig, get_preset  # noqa: E402
from acob.learner import make_learner  # noqa: E402
from acob.sharding import make_mesh, replicate, shard_batch  # noqa: E402
from acob.state import init_acob, init_il, merge_vla  # noqa: E402
from tests.conftest import make_batch  # noqa: E402


def main():
    assert len(jax.devices()) == 4, jax.devices()
    cfg = get_preset("tiny")
    acob = ACoBConfig()
    graphs, il = init_il(cfg, acob, jax.random.key(0))
    vla = merge_vla(graphs, il.params, il.lora)
    batch = make_batch(cfg, vla, batch=8, seed=3)
    learner = make_learner(graphs, acob, donate=False)
    start = init_acob(graphs, il, acob, jax.random.key(1))
    # At initialisation theta is the reference, so every A_k^theta - A_k^ref of Eq. 11 is exactly 0
    # and its min over the ensemble sits on a tie, and Adam's first step is lr * sign(g): there the
    # two reductions' rounding picks different branches (a 2 lr gap on the zero-initialised LoRA B).
    # Both runs therefore start from the same state one cycle in, off the tie.
    start, _ = learner.cta_cycle(start, batch, jax.random.key(9))
    single = jax.device_get(start)
    mesh = make_mesh(4)
    sharded = replicate(single, mesh)
    sbatch = shard_batch(batch, mesh)
    assert sbatch.a_exec.sharding.num_devices == 4
    assert len(sbatch.ctx.k.addressable_shards) == 4 and sbatch.ctx.k.addressable_shards[0].data.shape[1] == 2
    for i in range(3):
        single, m1 = learner.cta_cycle(single, batch, jax.random.key(10 + i))
        sharded, m4 = learner.cta_cycle(sharded, sbatch, jax.random.key(10 + i))
    # compared on the host: the single-device state is committed to device 0, the sharded one spans four

    def gap(x, y):
        return max(
            float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y))
        )

    diffs = [gap(single, sharded)]
    moved = gap(single.lora, start.lora)
    print("max_param_diff", max(diffs), "lora_moved", moved, "td", float(m1["td_loss"]), float(m4["td_loss"]))
    assert moved > 1e-4
    assert max(diffs) < 1e-4, max(diffs)
    leaf = jax.tree.leaves(sharded.lora)[0]
    assert leaf.sharding.is_fully_replicated


if __name__ == "__main__":
    main()
    print("OK")
