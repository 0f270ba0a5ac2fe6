"""Each jitted env function and learner update compiles once, whatever the placement of its
arguments: a state fresh from numpy or an initialiser (uncommitted) and the same state returned
by a jitted call (committed) would otherwise compile the whole program twice."""

import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

from acob.sharding import all_committed, committed
from envs.compile import jit as env_jit

_COMPILES = []
monitoring.register_event_duration_secs_listener(
    lambda event, secs, **kw: (
        _COMPILES.append(event) if event == "/jax/core/compile/jaxpr_to_mlir_module_duration" else None
    )
)


def _compiles(fn):
    """Programs lowered while fn runs (each then compiles, or loads from the persistent cache)."""
    n = len(_COMPILES)
    fn()
    return len(_COMPILES) - n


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
