"""Policy refresh in the activation dtype through one flat copy: lossless for what the actor computes."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from acob.layers import dense
from acob.lora import to_pure
from stream.policy import CorruptPolicy, FileTransport, PolicyPublisher, make_placer, unflatten


def test_bf16_publication_places_exactly_the_rounded_lora_in_the_actors_dtype(tiny_models, tmp_path):
    _, il = tiny_models
    like = il.lora["expert"]
    pure = jax.tree.map(lambda x: jax.random.normal(jax.random.key(x.size), x.shape, x.dtype), to_pure(like))
    transport = FileTransport(str(tmp_path / "policy"))
    pub = PolicyPublisher(transport, dtype="bfloat16")
    version = pub.publish(3, pure, block=True)

    flat = transport.fetch(version)
    assert all(k.endswith("::bfloat16") for k in flat)  # half the bytes of float32 on the wire
    placed = to_pure(make_placer(like)(unflatten(flat)))
    for got, want in zip(jax.tree.leaves(placed), jax.tree.leaves(pure)):
        assert got.dtype == want.dtype == jnp.float32  # the actor's compiled decode sees one dtype
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want).astype(ml_dtypes.bfloat16).astype(np.float32))
    wrong = jax.tree.map(lambda x: np.zeros(x.shape + (1,), np.float32), pure)
    with pytest.raises(CorruptPolicy, match="shapes"):
        make_placer(like)(wrong)


def test_a_bf16_forward_computes_the_same_with_bf16_rounded_lora():
    """Why publishing in the activation dtype loses nothing: dense casts the factors to it."""
    ks = jax.random.split(jax.random.key(0), 4)
    x = jax.random.normal(ks[0], (2, 5, 16)).astype(jnp.bfloat16)
    p = {
        "w": jax.random.normal(ks[1], (16, 8)).astype(jnp.bfloat16),
        "w_lora_a": jax.random.normal(ks[2], (16, 4)),
        "w_lora_b": jax.random.normal(ks[3], (4, 8)),
    }
    rounded = {k: v.astype(jnp.bfloat16).astype(jnp.float32) if k != "w" else v for k, v in p.items()}
    assert not np.array_equal(np.asarray(p["w_lora_a"]), np.asarray(rounded["w_lora_a"]))
    np.testing.assert_array_equal(
        np.asarray(dense(p, "w", x, 0.5), np.float32), np.asarray(dense(rounded, "w", x, 0.5), np.float32)
    )


def test_pin_step_takes_exactly_that_version_and_says_so_when_it_was_pruned(tmp_path):
    """PolicySubscriber.pin_step (pipelined lockstep): the version of exactly that update, never a
    newer one; not yet there -> False; pruned before use -> an error; a learner resumed past it in
    a new epoch -> that epoch's first version."""
    from stream.policy import PolicySubscriber, PolicyVersion

    ft = FileTransport(str(tmp_path), keep=3)
    for step in (0, 5, 9):
        ft.publish(PolicyVersion(0, step), {"w": np.full(2, step, np.float32)})
    sub = PolicySubscriber(ft, lambda tree: tree, poll_s=3600.0, log=lambda s: None)
    try:
        assert sub.pin_step(5) and sub.active()[0] == PolicyVersion(0, 5)
        assert float(sub.active()[1]["w"][0]) == 5.0
        assert not sub.pin_step(12)  # the learner is not there yet
        assert sub.poll_once() is False and sub.active()[0].step == 5  # pinned: LATEST is not followed
        for step in (12, 13):  # keep=3: 9, 12 and 13 stay; 0 and 5 are pruned
            ft.publish(PolicyVersion(0, step), {"w": np.full(2, step, np.float32)})
        assert sub.pin_step(12) and sub.active()[0].step == 12
        with pytest.raises(RuntimeError, match="pruned"):
            sub.pin_step(5)
        ft.publish(PolicyVersion(1, 20), {"w": np.full(2, 20, np.float32)})  # resumed from a checkpoint at 20
        assert sub.pin_step(15) and sub.active()[0] == PolicyVersion(1, 20)
    finally:
        sub.close()
