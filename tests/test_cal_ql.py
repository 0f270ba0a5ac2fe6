"""Cal-QL's calibrated conservative penalty (acob.losses.cal_ql_penalty), the ConRFT baseline's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acob.losses import cal_ql_penalty

floats = st.floats(-5, 5, allow_nan=False, width=32)


def _draw(seed, n=4, k=2, b=5):
    r = np.random.default_rng(seed)
    return (
        jnp.asarray(r.normal(size=(k, b)), jnp.float32),
        jnp.asarray(r.normal(size=(n, k, b)), jnp.float32),
        jnp.asarray(r.normal(size=(b,)), jnp.float32),
    )


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), tau=st.floats(0.05, 3.0))
def test_at_the_floor_the_penalty_is_the_mc_return_minus_the_data_value(seed, tau):
    q_data, q_pi, mc = _draw(seed)
    mc = jnp.abs(mc) + jnp.max(jnp.abs(q_pi)) + 0.1  # every policy value below its floor
    got = cal_ql_penalty(q_data, q_pi, mc, jnp.ones(5), tau)
    np.testing.assert_allclose(got, jnp.mean(mc[None] - q_data), rtol=1e-5, atol=1e-5)
    # ...and no gradient pushes a policy action's value: the floor holds it
    g = jax.grad(lambda q: cal_ql_penalty(q_data, q, mc, jnp.ones(5), tau))(q_pi)
    np.testing.assert_array_equal(g, 0.0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_push_down_policy_values_push_up_data_values(seed):
    q_data, q_pi, mc = _draw(seed)
    mc = mc - 10.0  # floor far below: plain CQL
    mask = jnp.array([1.0, 1.0, 0.0, 1.0, 1.0])
    g_pi, g_data = jax.grad(lambda a, b: cal_ql_penalty(b, a, mc, mask), argnums=(0, 1))(q_pi, q_data)
    assert np.all(np.asarray(g_pi)[..., mask > 0] > 0) and np.all(np.asarray(g_pi)[..., 2] == 0)
    np.testing.assert_allclose(g_data, np.broadcast_to(-mask / (2 * 4.0), (2, 5)), rtol=1e-6)
    # the soft maximum lies between the mean and the max of the policy values
    r = cal_ql_penalty(q_data, q_pi, mc, jnp.ones(5)) + jnp.mean(q_data)
    assert float(jnp.mean(jnp.mean(q_pi, 0))) - 1e-5 <= float(r) <= float(jnp.mean(jnp.max(q_pi, 0))) + 1e-5
    hard = cal_ql_penalty(q_data, q_pi, mc, jnp.ones(5), temperature=1e-4) + jnp.mean(q_data)
    np.testing.assert_allclose(hard, jnp.mean(jnp.max(q_pi, 0)), atol=2e-3)


def test_shapes_and_temperature_are_checked():
    q_data, q_pi, mc = _draw(0)
    with pytest.raises(ValueError, match="q_policy"):
        cal_ql_penalty(q_data, q_pi[:, :1], mc, jnp.ones(5))
    with pytest.raises(ValueError, match="mc_return"):
        cal_ql_penalty(q_data, q_pi, mc[:3], jnp.ones(5))
    with pytest.raises(ValueError, match="temperature"):
        cal_ql_penalty(q_data, q_pi, mc, jnp.ones(5), 0.0)
