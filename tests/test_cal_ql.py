"""Cal-QL's calibrated conservative penalty (acob.losses.cal_ql_penalty), the ConRFT baseline's,
checked against a direct numpy computation of ConRFT's critic term."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acob.losses import cal_ql_penalty


def _draw(seed, m=6, k=2, b=5, scale=1.0):
    r = np.random.default_rng(seed)
    return (
        (scale * r.normal(size=(k, b))).astype(np.float32),
        (scale * r.normal(size=(m, k, b))).astype(np.float32),
        (scale * r.normal(size=(b,))).astype(np.float32),
    )


def _reference(q_data, q_sampled, mc, mask, tau, lo, hi):
    """ConRFT's _get_cql_q_diff and the clipped mean, one state and one critic at a time."""
    m, k, b = q_sampled.shape
    per_state = np.zeros(b)
    for j in range(b):
        diffs = []
        for i in range(k):
            values = [max(float(q_sampled[a, i, j]), float(mc[j])) for a in range(m)] + [float(q_data[i, j])]
            shifted = [v - math.log(m + 1) * tau for v in values]
            top = max(shifted)
            ood = tau * (top / tau + math.log(sum(math.exp((v - top) / tau) for v in shifted)))
            diffs.append(min(max(ood - float(q_data[i, j]), lo), hi))
        per_state[j] = sum(diffs) / k
    return float((per_state * mask).sum() / max(mask.sum(), 1.0))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    tau=st.floats(0.05, 3.0),
    scale=st.floats(0.01, 20.0),
    bounds=st.sampled_from([(-np.inf, np.inf), (-0.5, 0.5), (0.0, 2.0), (-200.0, np.inf)]),
    floor_shift=st.floats(-30.0, 30.0),
)
def test_penalty_is_conrfts_clipped_soft_maximum(seed, tau, scale, bounds, floor_shift):
    q_data, q_sampled, mc = _draw(seed, scale=scale)
    mc = mc + np.float32(floor_shift)  # from no sampled action floored to all of them
    mask = np.array([1, 0, 1, 1, 1], np.float32)
    got = cal_ql_penalty(jnp.asarray(q_data), jnp.asarray(q_sampled), jnp.asarray(mc), jnp.asarray(mask), tau, bounds)
    want = _reference(q_data, q_sampled, mc, mask, tau, *bounds)
    np.testing.assert_allclose(float(got), want, rtol=2e-4, atol=2e-4 * max(1.0, scale, tau))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), tau=st.floats(0.05, 3.0))
def test_the_floor_holds_every_sampled_value_and_the_data_value_is_pushed_up(seed, tau):
    q_data, q_sampled, mc = (jnp.asarray(x) for x in _draw(seed))
    mc = jnp.abs(mc) + jnp.max(jnp.abs(q_sampled)) + 0.1  # every sampled value below its floor
    g_s, g_d = jax.grad(lambda s, d: cal_ql_penalty(d, s, mc, jnp.ones(5), tau), argnums=(0, 1))(q_sampled, q_data)
    np.testing.assert_array_equal(g_s, 0.0)  # the calibration stops every push on them
    assert np.all(np.asarray(g_d) < 0)  # the data value is raised (it sits inside the soft max too)
    # never below -tau log(M + 1): the data action is one of the soft maximum's terms
    assert float(cal_ql_penalty(q_data, q_sampled, mc, jnp.ones(5), tau)) >= -tau * np.log(7) - 1e-5


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_sampled_values_are_pushed_down_and_clipped_states_push_nothing(seed):
    q_data, q_sampled, mc = (jnp.asarray(x) for x in _draw(seed))
    mc = mc - 100.0  # floor far below: plain CQL
    mask = jnp.array([1.0, 1.0, 0.0, 1.0, 1.0])
    g = jax.grad(lambda s: cal_ql_penalty(q_data, s, mc, mask))(q_sampled)
    assert np.all(np.asarray(g)[..., mask > 0] > 0) and np.all(np.asarray(g)[..., 2] == 0)
    # a bound below every state's difference clips them all: the term is the bound, with no gradient
    hard = cal_ql_penalty(q_data, q_sampled, mc, mask, clip_diff=(-1e9, -1e8))
    assert float(hard) == pytest.approx(-1e8)
    g_clip = jax.grad(lambda s: cal_ql_penalty(q_data, s, mc, mask, clip_diff=(-1e9, -1e8)))(q_sampled)
    np.testing.assert_array_equal(g_clip, 0.0)
    # tau -> 0: the hard maximum over the sampled values and the data value
    top = jnp.maximum(jnp.max(q_sampled, 0), q_data)
    np.testing.assert_allclose(
        cal_ql_penalty(q_data, q_sampled, mc, jnp.ones(5), temperature=1e-4),
        jnp.mean(top - q_data),
        atol=2e-3,
    )


def test_shapes_temperature_and_bounds_are_checked():
    q_data, q_sampled, mc = (jnp.asarray(x) for x in _draw(0))
    with pytest.raises(ValueError, match="q_sampled"):
        cal_ql_penalty(q_data, q_sampled[:, :1], mc, jnp.ones(5))
    with pytest.raises(ValueError, match="mc_return"):
        cal_ql_penalty(q_data, q_sampled, mc[:3], jnp.ones(5))
    with pytest.raises(ValueError, match="temperature"):
        cal_ql_penalty(q_data, q_sampled, mc, jnp.ones(5), 0.0)
    with pytest.raises(ValueError, match="clip_diff"):
        cal_ql_penalty(q_data, q_sampled, mc, jnp.ones(5), 1.0, (1.0, -1.0))
