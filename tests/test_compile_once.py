"""Each jitted env function and learner update compiles once, whatever the placement of its
arguments: a state fresh from numpy or an initialiser (uncommitted) and the same state returned
by a jitted call (committed) would otherwise compile the whole program twice."""

import jax
import jax.numpy as jnp
import numpy as np

from acob.sharding import all_committed, committed
from envs.compile import jit as env_jit
from tests.conftest import count_compiles as _compiles


def test_committed_places_only_what_is_not_yet_placed():
    x, y = np.ones(3, np.float32), jax.device_put(jnp.arange(2.0), jax.devices()[0])
    assert not all_committed((x, y))
    out = committed({"x": x, "y": y})
    assert all_committed(out) and out["y"] is y
    np.testing.assert_array_equal(out["x"], x)


def test_an_env_function_compiles_once_for_fresh_and_stepped_states():
    step = env_jit(lambda s, a: {"q": s["q"] * 0.5 + a, "t": s["t"] + 1})
    fresh = {"q": np.ones(4, np.float32), "t": np.zeros((), np.int32)}  # as from numpy: uncommitted
    a = jax.device_put(np.float32(1.0), jax.devices()[0])  # as a policy's output: committed
    assert _compiles(lambda: step(fresh, a)) == 1
    s = step(fresh, a)
    assert _compiles(lambda: step(s, a)) == 0  # a stepped (committed) state
    again, a2 = jax.tree.map(jnp.asarray, fresh), np.float32(2.0)
    assert _compiles(lambda: step(again, a2)) == 0


def test_a_learner_update_compiles_once_for_loaded_and_updated_states(tiny_models, tiny_learner):
    from tests.conftest import fresh_acob_state

    def loaded():  # as read from disk (uncommitted), its update counter already on the device
        st = jax.tree.map(np.asarray, fresh_acob_state(tiny_models))
        return st.replace(step=jax.device_put(st.step, jax.devices()[0]))

    s, _ = tiny_learner.target_update(loaded())  # compiles (once per suite process)
    again = loaded()
    assert _compiles(lambda: tiny_learner.target_update(again)) == 0
    assert _compiles(lambda: tiny_learner.target_update(s)) == 0  # an updated (committed) state


def test_padded_encoding_compiles_one_program_for_every_length_and_changes_no_row(tiny_cfg, tiny_models):
    """Demonstration episodes of many lengths are encoded through one compiled program (a new
    length would otherwise be a new program: two minutes of compiles for the shipped demos on a
    GPU), and padding changes no row's context or features."""
    from acob import policy
    from tests.conftest import make_obs

    graphs, il = tiny_models
    encode, _, _ = policy.jit_policy(graphs)
    prefix = il.params["prefix"]
    obs = jax.tree.map(np.asarray, make_obs(tiny_cfg, 8, 3))  # as a demonstration file gives it
    rows = lambda b: jax.tree.map(lambda x: x[:b], obs)  # noqa: E731
    # At most one program for four lengths (none if an earlier test of this process encoded 8 rows
    # of this model: jit_policy is one per model and process); unpadded, each length is one.
    assert _compiles(lambda: [policy.encode_padded(encode, prefix, rows(b)) for b in (5, 6, 7, 8)]) <= 1
    assert _compiles(lambda: [policy.encode_padded(encode, prefix, rows(b)) for b in (5, 6, 7, 8)]) == 0
    full_ctx, full_feat = encode(prefix, obs)
    for b in (5, 8):
        ctx, feat = policy.encode_padded(encode, prefix, rows(b))
        assert ctx.k.shape[1] == ctx.v.shape[1] == ctx.mask.shape[0] == feat.shape[0] == b
        np.testing.assert_allclose(ctx.k, full_ctx.k[:, :b], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(feat, full_feat[:b], rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(ctx.mask, full_ctx.mask[:b])
